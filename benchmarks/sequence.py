"""Video fitting: per-frame against sequence fitting on synthetic videos of the embedded body.

Synthetic walking / turning / reaching motions (``jsmplx.sequence.make_sequence``: 3 px noise,
10 % dropped points, a short occlusion), the demo VPoser, no collision term on either side.

1. One person, ``--frames`` frames (default 300). Sequence: ``jsmplx.sequence.run_sequence``
   on the data folder, end to end (reading, tracking, per-frame warm start, window solve,
   per-frame results with meshes, AMASS files), compilation included (the first JAX work of
   the process, no persistent cache). Baseline, same run: ``jsmplx.fit`` per frame with the
   default budget (first call, compilation included) on the same keypoints; occluded frames
   have no per-frame fit and are left out of the per-frame metrics.
2. Two persons whose paths cross, ``--frames2`` frames: identity switches of the tracker, and
   per track the same metrics.
3. ``--sweep``: temporal weights on a short video (the defaults of ``jsmplx.sequence`` and
   ``FitConfig`` come from this table).

Metrics: PA-MPJPE (mm, 22 body joints, per-frame similarity alignment), acceleration error
(mm/frame², root-relative body joints), shape spread (mean std of the betas along a track),
identity switches, frames/s.

    python -m benchmarks.sequence [--frames 300] [--frames2 120] [--sweep] [--no-record]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import tempfile
import time

import numpy as np

import jsmplx
from jsmplx import openpose, synthetic, vposer
from jsmplx import sequence as sq

from ._common import append_results, command_line


def _person_targets(seq: sq.SyntheticSequence, person: int) -> np.ndarray:
    """(T, 118, 3) targets of one true person (zero rows where it is not detected)."""
    out = np.zeros((len(seq.frames), 118, 3))
    for i, (fr, who) in enumerate(zip(seq.frames, seq.truth, strict=True)):
        if person in who:
            out[i] = openpose.person_targets(fr["people"][who.index(person)])
    return out


def _per_frame(model, prior, targets: np.ndarray, size) -> tuple[dict, float]:
    seen = targets[..., 2].max(-1) > 0
    t0 = time.perf_counter()
    res = jsmplx.fit(model, targets[seen], np.asarray(size, float), prior=prior,
                     options=jsmplx.FitOptions(use_collision=False))  # fmt: skip
    return {"seen": seen, **res}, time.perf_counter() - t0


def _row(name: str, m: dict, fps: float | None, extra: str = "") -> str:
    f = "–" if fps is None else f"{fps:.2f}"
    return (f"| {name} | {m['pa_mpjpe_mm']:.1f} | {m['accel_error_mm']:.2f} | "
            f"{m.get('betas_std', 0.0):.3f} | {f} | {extra} |")  # fmt: skip


def _metrics_seen(joints: np.ndarray, gt: np.ndarray, seen: np.ndarray, betas=None) -> dict:
    """Metrics over the frames with a per-frame fit; the acceleration error only over runs of
    consecutive such frames (triples t−1, t, t+1 all seen)."""
    full = np.zeros_like(gt)
    full[seen] = joints
    m = sq.sequence_metrics(full[seen], gt[seen], betas)
    trip = seen[2:] & seen[1:-1] & seen[:-2]
    acc = sq.acceleration_error(full[:, :22], gt[:, :22])[trip]
    m["accel_error_mm"] = float(acc.mean() * 1000)
    return m


def _load_avg() -> str:
    a = os.getloadavg()
    return f"{a[0]:.1f} / {a[1]:.1f} / {a[2]:.1f}"


def _warm_start_sweep(args: argparse.Namespace) -> None:
    """PA-MPJPE and acceleration error of the two crossing persons against
    ``sequence_init_hypotheses`` and ``sequence_iters`` (the other settings: defaults)."""
    base = jsmplx.FitConfig()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="jsmplx_seq_"))
    seq2 = sq.make_sequence(args.frames2, persons=2, seed=args.seed + 1,
                            focal_length=base.focal_length)  # fmt: skip
    sq.write_sequence(seq2, tmp / "two")
    rows = ["| warm-start hypotheses | window iterations | person 0 PA-MPJPE / accel | person 1 "
            "PA-MPJPE / accel | wall (s) |", "|---:|---:|---|---|---:|"]  # fmt: skip
    for k, it in ((1, 30), (1, 60), (1, 100), (2, 60), (4, 30), (4, 60)):
        cfg = dataclasses.replace(base, sequence_init_hypotheses=k, sequence_iters=it)
        t0 = time.perf_counter()
        run = sq.run_sequence(tmp / "two", tmp / f"out_{k}_{it}", cfg, quiet=True)
        t = time.perf_counter() - t0
        ev = sq.evaluate_run(run, seq2.truth, [g["joints"] for g in seq2.ground_truth])
        acc = {m["person"]: m for m in ev["track_accuracy"]}
        cells = [f"{acc[p]['pa_mpjpe_mm']:.1f} / {acc[p]['accel_error_mm']:.1f}" if p in acc
                 else "–" for p in (0, 1)]  # fmt: skip
        rows.append(f"| {k} | {it} | {cells[0]} | {cells[1]} | {t:.0f} |")
        print(rows[-1], flush=True)
    text = "\n".join([
        f"Two persons whose paths cross, {args.frames2} frames (seed {args.seed + 1}), "
        "`run_sequence` with the default config except the two settings of each row; "
        f"PA-MPJPE (mm) / acceleration error (mm/frame²) per person. Load average at the end: "
        f"{_load_avg()} (wall times are upper bounds when loaded).", "", *rows])  # fmt: skip
    print(text)
    if not args.no_record:
        append_results("Video: warm-start hypotheses and window iterations", text,
                       command_line("sequence", sys.argv[1:]))  # fmt: skip


def _time_only(args: argparse.Namespace) -> None:
    """Frames/s of the one-person sequence, end to end (compilation included, fresh process),
    with the defaults and with the earlier defaults in the same run."""
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="jsmplx_seq_"))
    seq = sq.make_sequence(args.frames, persons=1, seed=args.seed,
                           focal_length=jsmplx.FitConfig().focal_length)
    sq.write_sequence(seq, tmp / "one")
    gt = seq.ground_truth[0]["joints"][:, :22]
    new = jsmplx.FitConfig()
    old = dataclasses.replace(new, sequence_init_hypotheses=1, sequence_iters=30)
    rows = ["| settings | frames/s (end to end) | wall (s) | read+track / fit / write (s) | "
            "PA-MPJPE (mm) | accel error (mm/frame²) | load average before → after |",
            "|---|---:|---:|---|---:|---:|---|"]  # fmt: skip
    for name, cfg in (("defaults", new), ("earlier defaults (baseline)", old)):
        load0 = _load_avg()
        t0 = time.perf_counter()
        run = sq.run_sequence(tmp / "one", tmp / f"out_{len(rows)}", cfg, quiet=True)
        t = time.perf_counter() - t0
        res = run.results[0]
        m = sq.sequence_metrics(res["joints"], gt, res["var_betas"])
        tm = run.timing
        rows.append(f"| {name}: {cfg.sequence_init_hypotheses} hypotheses, "
                    f"{cfg.sequence_iters} iterations | {args.frames / t:.2f} | {t:.0f} | "
                    f"{tm['read_track_s']:.1f} / {tm['fit_s']:.0f} / {tm['write_s']:.0f} | "
                    f"{m['pa_mpjpe_mm']:.1f} | {m['accel_error_mm']:.2f} | {load0} → "
                    f"{_load_avg()} |")  # fmt: skip
        print(rows[-1], flush=True)
    text = "\n".join([
        f"One person, {args.frames} frames (seed {args.seed}), `run_sequence` (what `jsmplx fit "
        "--sequence` runs) in this process, compilation included; the earlier defaults run "
        "second and reuse the programs whose shapes agree.", "", *rows])  # fmt: skip
    print(text)
    if not args.no_record:
        append_results("Video: 300-frame sequence end to end (time only)", text,
                       command_line("sequence", sys.argv[1:]))  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--frames2", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--sweep-frames", type=int, default=48)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--time-only", action="store_true",
                    help="only the one-person sequence end to end, with the defaults and, as "
                         "the baseline, the earlier defaults (1 hypothesis, 30 iterations)")
    ap.add_argument("--warm-start-sweep", action="store_true",
                    help="only the two crossing persons, against the warm-start hypotheses "
                         "and the window iterations")
    args = ap.parse_args(argv)
    if args.warm_start_sweep:
        _warm_start_sweep(args)
        return
    if args.time_only:
        _time_only(args)
        return
    t_all = time.perf_counter()
    cfg = jsmplx.FitConfig()
    lines = []
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="jsmplx_seq_"))

    # 1. one person, end to end
    seq = sq.make_sequence(args.frames, persons=1, seed=args.seed, focal_length=cfg.focal_length)
    sq.write_sequence(seq, tmp / "one")
    load0 = _load_avg()
    t0 = time.perf_counter()
    run = sq.run_sequence(tmp / "one", tmp / "one_out", cfg, quiet=True)
    t_seq = time.perf_counter() - t0
    load1 = _load_avg()
    gt = seq.ground_truth[0]["joints"][:, :22]
    res = run.results[0]
    m_seq = sq.sequence_metrics(res["joints"], gt, res["var_betas"])
    seen = ~res["missing"]
    model = jsmplx.load_model(synthetic.model_path(), num_pca_comps=cfg.num_pca_comps)
    prior = jsmplx.BodyPrior(kind="vposer", vposer=vposer.load_demo())
    tg = _person_targets(seq, 0)
    pf, t_pf = _per_frame(model, prior, tg, seq.image_size)
    m_pf = _metrics_seen(pf["joints"][:, :22], gt, pf["seen"], pf["var_betas"])
    m_seq_seen = sq.sequence_metrics(res["joints"][seen], gt[seen])
    n = args.frames
    lines += [
        f"One person, {n} frames (640×480, f = {cfg.focal_length:g}), "
        f"{int((~seen).sum())} frames occluded (no detection). Sequence options: window "
        f"{cfg.sequence_window}, stride {cfg.sequence_stride}, {cfg.sequence_init_iters} "
        f"L-BFGS iterations per stage and {cfg.sequence_init_hypotheses} hypotheses per frame "
        f"in the per-frame warm start and {cfg.sequence_iters} iterations in "
        f"the window solve; temporal λ: joint acceleration {cfg.temporal_joint_acceleration:g}, "
        f"pose velocity {cfg.temporal_pose_velocity:g}, translation acceleration "
        f"{cfg.temporal_transl_acceleration:g}, joint velocity {cfg.temporal_joint_velocity:g}. "
        "Per-frame: `jsmplx.fit` with the default `FitOptions` "
        f"({jsmplx.FitOptions().hypotheses} hypotheses, stages to convergence) but no collision.",
        "",
        "| method | PA-MPJPE (mm) | accel error (mm/frame²) | betas std | frames/s (end to end, "
        "compile incl.) | notes |",
        "|---|---|---|---|---|---|",
        _row("per-frame (detected frames)", m_pf, int(pf["seen"].sum()) / t_pf,
             f"{t_pf:.0f} s, fit only"),
        _row("sequence (detected frames)", m_seq_seen, None, ""),
        _row("sequence (all frames)", m_seq, n / t_seq,
             f"{t_seq:.0f} s: read+track {run.timing['read_track_s']:.1f}, fit "
             f"{run.timing['fit_s']:.0f}, write {run.timing['write_s']:.0f}"),
        "",
        f"Acceleration error ratio per-frame / sequence: "
        f"{m_pf['accel_error_mm'] / m_seq_seen['accel_error_mm']:.1f}×; PA-MPJPE "
        f"{m_pf['pa_mpjpe_mm']:.1f} → {m_seq_seen['pa_mpjpe_mm']:.1f} mm. Load average "
        f"(1/5/15 min) before / after the sequence run: {load0} → {load1} ("
        + ("a quiet machine)." if max(float(load0.split()[0]), float(load1.split()[0])) < 2.5
           else "the 2 cores were shared with other jobs: the times are upper bounds)."),
        "",
    ]  # fmt: skip
    print("\n".join(lines), flush=True)

    # 2. two persons crossing
    seq2 = sq.make_sequence(args.frames2, persons=2, seed=args.seed + 1,
                            focal_length=cfg.focal_length)  # fmt: skip
    sq.write_sequence(seq2, tmp / "two")
    t0 = time.perf_counter()
    run2 = sq.run_sequence(tmp / "two", tmp / "two_out", cfg, quiet=True)
    t_two = time.perf_counter() - t0
    ev = sq.evaluate_run(run2, seq2.truth, [g["joints"] for g in seq2.ground_truth])
    rows2 = []
    for m in ev["track_accuracy"]:
        p = m["person"]
        tgp = _person_targets(seq2, p)
        pfp, _ = _per_frame(model, prior, tgp, seq2.image_size)
        mp = _metrics_seen(pfp["joints"][:, :22], seq2.ground_truth[p]["joints"][:, :22],
                           pfp["seen"], pfp["var_betas"])  # fmt: skip
        rows2.append(_row(f"person {p}: per-frame", mp, None, ""))
        rows2.append(_row(f"person {p}: sequence (track {m['track']})", m, None,
                          f"{m['frames']} frames, {m['missing_frames']} filled"))  # fmt: skip
    two = [
        f"Two persons whose paths cross, {args.frames2} frames, detections listed in random "
        f"order, the far person undetected for 6 frames at the crossing: {len(run2.tracks)} "
        f"tracks, **{ev['identity_switches']} identity switches**; sequence end to end "
        f"{t_two:.0f} s ({args.frames2 / t_two:.2f} frames/s, compiled programs of part 1 "
        "reused where the shapes agree).",
        "",
        "| track | PA-MPJPE (mm) | accel error (mm/frame²) | betas std | frames/s | notes |",
        "|---|---|---|---|---|---|",
        *rows2,
        "",
    ]  # fmt: skip
    print("\n".join(two), flush=True)
    lines += two

    # 3. temporal weights
    if args.sweep:
        s3 = sq.make_sequence(args.sweep_frames, persons=1, seed=args.seed + 2)
        tg3 = _person_targets(s3, 0)
        gt3 = s3.ground_truth[0]["joints"][:, :22]
        pf3, _ = _per_frame(model, prior, tg3, s3.image_size)
        base = _metrics_seen(pf3["joints"][:, :22], gt3, pf3["seen"], pf3["var_betas"])
        opts = sq.SequenceOptions(window=cfg.sequence_window, stride=cfg.sequence_stride,
                                  init_iters=cfg.sequence_init_iters, iters=cfg.sequence_iters,
                                  init_hypotheses=cfg.sequence_init_hypotheses)
        rows3 = [_row("per-frame", base, None, "")]
        grid = [(0, 300, 10, 300), (0, 1000, 10, 1000), (0, 1000, 30, 3000),
                (30, 1000, 30, 3000), (0, 3000, 30, 3000)]  # fmt: skip
        for wv, wa, wp, wt in grid:
            tw = sq.default_temporal_weights(wv, wa, wp, wt)
            r = sq.fit_tracks(model, [tg3], np.asarray(s3.image_size, float), prior=prior,
                              temporal=tw, options=opts, with_vertices=False)[0]  # fmt: skip
            seen3 = ~r["missing"]
            m = sq.sequence_metrics(r["joints"][seen3], gt3[seen3])
            rows3.append(_row(f"λ_v {wv}, λ_a {wa}, λ_p {wp}, λ_τ {wt}", m, None, ""))
        sweep = [
            f"Temporal weights, one person, {args.sweep_frames} frames (seed {args.seed + 2}), "
            "metrics over the detected frames:",
            "",
            "| weights | PA-MPJPE (mm) | accel error (mm/frame²) | betas std | frames/s | "
            "notes |",
            "|---|---|---|---|---|---|",
            *rows3,
            "",
        ]  # fmt: skip
        print("\n".join(sweep), flush=True)
        lines += sweep
    lines.append(f"Wall time of this benchmark: {time.perf_counter() - t_all:.0f} s.")
    if not args.no_record:
        append_results("Video: per-frame against sequence fitting", "\n".join(lines),
                       command_line("sequence", argv))  # fmt: skip


if __name__ == "__main__":
    main()
