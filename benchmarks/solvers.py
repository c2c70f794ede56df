"""Solver comparison on the fitting problem: final loss and time to reach a given loss.

Methods (``jsmplx._solver.METHODS``): our strong-Wolfe L-BFGS, optimistix's default L-BFGS
(backtracking Armijo), ``jaxopt.LBFGS(linesearch="zoom")`` and optimistix's dense BFGS.
Each runs one stage with iteration budgets ``K`` (``max_steps``), on one frame and on a
``vmap``-ped batch. For every ``K`` we record the batch-mean final loss, the evaluations spent and
the best wall time (compiled, blocked on). The *target* is a relative gap
``(F(K) − F*) / (F0 − F*) ≤ tol`` of the batch-summed loss ``F``, with ``F*`` the row-wise best
loss any method reached at any budget; time-to-target is the wall time of the smallest budget
that meets it.

Problems come from a factory ``make(batch, seed) -> Problem`` (see :data:`PROBLEMS`):

- ``chain`` (default): a stand-in written in plain JAX — a 22-joint articulated chain with
  SMPL's body tree, axis-angle joints, linear shape blend of the bone offsets, pinhole camera
  (f = 5000 px) with unknown translation, GMoF(ρ = 100 px) confidence-weighted reprojection and
  L2 pose / shape priors plus the elbow/knee bending prior, at stage-3 weights. It is badly
  scaled like the real one (pixels vs metres vs radians; losses 1e3–1e5).
- ``smplx``: the real stage objective of ``jsmplx._objective`` on a model file (``--model``,
  default the golden random model), synthetic ground-truth poses, L2 body prior.

    python -m benchmarks.solvers [--problem chain|smplx] [--batch 64] [--quick] [--no-write]
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jsmplx import METHODS, minimize

from ._common import append_results, command_line, env_line

jax.config.update("jax_enable_x64", True)

PyTree = Any


@dataclasses.dataclass(frozen=True)
class Problem:
    """One stage's fitting problem for a batch: ``fn(y, args) -> scalar | (scalar, aux)``,
    initial variables ``y0`` and per-row data ``args``, both with a leading batch axis."""

    name: str
    fn: Callable[[PyTree, PyTree], Any]
    y0: PyTree
    args: PyTree
    sizes: dict[str, int]


# ---------------------------------------------------------------------------------------------
# Stand-in: articulated chain with a pinhole camera (plain JAX)
# ---------------------------------------------------------------------------------------------

# SMPL's first 22 joints (pelvis … wrists) and their parents.
_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
# Rough rest offsets (m) of each joint from its parent, y up, person facing +z.
_OFFSETS = np.array(
    [
        [0.0, 0.0, 0.0], [0.06, -0.09, 0.0], [-0.06, -0.09, 0.0], [0.0, 0.11, 0.0],
        [0.04, -0.38, 0.0], [-0.04, -0.38, 0.0], [0.0, 0.13, 0.0], [0.0, -0.40, -0.04],
        [0.0, -0.40, -0.04], [0.0, 0.05, 0.0], [0.0, -0.06, 0.12], [0.0, -0.06, 0.12],
        [0.0, 0.22, 0.0], [0.08, 0.12, 0.0], [-0.08, 0.12, 0.0], [0.0, 0.09, 0.03],
        [0.10, 0.03, 0.0], [-0.10, 0.03, 0.0], [0.26, 0.0, 0.0], [-0.26, 0.0, 0.0],
        [0.25, 0.0, 0.0], [-0.25, 0.0, 0.0],
    ]
)  # fmt: skip
_NJ, _NB = 22, 10
# Bending prior on (left elbow y, right elbow y, left knee x, right knee x), REFERENCE §6.
_BEND = ((18, 1, 1.0), (19, 1, -1.0), (4, 0, -1.0), (5, 0, -1.0))


def _rodrigues(r: jax.Array) -> jax.Array:
    """Axis-angle -> rotation matrix, Taylor branch on a safe θ² at θ → 0."""
    t2 = jnp.sum(r * r, -1)
    small = t2 < 1e-8
    s2 = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(s2)
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / s2)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    o = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1),
                   jnp.stack([-y, x, o], -1)], -2)  # fmt: skip
    return jnp.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def _chain_joints(y: dict, shape_dirs: jax.Array) -> jax.Array:
    """World joint positions: forward kinematics over the static tree (unrolled)."""
    offsets = jnp.asarray(_OFFSETS) + jnp.einsum("jkb,b->jk", shape_dirs, y["betas"])
    rots = _rodrigues(jnp.concatenate([y["global_orient"][None], y["body_pose"]], 0))
    g_rot, g_pos = [rots[0]], [jnp.zeros(3)]
    for j in range(1, _NJ):
        p = _PARENTS[j]
        g_pos.append(g_pos[p] + g_rot[p] @ offsets[j])
        g_rot.append(g_rot[p] @ rots[j])
    return jnp.stack(g_pos) + y["transl"]


def _project(x: jax.Array, focal: float, center: jax.Array) -> jax.Array:
    return focal * x[:, :2] / x[:, 2:3] + center


def _chain_objective(y: dict, args: dict) -> tuple[jax.Array, dict]:
    """Stage objective of the stand-in, SMPLify-X Eq. (1) shape: data + priors."""
    rho, dw2 = 100.0, (1000.0 / 1000.0) ** 2
    proj = _project(_chain_joints(y, args["shape_dirs"]), 5000.0, jnp.array([500.0, 500.0]))
    r2 = (proj - args["keypoints"]) ** 2
    gmof = rho**2 * r2 / (r2 + rho**2)
    data = dw2 * jnp.sum(args["confidence"][:, None] ** 2 * gmof)
    lam_body, lam_shape = 57.4, 10.0
    pose = lam_body**2 * jnp.sum(y["body_pose"] ** 2)
    shape = lam_shape**2 * jnp.sum(y["betas"] ** 2)
    bend = 3.17 * lam_body * sum(jnp.exp(s * y["body_pose"][j - 1, a]) ** 2 for j, a, s in _BEND)
    return data + pose + shape + bend, {"data": data, "pose": pose, "shape": shape, "bend": bend}


def make_chain_problem(batch: int, seed: int = 0) -> Problem:
    """Synthetic frames: random pose/shape/translation, projected with 3 px noise and two
    80 px outliers per frame; init at zero pose and shape, depth off by up to ±20 %."""
    rng = np.random.default_rng(seed)
    shape_dirs = jnp.asarray(rng.normal(size=(_NJ, 3, _NB)) * 0.01)
    gt = {
        "global_orient": rng.normal(size=(batch, 3)) * 0.2,
        "body_pose": rng.normal(size=(batch, _NJ - 1, 3)) * 0.25,
        "betas": rng.normal(size=(batch, _NB)),
        "transl": np.stack(
            [
                rng.normal(size=batch) * 0.2,
                rng.normal(size=batch) * 0.2,
                rng.uniform(9.0, 13.0, batch),
            ],
            -1,
        ),  # fmt: skip
    }
    gt = jax.tree.map(jnp.asarray, gt)
    joints = jax.vmap(_chain_joints, (0, None))(gt, shape_dirs)
    kp = jax.vmap(lambda x: _project(x, 5000.0, jnp.array([500.0, 500.0])))(joints)
    kp = np.asarray(kp) + rng.normal(size=kp.shape) * 3.0
    for b in range(batch):
        kp[b, rng.choice(_NJ, 2, replace=False)] += 80.0
    args = {
        "keypoints": jnp.asarray(kp),
        "confidence": jnp.asarray(rng.uniform(0.5, 1.0, (batch, _NJ))),
        "shape_dirs": jnp.broadcast_to(shape_dirs, (batch, *shape_dirs.shape)),
    }
    y0 = {
        "global_orient": jnp.zeros((batch, 3)),
        "body_pose": jnp.zeros((batch, _NJ - 1, 3)),
        "betas": jnp.zeros((batch, _NB)),
        "transl": gt["transl"]
        * jnp.asarray([0.0, 0.0, 1.0])
        * jnp.asarray(rng.uniform(0.8, 1.2, (batch, 1))),
    }
    n_var = 3 + 3 * (_NJ - 1) + _NB + 3
    return Problem("chain", _chain_objective, y0, args, {"joints": _NJ, "variables": n_var})


# ---------------------------------------------------------------------------------------------
# Hook: the real SMPL-X stage objective
# ---------------------------------------------------------------------------------------------

_MODEL_PATH: list[pathlib.Path] = [
    pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "golden" / "model.npz"
]


def _zero_variables(problem: Any, dtype: Any) -> Any:
    """All fit variables zero (the start of the SMPLify-X stages before camera initialisation)."""
    import jsmplx

    m = problem.model
    z = lambda n: jnp.zeros((n,), dtype)  # noqa: E731
    return jsmplx.FitVariables(
        transl=z(3), global_orient=z(3), body=z(problem.prior.dim), betas=z(m.num_betas),
        expression=z(m.num_expression_coeffs), jaw_pose=z(3), leye_pose=z(3), reye_pose=z(3),
        left_hand_pose=z(m.hand_dim), right_hand_pose=z(m.hand_dim),
    )  # fmt: skip


def make_smplx_problem(batch: int, seed: int = 0) -> Problem:
    """The real objective (``jsmplx._objective.objective``, stage 3 of the default schedule,
    L2 body prior, no collision) on the model file ``_MODEL_PATH[0]`` (float64).

    Targets are the projected joints of random body poses / shapes (3 px noise); the init is
    the mean pose, facing the camera, depth off by up to ±20 %. This is the plug-in point for
    the fit's objective: any ``make(batch, seed) -> Problem`` can be registered in
    :data:`PROBLEMS`. With the golden random model (random geometry) the numbers show solver
    behaviour on the real objective's structure and scaling, not on a human body.
    """
    import json

    import equinox as eqx

    import jsmplx
    import jsmplx as obj
    from jsmplx import forward_joints, initial_orientations, project

    path = _MODEL_PATH[0]
    kwargs: dict[str, Any] = {"dtype": jnp.float64, "num_pca_comps": 12}
    cases = path.parent / "smplx_cases.json"
    if cases.exists():  # the golden random model needs its own vertex-joint ids
        ids = json.loads(cases.read_text())["vertex_ids"]
        kwargs["vertex_ids"] = eval(ids) if isinstance(ids, str) else ids  # noqa: S307
    model = jsmplx.load_model(path, **kwargs)
    problem = obj.make_problem(model, obj.BodyPrior("l2"))
    w = obj.stage(obj.default_schedule(jnp.float64), 2)
    rng = np.random.default_rng(seed)
    base = _zero_variables(problem, jnp.float64)
    orient0 = jnp.asarray(initial_orientations(False), jnp.float64)

    def variables(transl, orient, body, betas):  # noqa: ANN001, ANN202
        return eqx.tree_at(
            lambda v: (v.transl, v.global_orient, v.body, v.betas), base,
            (transl, orient, body, betas),
        )  # fmt: skip

    depth = rng.uniform(9.0, 13.0, batch)
    t = np.stack([np.zeros(batch), np.zeros(batch), depth], -1)
    gt = jax.vmap(variables)(
        jnp.asarray(t), orient0 + jnp.asarray(rng.normal(size=(batch, 3)) * 0.1),
        jnp.asarray(rng.normal(size=(batch, 63)) * 0.2),
        jnp.asarray(rng.normal(size=(batch, base.betas.shape[0]))),
    )  # fmt: skip
    center = jnp.array([500.0, 500.0])

    def targets(v):  # noqa: ANN001, ANN202
        params, _ = obj.body_params(problem, v)
        j = forward_joints(problem.joints, params)[problem.joint_map]
        return project(j, 5000.0, center, jnp.zeros(3))

    kp = np.asarray(jax.vmap(targets)(gt))
    kp = kp + rng.normal(size=kp.shape) * 3.0
    n_t = kp.shape[1]
    data = obj.FrameData(
        keypoints=jnp.asarray(kp),
        confidence=jnp.asarray(rng.uniform(0.5, 1.0, (batch, n_t))),
        focal_length=jnp.full(batch, 5000.0),
        center=jnp.broadcast_to(center, (batch, 2)),
        image_height=jnp.full(batch, 1000.0),
        init_depth=jnp.asarray(depth * rng.uniform(0.8, 1.2, batch)),
    )
    y0 = jax.vmap(variables)(
        jnp.stack([jnp.zeros(batch), jnp.zeros(batch), data.init_depth], -1),
        jnp.broadcast_to(orient0, (batch, 3)), jnp.zeros((batch, 63)),
        jnp.zeros((batch, base.betas.shape[0])),
    )  # fmt: skip

    def fn(y, d):  # noqa: ANN001, ANN202
        return obj.objective(y, d, w, problem, False)

    n_var = sum(int(np.size(x)) for x in jax.tree.leaves(base))
    return Problem("smplx", fn, y0, data, {"targets": n_t, "variables": n_var})


PROBLEMS: dict[str, Callable[[int, int], Problem]] = {
    "chain": make_chain_problem,
    "smplx": make_smplx_problem,
}


# ---------------------------------------------------------------------------------------------
# Measurement
# ---------------------------------------------------------------------------------------------


def _row(tree: PyTree, i: int) -> PyTree:
    return jax.tree.map(lambda x: x[i], tree)


def run(problem: Problem, batch: int, budgets: list[int], methods: list[str], repeat: int) -> dict:
    """All methods × budgets on the first ``batch`` rows (``batch == 1``: no vmap)."""
    y0, args = problem.y0, problem.args
    if batch == 1:
        y0, args = _row(y0, 0), _row(args, 0)
    f0 = np.atleast_1d(np.asarray(
        (jax.vmap(problem.fn) if batch > 1 else problem.fn)(y0, args)[0]
    ))  # fmt: skip
    out: dict = {"f0": f0, "runs": {}}
    for k in budgets:
        compiled = {}
        for m in methods:

            def solve(y, a, m=m, k=k):  # noqa: ANN001, ANN202
                return minimize(problem.fn, y, a, method=m, max_steps=k)

            f = jax.jit(jax.vmap(solve) if batch > 1 else solve)
            t0 = time.perf_counter()
            _, st = jax.block_until_ready(f(y0, args))
            compiled[m] = (f, st, time.perf_counter() - t0)
        # Interleaved timing (round robin over methods), so load from other processes on a
        # shared machine hits every method alike; best of ``repeat`` rounds.
        best = dict.fromkeys(methods, float("inf"))
        for _ in range(repeat):
            for m in methods:
                f = compiled[m][0]
                t0 = time.perf_counter()
                jax.block_until_ready(f(y0, args))
                best[m] = min(best[m], time.perf_counter() - t0)
        for m in methods:
            f, st, compile_s = compiled[m]
            out["runs"][m, k] = {
                "values": np.atleast_1d(np.asarray(st.value)),
                "evals": float(np.mean(st.num_evals)),
                "steps": float(np.mean(st.num_steps)),
                "wall": best[m],
                "compile": compile_s,
            }
            print(
                f"  B={batch} {m:>18s} K={k:4d}  mean f={np.mean(st.value):.6e}  "
                f"evals={float(np.mean(st.num_evals)):6.1f}  {best[m] * 1e3:8.2f} ms",
                flush=True,
            )
    return out


def summarise(res: dict, budgets: list[int], methods: list[str], stage_k: int,
              tols: tuple[float, ...]) -> str:  # fmt: skip
    f0 = res["f0"]
    fstar = np.min(np.stack([r["values"] for r in res["runs"].values()]), axis=0)
    span = float(np.sum(f0) - np.sum(fstar))
    lines = [
        f"| method | mean loss @ K={stage_k} | gap @ K={stage_k} | evals @ K={stage_k} | "
        f"time @ K={stage_k} (ms) | "
        + " | ".join(f"time to gap ≤ {t:g} (ms, K)" for t in tols)
        + f" | mean loss @ K={budgets[-1]} |",
        "|---" * (5 + len(tols) + 1) + "|",
    ]
    for m in methods:
        r = res["runs"][m, stage_k]
        gap = lambda rr: (np.sum(rr["values"]) - np.sum(fstar)) / span  # noqa: E731
        cells = []
        for t in tols:
            hit = [k for k in budgets if gap(res["runs"][m, k]) <= t]
            cells.append(
                f"{res['runs'][m, hit[0]]['wall'] * 1e3:.1f} (K={hit[0]})" if hit else "not reached"
            )
        lines.append(
            f"| {m} | {np.mean(r['values']):.6e} | {gap(r):.2e} | {r['evals']:.1f} | "
            f"{r['wall'] * 1e3:.1f} | "
            + " | ".join(cells)
            + f" | {np.mean(res['runs'][m, budgets[-1]]['values']):.6e} |"
        )
    lines.append(
        f"\nInitial mean loss {np.mean(f0):.6e}; best mean loss seen (F*/B) {np.mean(fstar):.6e}."
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Run the comparison, print it and append it to benchmarks/RESULTS.md."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--problem", choices=sorted(PROBLEMS), default="chain")
    p.add_argument("--model", type=pathlib.Path, default=None, help="model for --problem smplx")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--budgets", type=str, default="5,10,20,30,60,120")
    p.add_argument("--methods", type=str, default=",".join(METHODS))
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="budget 30, B = 4 only, 2 rounds")
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    if a.model is not None:
        _MODEL_PATH[0] = a.model
    budgets = [30] if a.quick else [int(x) for x in a.budgets.split(",")]
    batch = 4 if a.quick else a.batch
    if a.quick:
        a.repeat = min(a.repeat, 2)
    methods = a.methods.split(",")
    stage_k = 30 if 30 in budgets else budgets[len(budgets) // 2]
    tols = (1e-2, 1e-4)

    problem = PROBLEMS[a.problem](batch, 0)
    print(f"problem {problem.name} {problem.sizes}; {env_line()}", flush=True)
    body = [
        f"Problem `{problem.name}` {problem.sizes}, float64; budgets K = {budgets} L-BFGS "
        f"iterations (`max_steps`; `max_evals` = 3K + 20), defaults rtol = atol = 1e-9, "
        f"history 10. Gap = (F(K) − F*) / (F0 − F*) of the batch-summed loss, F* the row-wise "
        f"best of all runs. Times: best of {a.repeat} interleaved rounds, compiled, one stage "
        f"(wall clock on the machine below, shared with other jobs: expect ±30 % noise). "
        f"jaxopt {importlib.metadata.version('jaxopt')}.",
    ]
    for b in (batch,) if a.quick else (1, batch):
        res = run(problem, b, budgets, methods, a.repeat)
        table = summarise(res, budgets, methods, stage_k, tols)
        print(table, flush=True)
        body.append(f"\n### B = {b}{' (vmap)' if b > 1 else ''}\n\n{table}")
    if not a.no_write:
        append_results("Solvers", "\n".join(body), command_line("solvers", argv))


if __name__ == "__main__":
    main()
