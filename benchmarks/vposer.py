"""VPoser decode throughput (latents/s) at B = 1 and B = 1,024, against plain numpy; value and
gradient of the decoder and of the stage objective with and without ``decoder_weights``.

The shipped demo prior (v2 sizes: 32 → 512 → 512 → 126, 6D → matrix → axis-angle) is decoded
by ``jax.jit(jax.vmap(jsmplx.vposer.decode))`` in float32; the baseline in the same run is an
explicit numpy float32 evaluation of the same decoder (matrix output and the torchgeometry-style
quaternion → axis-angle step).

The second table times what a fit evaluates at every L-BFGS step, for the row counts a fit
runs (1 row: one hypothesis; 2: the rows kept after the search's pruning; 8: the default
hypotheses): the value and gradient in ``z`` of the decoder alone, and of the stage objective
(``jsmplx.objective``, embedded body, stage 3 weights on the face-free joints model as the
fit runs them, and stage 5 weights), each with the decoder's
weights in torch's ``(out, in)`` layout only (the baseline) and with
``jsmplx.vposer.decoder_weights`` beside them (``BodyPrior.decoder``, what the fit programs use).
Results are appended to ``benchmarks/RESULTS.md``.

    python -m benchmarks.vposer [--no-write]
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jsmplx import vposer

from ._common import append_results, command_line, timeit


def _np_decoder(params: vposer.VPoserParams):  # noqa: ANN202
    w = {n: (np.asarray(getattr(params, n).weight), np.asarray(getattr(params, n).bias))
         for n in ("dec_fc1", "dec_fc2", "dec_out")}  # fmt: skip
    slope = 0.2 if params.version == 1 else 0.01

    def leaky(x: np.ndarray) -> np.ndarray:
        return np.where(x >= 0, x, slope * x)

    def decode(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = leaky(z @ w["dec_fc1"][0].T + w["dec_fc1"][1])
        h = leaky(h @ w["dec_fc2"][0].T + w["dec_fc2"][1])
        m = (h @ w["dec_out"][0].T + w["dec_out"][1]).reshape(len(z), 21, 3, 2)
        a, b = m[..., 0], m[..., 1]
        b1 = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
        c = b - np.sum(b1 * b, -1, keepdims=True) * b1
        b2 = c / np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), 1e-12)
        rot = np.stack([b1, b2, np.cross(b1, b2)], axis=-1)
        # axis-angle from the (here always well-defined) trace branch plus the log map
        cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
        ang = np.arccos(cos)
        v = np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                      rot[..., 1, 0] - rot[..., 0, 1]], -1)  # fmt: skip
        s = np.sin(ang)
        k = np.where(s > 1e-6, ang / (2 * np.where(s > 1e-6, s, 1.0)), 0.5)
        return v * k[..., None], rot

    return decode


def _alternated(a: Any, b: Any, calls: int = 200, rounds: int = 7) -> tuple[float, float]:
    """Best seconds per call of ``a()`` and ``b()``: rounds of ``calls`` calls each, dispatched
    back to back and blocked on at the end (a fit's loop does not return to Python between
    evaluations), the two alternating so that both see the same machine."""
    best = [float("inf"), float("inf")]
    for fn in (a, b):
        jax.block_until_ready(fn())
    for _ in range(rounds):
        for i, fn in enumerate((a, b)):
            t0 = time.perf_counter()
            out = [fn() for _ in range(calls)]
            jax.block_until_ready(out)
            best[i] = min(best[i], (time.perf_counter() - t0) / calls)
    return best[0], best[1]


def _face_free(problem: Any) -> Any:
    return eqx.tree_at(lambda p: p.joints, problem, problem.joints_no_face)


def _layouts_table(params: vposer.VPoserParams) -> str:
    """Value and gradient per evaluation (ms) of the decoder and of the stage objective, with
    and without the decoder's transposed weights, at 1, 2 and 8 rows (module docstring)."""
    import jsmplx
    from jsmplx import synthetic

    model = jsmplx.load_model(synthetic.model_path(layout="smplx"))
    plain = jsmplx.make_problem(model, jsmplx.BodyPrior(kind="vposer", vposer=params))
    both = jsmplx.make_problem(model, jsmplx.BodyPrior(
        kind="vposer", vposer=params, decoder=vposer.decoder_weights(params)))  # fmt: skip
    sched = jsmplx.default_schedule()
    n = plain.joint_map.shape[0]
    rng = np.random.default_rng(1)
    data = jsmplx.FrameData(
        keypoints=jnp.asarray(rng.uniform(300, 700, (n, 2)), jnp.float32),
        confidence=jnp.ones(n, jnp.float32), focal_length=jnp.float32(5000.0),
        center=jnp.asarray([500.0, 500.0], jnp.float32), image_height=jnp.float32(1000.0),
        init_depth=jnp.float32(10.0))  # fmt: skip

    def variables(rows: int) -> jsmplx.FitVariables:
        z = lambda k: jnp.asarray(rng.normal(size=(rows, k)) * 0.1, jnp.float32)  # noqa: E731
        transl = jnp.asarray(np.tile([0.0, 0.0, 10.0], (rows, 1)), jnp.float32)
        return jsmplx.FitVariables(
            transl=transl, global_orient=z(3), body=z(32), betas=z(model.num_betas),
            expression=z(model.num_expression_coeffs), jaw_pose=z(3), leye_pose=z(3),
            reye_pose=z(3), left_hand_pose=z(model.hand_dim),
            right_hand_pose=z(model.hand_dim))  # fmt: skip

    dec = jax.jit(jax.vmap(jax.value_and_grad(
        lambda z, w: jnp.sum(vposer.decode(params, z, w)[0] ** 2)), (0, None)))  # fmt: skip
    lines = ["Value and gradient per evaluation (ms, float32, one XLA device; best of 7 rounds "
             "of 200 calls dispatched back to back, baseline and new alternating), "
             "decoder weights in `(out, in)` layout only (baseline) against "
             "`decoder_weights` beside them:", "",
             "| rows | what | baseline (ms) | with `decoder_weights` (ms) | speed-up | "
             "max relative gradient difference |", "|---:|---|---:|---:|---:|---:|"]  # fmt: skip
    value = lambda vv, pr, w: jsmplx.objective(vv, data, w, pr)[0]  # noqa: E731
    f = jax.jit(jax.vmap(jax.value_and_grad(value), (0, None, None)))
    for rows in (1, 2, 8):
        v = variables(rows)
        cases = [("decoder", lambda pr, v=v: dec(v.body, pr.prior.decoder), plain, both)]
        for k in (2, 4):
            w = jsmplx.stage(sched, k)
            # stage 3 as the fit evaluates it: face keypoints weigh 0, so on the joints model
            # without the landmark corners (FitProblem.joints_no_face); built once, not per call
            pa, pb = (plain, both) if k == 4 else (_face_free(plain), _face_free(both))
            name = f"objective, stage {k + 1}" + (" (face-free)" if k < 4 else "")
            cases.append((name, lambda pr, v=v, w=w: f(v, pr, w), pa, pb))
        for name, fn, pa, pb in cases:
            ga = jax.tree_util.tree_leaves(fn(pa)[1])
            gb = jax.tree_util.tree_leaves(fn(pb)[1])
            rel = max(float(jnp.abs(a - b).max() / (jnp.abs(a).max() + 1e-30))
                      for a, b in zip(ga, gb, strict=True))  # fmt: skip
            t_a, t_b = _alternated(lambda fn=fn, pa=pa: fn(pa), lambda fn=fn, pb=pb: fn(pb))
            lines.append(f"| {rows} | {name} | {t_a * 1e3:.3f} | {t_b * 1e3:.3f} | "
                         f"{t_a / t_b:.2f}× | {rel:.1e} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-write", action="store_true", help="print only, do not append")
    args = ap.parse_args(argv)

    params = vposer.load_demo(jnp.float32)
    jdecode = jax.jit(jax.vmap(vposer.decode, (None, 0)))
    npdecode = _np_decoder(params)
    rows = []
    for b in (1, 1024):
        z = np.random.default_rng(0).normal(size=(b, 32)).astype(np.float32)
        zj = jnp.asarray(z)
        # same outputs (up to the axis-angle method near π, absent here)
        ref_aa, ref_rot = npdecode(z)
        got_aa, got_rot = jdecode(params, zj)
        err = float(np.abs(np.asarray(got_rot) - ref_rot).max())
        t_jax = timeit(lambda zj=zj: jdecode(params, zj))
        t_np = timeit(lambda z=z: npdecode(z))
        rows.append((b, b / t_jax, b / t_np, t_np / t_jax, t_jax * 1e3, err))
    body = [
        "Decode of the shipped demo prior (v2: 32 → 512 → 512 → 126 → 21 rotations + axis-angle),"
        " float32, best of 5; baseline: the same decoder in plain numpy in the same run."
        f" Load average at the start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores.",
        "",
        "| B | jsmplx latents/s | numpy latents/s | speed-up | jsmplx ms/call | max ΔR |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for b, tj, tn, ratio, ms, err in rows:
        body.append(f"| {b} | {tj:,.0f} | {tn:,.0f} | {ratio:.2f}× | {ms:.3f} | {err:.1e} |")
    body += ["", _layouts_table(params)]
    text = "\n".join(body)
    print(text)
    if not args.no_write:
        append_results("VPoser", text, command_line("vposer", argv))


if __name__ == "__main__":
    main()
