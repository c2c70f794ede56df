"""Accuracy on the fixed synthetic evaluation set (Table A.1 style) and the paper's ablations.

Every configuration fits the same frames of :func:`jsmplx._evalset.make_eval_set` (procedural
body, several focal lengths) with :func:`jsmplx._fit.fit` and is scored by
:func:`jsmplx.evaluate.evaluate_parts` against the true SMPL-X body: joint errors of body,
hands and face after a similarity alignment on the body joints or on body + hands + face
joints, and v2v under the same alignment (mm). Tables:

1. exact vs noisy 2D (pixel noise, dropped and wrong-confidence points), SMPL-X + VPoser;
2. body prior: VPoser (shipped demo) vs GMM (8 components, fitted by EM to poses of the
   same generator that trained the demo VPoser) vs L2 on the axis-angle pose;
3. body model: SMPL vs SMPL+H vs SMPL-X, the procedural body in the three layouts;
4. holistic vs part: all targets fitted together vs the body targets only (the hands and face
   then follow the body: what fitting them buys);
5. collision term off vs on: mean number of intersecting triangle pairs of the final meshes
   (the ground-truth meshes counted by the same detector) and the errors.

    python -m benchmarks.evaluation [--quick] [--frames 100] [--iters N] [--no-write]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jsmplx import evaluate as ev

from ._common import append_results, budget_text, command_line, fit_options
from .fit import demo_prior, eval_set, procedural_model


def fit_gmm(poses: np.ndarray, k: int = 8, iters: int = 40, seed: int = 0, reg: float = 1e-3):  # noqa: ANN201
    """Full-covariance GMM of ``poses`` (N, D) by EM (Dempster et al. 1977), initialised from
    ``k`` random samples; ``reg`` is added to every covariance diagonal. Returns a
    :class:`jsmplx.priors.GMMPrior` (via :func:`jsmplx.priors.make_gmm`)."""
    from jsmplx.priors import make_gmm

    rng = np.random.default_rng(seed)
    x = np.asarray(poses, np.float64)
    n, d = x.shape
    mu = x[rng.choice(n, k, replace=False)]
    cov = np.tile(np.cov(x.T) + reg * np.eye(d), (k, 1, 1))
    w = np.full(k, 1.0 / k)
    for _ in range(iters):
        chol = np.linalg.cholesky(cov)
        diff = x[None] - mu[:, None]  # (k, n, d)
        sol = np.linalg.solve(chol, np.swapaxes(diff, 1, 2))  # (k, d, n)
        maha = (sol**2).sum(1)
        logdet = 2 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
        logp = np.log(w)[:, None] - 0.5 * (maha + logdet[:, None] + d * np.log(2 * np.pi))
        logp -= logp.max(0, keepdims=True)
        r = np.exp(logp)
        r /= r.sum(0, keepdims=True)
        nk = r.sum(1) + 1e-12
        w = nk / n
        mu = (r @ x) / nk[:, None]
        diff = x[None] - mu[:, None]
        cov = np.einsum("kn,kni,knj->kij", r, diff, diff) / nk[:, None, None] + reg * np.eye(d)
    return make_gmm(mu, cov, w, dim=None)


def run_config(model: Any, es: Any, noisy: bool, prior: Any, iters: int | None, *,
               collision: bool = False, body_only: bool = False,
               collision_iters: int | None = None) -> dict[str, Any]:  # fmt: skip
    """Fit the frames of ``es`` with one configuration; the Table A.1 means (mm), colliding
    pairs, wall time."""
    from jsmplx import fit, make_problem, self_collision

    kw = {} if collision_iters is None else {"collision_iters": collision_iters}
    opts = fit_options(iters, use_collision=collision, **kw)
    coll = self_collision(model) if collision else None
    problem = make_problem(
        model, prior, collision=coll, use_hands=not body_only, use_face=not body_only
    )
    t = es.targets(noisy)
    t0 = time.perf_counter()
    out = fit(model, t, es.image_sizes, prior=prior, focal_lengths=es.focal_lengths, options=opts,
              problem=problem, batch_size=len(es))  # fmt: skip
    secs = time.perf_counter() - t0
    res = ev.evaluate_parts(out["joints"], es.joints, out["vertices"], es.vertices,
                            kind=model.kind, use_face_contour=model.use_face_contour,
                            gt_kind="smplx", gt_use_face_contour=True)  # fmt: skip
    tab = ev.mean_table(res)
    pairs = collision_counts(model, out["vertices"])
    return {"table": tab, "median": ev.mean_table(res, statistic="median"),
            "collisions": float(pairs.mean()),
            "colliding_frac": float((pairs > 0).mean()), "seconds": secs,
            "loss": float(np.median(out["loss"]))}  # fmt: skip


def mean_pose_result(model: Any, es: Any) -> dict[str, dict[str, np.ndarray]]:
    """:func:`jsmplx.evaluate.evaluate_parts` of the unfitted body (zero pose, shape and
    expression) against every frame of ``es``: the baseline a fit must beat."""
    import jsmplx

    out = jsmplx.forward(model, jsmplx.SMPLXParams())
    n = len(es)
    j = np.broadcast_to(np.asarray(out.joints), (n, *out.joints.shape))
    v = np.broadcast_to(np.asarray(out.vertices), (n, *out.vertices.shape))
    return ev.evaluate_parts(j, es.joints, v, es.vertices, kind=model.kind,
                             use_face_contour=model.use_face_contour, gt_kind="smplx",
                             gt_use_face_contour=True)  # fmt: skip


_DETECT: dict[Any, Any] = {}


def collision_counts(model: Any, vertices: np.ndarray) -> np.ndarray:
    """Number of intersecting triangle pairs (part-filtered BVH detection of the fit's
    collision set-up) of each mesh ``(N, V, 3)`` of ``model``'s topology."""
    from jsmplx import self_collision

    key = (model.num_vertices, int(model.faces.shape[0]))
    if key not in _DETECT:
        sc = self_collision(model)
        _DETECT[key] = jax.jit(jax.vmap(lambda v: sc.detect(v)[1]))
    counts = _DETECT[key](jnp.asarray(vertices, model.v_template.dtype))
    return np.asarray(counts)


METRICS = ("mpjpe_body", "mpjpe_hands", "mpjpe_face", "v2v")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="4 frames, 10 iterations per stage, exact/noisy and collision tables "
        "only (the prior, model and part ablations need the full run)",
    )
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument(
        "--iters",
        type=int,
        default=None,
        help="L-BFGS iterations of every stage (default: the library's budget)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip", default="", help="comma list of: prior,model,part,collision")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    n, iters = (4, 10) if args.quick else (args.frames, args.iters)
    iters_text = budget_text(fit_options(iters))
    if iters is None:
        iters_text = f"the default budget ({iters_text})"
    skip = set(args.skip.split(","))
    if args.quick:
        skip |= {"prior", "model", "part"}
    t_start = time.perf_counter()
    es = eval_set(n, args.seed)
    smplx = procedural_model("smplx")
    vp = demo_prior()
    sections: list[str] = []

    def log(name: str, r: dict[str, Any]) -> None:
        t = r["table"]
        print(f"{name:28s} v2v(body-aligned) {t['body'].get('v2v', float('nan')):7.1f} mm  "
              f"body {t['body']['mpjpe_body']:6.1f}  pairs {r['collisions']:.1f}  "
              f"{r['seconds']:.0f} s",
              flush=True)  # fmt: skip

    base = {}
    for noisy in (False, True):
        base[noisy] = run_config(smplx, es, noisy, vp, iters)
        log(f"SMPL-X VPoser {'noisy' if noisy else 'exact'}", base[noisy])
    mean_pose = mean_pose_result(smplx, es)
    rows = {"mean pose (no fit; baseline)": ev.mean_table(mean_pose),
            "exact 2D": base[False]["table"], "noisy 2D": base[True]["table"]}  # fmt: skip
    med = {"mean pose (no fit; baseline)": ev.mean_table(mean_pose, statistic="median"),
           "exact 2D": base[False]["median"], "noisy 2D": base[True]["median"]}  # fmt: skip
    sections.append(
        "**Exact vs noisy 2D** (SMPL-X, demo VPoser; means over the frames)\n\n"
        + ev.format_table(rows, METRICS)
        + "\n\nThe same, medians over the frames:\n\n"
        + ev.format_table(med, METRICS)
    )

    if "prior" not in skip:
        from jsmplx import BodyPrior, sample_body_poses

        gmm = fit_gmm(sample_body_poses(20000, seed=123), k=8)
        rows = {"VPoser (demo)": base[True]["table"]}
        for name, prior in (
            ("GMM (8, EM)", BodyPrior(kind="gmm", gmm=gmm)),
            ("L2", BodyPrior(kind="l2")),
        ):
            r = run_config(smplx, es, True, prior, iters)
            log(name, r)
            rows[name] = r["table"]
        sections.append("**Body prior** (noisy 2D)\n\n" + ev.format_table(rows, METRICS))

    if "model" not in skip:
        rows = {}
        for layout in ("smpl", "smplh"):
            r = run_config(procedural_model(layout), es, True, vp, iters)
            log(layout, r)
            rows[{"smpl": "SMPL", "smplh": "SMPL+H"}[layout]] = r["table"]
        rows["SMPL-X"] = base[True]["table"]
        sections.append("**Body model** (noisy 2D; a layout's missing parts are –; SMPL's hand "
                        "targets and SMPL/SMPL+H face targets are not fitted)\n\n"
                        + ev.format_table(rows, METRICS))  # fmt: skip

    if "part" not in skip:
        r = run_config(smplx, es, True, vp, iters, body_only=True)
        log("body targets only", r)
        rows = {"holistic (all targets)": base[True]["table"], "body targets only": r["table"]}
        sections.append("**Holistic vs part** (noisy 2D)\n\n" + ev.format_table(rows, METRICS))

    if "collision" not in skip:
        runs = [("off", base[True])]
        r = run_config(smplx, es, True, vp, iters, collision=True)
        log("collision on", r)
        runs.append(("on", r))
        full = fit_options(iters).max_iters
        if fit_options(iters).collision_iters != full:
            # the default budget gives the collision stages fewer iterations than the plain
            # ones; the same budget as with the term off isolates the term itself
            r2 = run_config(smplx, es, True, vp, iters, collision=True, collision_iters=full)
            log("collision on, full budget", r2)
            runs.append((f"on, {full} iterations in the collision stages too", r2))
        gt = collision_counts(smplx, es.vertices)
        lines = ["| collision term | intersecting pairs (mean) | frames with pairs | "
                 "v2v body-aligned (mm) | v2v all-aligned (mm) | PA-MPJPE (mm) |",
                 "|---|---|---|---|---|---|"]  # fmt: skip
        for name, x in runs:
            t = x["table"]
            cells = (f"{x['collisions']:.1f}", f"{100 * x['colliding_frac']:.0f} %",
                     f"{t['body']['v2v']:.1f}", f"{t['body_hands_face']['v2v']:.1f}",
                     f"{t['self']['pa_mpjpe']:.1f}")  # fmt: skip
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append(
            f"| ground truth | {gt.mean():.1f} | {100 * (gt > 0).mean():.0f} % | – | – | – |"
        )
        sections.append("**Collision term** (noisy 2D)\n\n" + "\n".join(lines))

    elapsed = time.perf_counter() - t_start
    body = (
        f"Fixed synthetic evaluation set: {n} frames, seed {args.seed}, focal lengths "
        f"{sorted(set(es.focal_lengths.tolist()))} px, 640×640; noisy 2D = {es.noise}. "
        f"Procedural body, float32, {iters_text}. Errors in mm after a "
        "similarity Procrustes alignment estimated on the body joints (body) or on body + hands + "
        "face joints (all), applied to joints and vertices (`jsmplx.evaluate.evaluate_parts`).\n\n"
        + "\n\n".join(sections)
        + f"\n\nWall time of this benchmark: {elapsed:.0f} s."
    )
    body = body.replace("(body)", "(body-aligned)").replace("(body_hands_face)", "(all-aligned)")
    print(body)
    if not args.no_write:
        cmd = command_line("evaluation", argv)
        append_results("Evaluation and ablations (Table A.1 style)", body, cmd)


if __name__ == "__main__":
    main()
