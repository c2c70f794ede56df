"""Body accuracy per keypoint format: does each detector layout recover the body as OpenPose does?

The same synthetic frames (:func:`jsmplx.make_eval_set`: procedural body of official size,
several focal lengths) are observed by a detector of each format of :mod:`jsmplx.keypoints`:
its keypoints are placed on the true body where that detector puts them
(:func:`jsmplx.keypoints.detector_points`; COCO hips, also those of OpenPose's COCO-18 model,
on the hip surface, :func:`jsmplx.keypoints.lateral_hip_vertices`), projected exactly
(confidence 1, 0 outside the image), converted to the SMPLify-X targets by the format's
mapping (:func:`jsmplx.keypoints.to_targets`) and fitted by :func:`jsmplx.fit` with the
format's problem (:func:`jsmplx.keypoints.format_problem`: surface hips fitted to their
surface vertices), the library's default search and stopping (``--iters`` caps the stages).
The baseline in the same run is the OpenPose path: the exact OpenPose targets of the set.
Reported: body PA-MPJPE (the 22 body joints, similarity-aligned, mm), mean and median over the
frames, the ratio of the mean to the OpenPose path's and the median per-frame difference.
Ablations: the surface hips not fitted (the problem of the OpenPose path, where hips have no
weight), and a detector that puts the hips elsewhere on the surface than the fitter assumes
(``lateral_hip_vertices`` 2 cm and 7 cm below the hip joint instead of 4 cm), and other
weights of the surface hips (``--hip-weights``, on coco17), and BODY_25 without its six foot
points (big toes, small toes, heels: what COCO-17 and COCO-18 lack beside the neck and mid-hip).
``--oracle K``: every one of the first K hypotheses of every frame fitted as its own row
(:func:`jsmplx.fit_rows`, the format's problem) for the OpenPose path, BODY_25 without feet and
coco17; reported are the row the search would pick (lowest final loss, no pruning) and the
row closest to the ground truth (an oracle: what a perfect choice among the K starting points
could reach).

    python -m benchmarks.formats [--quick] [--frames N] [--iters N] [--no-write] [--no-ablation]
        [--hip-weights W1,W2,...] [--oracle K] [--everyday]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax.numpy as jnp
import numpy as np

import jsmplx
from jsmplx import evaluate, keypoints, synthetic, vposer

from ._common import append_results, budget_text, command_line, fit_each_hypothesis, fit_options

FORMATS = ("openpose25", "openpose18", "coco17", "coco_wholebody133")


def detections(
    es: jsmplx.EvalSet, fmt: keypoints.KeypointFormat, hip_ids: tuple[int, int]
) -> np.ndarray:
    """Exact 2D keypoints ``(N, K, 3)`` of ``fmt`` on the frames of ``es`` (confidence 1 inside
    the image, 0 outside or where the format's point has no SMPL-X counterpart)."""
    p3 = keypoints.detector_points(fmt, es.joints, es.vertices, hip_ids)
    f = es.focal_lengths[:, None, None]
    c = es.image_sizes[:, None, :] / 2.0
    uv = f * p3[..., :2] / p3[..., 2:3] + c
    size = es.image_sizes[:, None, :]
    inside = np.isfinite(uv).all(-1) & (uv >= 0).all(-1) & (uv <= size).all(-1)
    return np.where(inside[..., None], np.concatenate([uv, np.ones_like(uv[..., :1])], -1), 0.0)


#: BODY_25 indices of the foot points: left big toe, left small toe, left heel, then the right
FOOT_POINTS = (19, 20, 21, 22, 23, 24)

#: BODY_25 without its big toes, small toes and heels (ablation: what feet-less layouts miss):
#: the same layout with the foot points unused; fitted with the problem of the OpenPose path
FEETLESS = dataclasses.replace(
    keypoints.get_format("openpose25"), name="openpose25, no feet",
    slots=tuple(-1 if i in FOOT_POINTS else s
                for i, s in enumerate(keypoints.get_format("openpose25").slots)),
)  # fmt: skip


def format_targets(
    es: jsmplx.EvalSet, fmt: keypoints.KeypointFormat, hip_ids: tuple[int, int]
) -> np.ndarray:
    """SMPLify-X targets of ``fmt``'s exact detections on the frames of ``es``."""
    return keypoints.to_targets(detections(es, fmt, hip_ids), fmt)


def oracle_table(
    model: jsmplx.SMPLXModel, prior: jsmplx.BodyPrior, es: jsmplx.EvalSet, opts: jsmplx.FitOptions,
    k: int, hip_ids: tuple[int, int], base_mean: float,
) -> str:  # fmt: skip
    """Every one of the first ``k`` hypotheses of every frame of ``es`` as its own row
    (:func:`jsmplx.fit_rows`) for the OpenPose path, BODY_25 without feet and coco17: the
    body PA-MPJPE of the lowest-loss row (the search without pruning) and of the row nearest
    the ground truth (oracle). Returns a markdown table."""
    sets = [("OpenPose path", es.targets_exact, None),
            ("openpose25 without feet", format_targets(es, FEETLESS, hip_ids), None),
            ("coco17", format_targets(es, keypoints.get_format("coco17"), hip_ids), "coco17")]
    lines = [f"Every one of the first {k} hypotheses of every frame as its own row "
             "(`jsmplx.fit_rows`, same budget; mean pose as body start where the hypothesis "
             "names none): body PA-MPJPE mean / median (mm) of the row with the lowest final "
             "loss (what the search picks, no pruning) and of the row nearest the ground truth "
             "(oracle: the best a perfect choice among these starting points could do).\n",
             "| targets | lowest loss of K | / OpenPose path (default search) | oracle of K "
             "| / OpenPose path (default search) |",
             "|---|---|---:|---|---:|"]  # fmt: skip
    for name, targets, fmt in sets:
        problem = jsmplx.make_problem(model, prior)
        if fmt is not None:
            problem = keypoints.format_problem(problem, fmt)
        err, res = fit_each_hypothesis(problem, targets, es.image_sizes, es.focal_lengths,
                                       es.joints, k, opts)  # fmt: skip
        n = len(targets)
        loss = np.asarray(res.loss).reshape(n, k)
        picked = err[np.arange(n), np.argmin(np.where(np.isfinite(loss), loss, np.inf), 1)]
        best = err.min(1)
        lines.append(f"| {name} | {picked.mean():.1f} / {np.median(picked):.1f} | "
                     f"{picked.mean() / base_mean:.3f} | {best.mean():.1f} / "
                     f"{np.median(best):.1f} | {best.mean() / base_mean:.3f} |")  # fmt: skip
        print(lines[-1], flush=True)
    return "\n".join(lines) + "\n\n"


def everyday_set() -> jsmplx.EvalSet:
    """The eight everyday poses of issue 12 (:data:`benchmarks.hypotheses.EVERYDAY_POSES`,
    1000×1000 px, f = 5000 px) as an :class:`jsmplx.EvalSet` with exact targets only (its noisy
    targets are the exact ones), joints with the face contour and vertices of the true body."""
    from .fit import procedural_model
    from .hypotheses import EVERYDAY_POSES, hard_frames

    ev = hard_frames(procedural_model(use_face_contour=True), (5000.0,), EVERYDAY_POSES, 1000)
    return jsmplx.EvalSet(
        seed=0, targets_exact=ev["targets"], targets_noisy=ev["targets"],
        image_sizes=ev["sizes"], focal_lengths=ev["focal"], joints=ev["joints_all"],
        vertices=ev["vertices"], params={}, noise=jsmplx.NoiseOptions(),
    )  # fmt: skip


def body_error_mm(res: dict, es: jsmplx.EvalSet) -> np.ndarray:
    """Per-frame body PA-MPJPE (22 body joints, similarity-aligned) in mm."""
    nb = 22
    return np.asarray(evaluate.pa_mpjpe(res["joints"][:, :nb], es.joints[:, :nb])) * 1000.0


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 frames, 10 iterations per stage")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-write", action="store_true", help="do not append to RESULTS.md")
    ap.add_argument("--no-ablation", action="store_true", help="skip the ablation rows")
    ap.add_argument("--hip-weights", type=lambda a: [float(x) for x in a.split(",")], default=[],
                    help="comma-separated surface-hip weights to try on coco17 (ablation rows)")
    ap.add_argument("--everyday", action="store_true",
                    help="the eight everyday poses of issue 12 (benchmarks.hypotheses, "
                    "1000 px, f = 5000) instead of the evaluation set")  # fmt: skip
    ap.add_argument("--oracle", type=int, default=0,
                    help="also fit each of the first K hypotheses as its own row (0: off)")
    ap.add_argument("--no-carry", action="store_true",
                    help="restart the L-BFGS memory at every stage (FitOptions.carry_memory "
                    "off; the baseline of that option)")
    args = ap.parse_args(argv)
    n = args.frames or (4 if args.quick else 12)
    iters = args.iters or (10 if args.quick else 30)
    t_start = time.perf_counter()

    model = jsmplx.load_model(synthetic.model_path(), dtype=jnp.float32)
    prior = jsmplx.BodyPrior(kind="vposer", vposer=vposer.load_demo())
    es = everyday_set() if args.everyday else jsmplx.make_eval_set(n, seed=args.seed)
    n = len(es)
    v_rest = np.asarray(model.v_template)
    j_rest = np.asarray(model.j_regressor) @ v_rest
    hip_ids = keypoints.lateral_hip_vertices(v_rest, j_rest)
    opts = fit_options(iters, use_collision=False, carry_memory=not args.no_carry)
    problem = jsmplx.make_problem(model, prior)

    def run(targets: np.ndarray, prob: jsmplx.FitProblem, fmt: str | None = None) -> np.ndarray:
        res = jsmplx.fit(model, targets, es.image_sizes, prior=prior,
                         focal_lengths=es.focal_lengths, options=opts, batch_size=n,
                         problem=prob, keypoint_format=fmt)  # fmt: skip
        return body_error_mm(res, es)

    rows: list[tuple[str, str, np.ndarray]] = []
    t0 = time.perf_counter()
    base_err = run(es.targets_exact, problem)
    rows.append(("OpenPose path (baseline)", "BODY_25 + hands + face, exact", base_err))
    print(f"baseline: {rows[-1][2].mean():.1f} mm ({time.perf_counter() - t0:.0f} s)", flush=True)
    for name in FORMATS:
        fmt = keypoints.get_format(name)
        rows.append((name, fmt.description, run(format_targets(es, fmt, hip_ids), problem, name)))
        print(f"{name}: {rows[-1][2].mean():.1f} mm", flush=True)
    coco = keypoints.get_format("coco17")
    ablations = [] if args.no_ablation else [
        (keypoints.get_format(name), "surface hips not fitted", hip_ids, problem)
        for name in ("openpose18", "coco17", "coco_wholebody133")
    ] + [
        (FEETLESS, "BODY_25 without its six foot points (the other points exact)", hip_ids,
         problem)
    ] + [
        (coco, f"detector hips {d * 100:g} cm below the hip joint (fitter: 4 cm)",
         keypoints.lateral_hip_vertices(v_rest, j_rest, drop=d), None)
        for d in (0.02, 0.07)
    ] + [
        (dataclasses.replace(coco, weights=tuple(
            w if "hip" in nm else x for nm, x in zip(coco.names, coco.weights, strict=True))),
         f"surface hip weight {w:g} (registry: {keypoints.SURFACE_HIP_WEIGHT:g})", hip_ids, None)
        for w in args.hip_weights
    ]  # fmt: skip
    for fmt, what, det_ids, prob in ablations:
        targets = format_targets(es, fmt, det_ids)
        err = run(targets, problem, fmt.name) if prob is None else run(targets, prob)
        rows.append((f"{fmt.name}, ablation", what, err))
        print(f"{fmt.name} ({what}): {rows[-1][2].mean():.1f} mm", flush=True)

    oracle = "" if not args.oracle else oracle_table(
        model, prior, es, opts, args.oracle, hip_ids, base_mean=rows[0][2].mean())
    base = rows[0][2].mean()
    lines = ["| format | keypoints used | body PA-MPJPE mean (mm) | median (mm) | mean / OpenPose "
             "path | median of per-frame difference (mm) |",
             "|---|---|---:|---:|---:|---:|"]  # fmt: skip
    for name, what, err in rows:
        lines.append(f"| {name} | {what} | {err.mean():.1f} | {np.median(err):.1f} | "
                     f"{err.mean() / base:.3f} | {np.median(err - rows[0][2]):+.1f} |")  # fmt: skip
    wall = time.perf_counter() - t_start
    import os

    load = os.getloadavg()
    budget = budget_text(opts.for_schedule(jsmplx.default_schedule()))
    frames = ("the eight everyday poses of issue 12, rebuilt (`benchmarks.hypotheses."
              "EVERYDAY_POSES`; 1000×1000 px, f = 5000 px)" if args.everyday else
              f"{n} synthetic frames of the fixed evaluation set (seed {args.seed}, focal "
              f"lengths {sorted(set(es.focal_lengths.tolist()))} px, 640×640)")  # fmt: skip
    memory = "carried across stages" if opts.carry_memory else "restarted at every stage"
    body = (
        f"{frames[0].upper()}{frames[1:]}, procedural body (official "
        f"size), float32, demo VPoser, no collision term, {budget}. "
        "Each format's detector places its keypoints on the true body (COCO and OpenPose "
        f"COCO-18 hips on the hip surface, vertices {hip_ids}), projected exactly; the surface "
        f"hips are fitted to those vertices (weight {keypoints.SURFACE_HIP_WEIGHT}); weight of "
        f"the mid-hip derived from two hips: {keypoints.MIDHIP_WEIGHT}; search: "
        f"{opts.hypotheses} hypotheses, {opts.keep} kept after stage {opts.prune_after}; "
        f"L-BFGS memory {memory}. "
        "Per-frame errors vary a lot (depth "
        "ambiguities of single views), so the table also gives the median and the paired "
        "per-frame difference to the OpenPose path.\n\n" + "\n".join(lines) + "\n\n" + oracle +
        f"Wall time {wall:.0f} s; load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} "
        "(shared machine: times are upper bounds).\n"
    )  # fmt: skip
    print(body)
    if not args.no_write:
        append_results("Keypoint formats: surface hips, body accuracy per format", body,
                       command_line("formats"))  # fmt: skip
    return {name: float(err.mean()) for name, _, err in rows}


if __name__ == "__main__":
    main()
