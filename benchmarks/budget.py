"""Accuracy and time of the fit against the L-BFGS iteration budget per stage.

Exact 2D keypoints of synthetic frames of the procedural body (true focal length), the demo
VPoser, no collision term; for each budget the body PA-MPJPE per frame (mm, similarity
aligned on the 22 body joints), the median 2D body reprojection error (px) and the time per
frame of a compiled batched call. The baseline, in the same run, is the mean pose (no fit).

    python -m benchmarks.budget [--quick] [--frames 8] [--budgets 30,100,150] [--no-record]
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np

import jsmplx
from jsmplx import BodyPrior, evaluate, fit, openpose, project, synthetic, vposer

from ._common import append_results, command_line, fit_options


def _targets(frames: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t, sizes, focal, gt = [], [], [], []
    for fr in frames:
        t.append(openpose.person_targets(fr.keypoints["people"][0]))
        sizes.append(fr.ground_truth["image_size"])
        focal.append(float(fr.ground_truth["focal_length"]))
        gt.append(fr.ground_truth["joints"][0][:127])
    return np.stack(t), np.stack(sizes).astype(float), np.array(focal), np.stack(gt)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--budgets", default="30,100,150")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--pca", type=int, default=12, help="hand PCA components (CLI default 12)")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="4 frames, one budget of 10, 6 hand PCA components (the compiled program of "
        "`benchmarks.fit --quick` is reused)",
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.budgets, args.pca = 4, "10", 6
    frames = synthetic.make_frames(args.frames, seed=args.seed, render=False)
    model = jsmplx.load_model(synthetic.model_path(), num_pca_comps=args.pca)
    targets, sizes, focal, gt = _targets(frames)
    prior = BodyPrior(kind="vposer", vposer=vposer.load_demo())
    body = slice(0, 22)
    rest = np.asarray(jsmplx.forward(model, jsmplx.SMPLXParams()).joints)[body]
    base = evaluate.pa_mpjpe(np.broadcast_to(rest, gt[:, body].shape), gt[:, body]) * 1000
    jmap = openpose.model_joint_map("smplx")
    rows = [
        "| iterations per stage | body PA-MPJPE per frame (mm) | median | mean | median 2D body "
        f"error (px) | s / frame (B = {args.frames}) |",
        "|---:|---|---:|---:|---:|---:|",
        f"| 0 (mean pose) | {' '.join(f'{e:.0f}' for e in base)} | {np.median(base):.1f} | "
        f"{base.mean():.1f} | – | – |",
    ]
    for budget in [int(b) for b in args.budgets.split(",")]:
        opts = fit_options(budget, use_collision=False)
        kw = dict(prior=prior, focal_lengths=focal, options=opts, batch_size=args.frames)
        fit(model, targets, sizes, **kw)  # compile
        t0 = time.perf_counter()
        out = fit(model, targets, sizes, **kw)
        dt = (time.perf_counter() - t0) / args.frames
        err = evaluate.pa_mpjpe(out["joints"][:, body], gt[:, body]) * 1000
        px = []
        for i in range(args.frames):
            x = project(jnp.asarray(out["joints"][i][jmap]), focal[i], jnp.asarray(sizes[i] / 2),
                        jnp.zeros(3))  # fmt: skip
            px.append(np.median(np.linalg.norm(np.asarray(x) - targets[i, :, :2], axis=-1)[:25]))
        rows.append(
            f"| {budget} | {' '.join(f'{e:.0f}' for e in err)} | {np.median(err):.1f} | "
            f"{err.mean():.1f} | {np.median(px):.2f} | {dt:.3f} |"
        )
        print(rows[-1], flush=True)
    body_text = (
        f"{args.frames} synthetic frames (seed {args.seed}) of the procedural body, exact 2D, true "
        f"focal length, demo VPoser, float32, {args.pca} hand PCA components, no collision "
        "term, camera stage min(30, budget) iterations. "
        "Baseline in the same run: the mean pose. Large per-frame errors are limbs flipped in "
        "depth (a 5000 px focal length is nearly orthographic) and unusual generated poses.\n\n"
        + "\n".join(rows)
    )
    if not args.no_record:
        cmd = command_line("budget", argv)
        append_results("Fit accuracy against the iteration budget", body_text, cmd)


if __name__ == "__main__":
    main()
