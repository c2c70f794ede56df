"""A synthetic male body fitted with the male model and with the neutral one: PA-v2v.

Synthetic frames of the male procedural body (random poses, male shapes ``β ~ N(0, I)`` of the
male shape space, exact 2D keypoints, true focal length) are fitted twice in the same run with
the same settings: once with SMPLX_MALE (the gendered model §9 selects for a confident person)
and once with SMPLX_NEUTRAL (the baseline: what the fit uses without a gender label). The
three procedural bodies share their topology, so PA-v2v (vertex-to-vertex error after a
similarity Procrustes alignment of the vertices, mm) compares the fitted mesh with the true
one directly (mm); body PA-MPJPE (22 body joints) is reported too. Frames whose limbs the fit
flips in depth have errors of 100+ mm with either model, so the median is the better summary.

    python -m benchmarks.gender [--frames 8] [--iters 100] [--no-record]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import jsmplx
from jsmplx import evaluate, openpose, synthetic, vposer

from ._common import append_results, command_line


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--iters", type=int, default=100, help="L-BFGS iterations per stage")
    ap.add_argument("--pca", type=int, default=6, help="hand PCA components")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args(argv)

    male = synthetic.model_path(gender="male")
    frames = synthetic.make_frames(args.frames, seed=args.seed, render=False, model_file=male,
                                   jit_forward=True)  # fmt: skip
    targets = np.stack([openpose.person_targets(f.keypoints["people"][0]) for f in frames])
    sizes = np.stack([f.ground_truth["image_size"] for f in frames]).astype(float)
    focal = np.array([float(f.ground_truth["focal_length"]) for f in frames])
    gt_v = np.stack([f.ground_truth["vertices"][0] for f in frames])
    gt_j = np.stack([f.ground_truth["joints"][0][:22] for f in frames])
    prior = jsmplx.BodyPrior(kind="vposer", vposer=vposer.load_demo())
    opts = jsmplx.FitOptions(max_iters=args.iters, camera_iters=min(args.iters, 30),
                             use_collision=False)  # fmt: skip
    res = {}
    for g in ("neutral", "male"):
        model = jsmplx.load_model(synthetic.model_path(gender=g), num_pca_comps=args.pca)
        t0 = time.perf_counter()
        out = jsmplx.fit(model, targets, sizes, prior=prior, focal_lengths=focal, options=opts,
                         batch_size=args.frames)  # fmt: skip
        dt = time.perf_counter() - t0
        res[g] = {
            "v2v": evaluate.v2v(out["vertices"], gt_v) * 1000,
            "mpjpe": evaluate.pa_mpjpe(out["joints"][:, :22], gt_j) * 1000,
            "time": dt,
        }
        print(g, {k: np.round(v, 1) for k, v in res[g].items()}, flush=True)
    rows = [
        "| model | PA-v2v per frame (mm) | median PA-v2v | mean PA-v2v | median body "
        "PA-MPJPE | fit time incl. compile (s) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for g in ("neutral", "male"):
        r = res[g]
        per = " ".join(f"{e:.1f}" for e in r["v2v"])
        med, mean, pj = np.median(r["v2v"]), r["v2v"].mean(), np.median(r["mpjpe"])
        rows.append(f"| SMPLX_{g.upper()} | {per} | {med:.1f} | {mean:.1f} | {pj:.1f} | "
                    f"{r['time']:.0f} |")  # fmt: skip
    better = int((res["male"]["v2v"] < res["neutral"]["v2v"]).sum())
    load = os.getloadavg()[0]
    text = (
        f"{args.frames} synthetic frames (seed {args.seed}) of the male procedural body, exact "
        f"2D, true focal length, demo VPoser, float32, {args.pca} hand PCA components, "
        f"{args.iters} L-BFGS iterations per stage, no collision term; fitted with the male "
        "model and, as the baseline in the same run, with the neutral one. The male model "
        f"gives the lower PA-v2v on {better} of {args.frames} frames. Times are upper bounds "
        f"(shared 2-core machine, load average {load:.1f}).\n\n" + "\n".join(rows)
    )
    print(text)
    if not args.no_record:
        append_results("Gendered model: male body, male vs neutral fit", text,
                       command_line("gender", argv))  # fmt: skip


if __name__ == "__main__":
    main()
