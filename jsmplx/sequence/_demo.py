"""The ``--sequence`` paths of ``jsmplx fit`` and ``jsmplx demo``.

``demo --sequence`` writes a synthetic video of two walking persons whose paths cross
(:func:`jsmplx.sequence.make_sequence`: 3 px noise, 10 % dropped points, a short occlusion) to
``O/data``, fits it with :func:`jsmplx.sequence.run_sequence` and reports, per track, the
PA-MPJPE and acceleration error against the ground truth, the identity switches and the
speed in ``O/report.json`` / ``O/report.txt``.
"""

from __future__ import annotations

import pathlib
import sys
import time
from typing import Any

import numpy as np

__all__ = ["fit_sequence_command", "demo_sequence_command", "evaluate_run"]


def fit_sequence_command(opts: Any, cfg: Any, *, quiet: bool = False) -> int:
    """``jsmplx fit --sequence``: :func:`run_sequence` with the command line's options."""
    from ._run import run_sequence

    run = run_sequence(
        opts.data_folder, opts.output_folder, cfg, model_folder=opts.model_folder,
        vposer_ckpt=opts.vposer_ckpt, gender=opts.gender, image_size=opts.image_size,
        keyp_folder=opts.keyp_folder, img_folder=opts.img_folder, quiet=quiet,
    )  # fmt: skip
    return run.exit_code


def evaluate_run(run: Any, truth: list[list[int]], gt_joints: list[np.ndarray]) -> dict[str, Any]:
    """Per-track accuracy of a :class:`SequenceRun` on a synthetic video: each track is
    compared with the true person that most of its detections belong to."""
    from ._metrics import sequence_metrics
    from ._tracking import identity_switches

    tracks = []
    for tr, res in zip(run.track_objects, run.results, strict=True):
        owners = [truth[int(f)][int(d)] for f, d in zip(tr.frames, tr.detections, strict=True)]
        person = int(np.bincount(owners).argmax())
        f0 = int(tr.frames[0])
        frames = np.arange(f0, f0 + len(res["missing"]))
        m = sequence_metrics(res["joints"], gt_joints[person][frames])
        m.update(track=tr.track_id, person=person, frames=len(frames),
                 missing_frames=int(res["missing"].sum()))  # fmt: skip
        tracks.append(m)
    return {"identity_switches": identity_switches(run.track_objects, truth),
            "track_accuracy": tracks}  # fmt: skip


def demo_sequence_command(args: Any, cfg: Any) -> int:
    """``jsmplx demo --sequence`` (module docstring)."""
    from .._write import atomic_write_bytes, write_json
    from ._amass import read_amass
    from ._motion import make_sequence, write_sequence
    from ._run import run_sequence

    out = pathlib.Path(args.output_folder)
    data = out / "data"
    t0 = time.perf_counter()
    seq = make_sequence(args.frames, persons=2, seed=args.seed, focal_length=cfg.focal_length)
    if args.overwrite or not (data / "keypoints").is_dir():
        write_sequence(seq, data)
        if not args.quiet:
            sys.stderr.write(f"demo: wrote a {args.frames}-frame synthetic video to {data} "
                             f"({time.perf_counter() - t0:.1f} s)\n")  # fmt: skip
    run = run_sequence(data, out, cfg, model_folder=args.model_folder,
                       vposer_ckpt=getattr(args, "vposer_ckpt", None),
                       gender=args.gender or "neutral", quiet=args.quiet)  # fmt: skip
    if run.exit_code:
        return run.exit_code
    ev = evaluate_run(run, seq.truth, [g["joints"] for g in seq.ground_truth])
    t = run.timing
    report = {"frames": len(run.frames), "tracks": len(run.tracks), **ev,
              "timing": {k: t.get(k) for k in ("total_s", "fit_s", "engine_init_s",
                                               "write_s", "frames_per_s")},
              "animations": [tr["animation"] for tr in run.tracks]}  # fmt: skip
    for a in report["animations"]:
        read_amass(out / a)  # the files written can be read back
    lines = ["jsmplx demo --sequence report",
             f"  frames {report['frames']}, tracks {report['tracks']}, "
             f"identity switches {ev['identity_switches']}"]  # fmt: skip
    for m in ev["track_accuracy"]:
        lines.append(f"  track {m['track']} (person {m['person']}): {m['frames']} frames, "
                     f"{m['missing_frames']} filled, PA-MPJPE {m['pa_mpjpe_mm']:.1f} mm, "
                     f"accel error {m['accel_error_mm']:.2f} mm/frame^2")  # fmt: skip
    lines.append(f"  total {t.get('total_s', 0):.1f} s (fit {t.get('fit_s', 0):.1f} s), "
                 f"{t.get('frames_per_s', 0):.2f} frames/s")  # fmt: skip
    text = "\n".join(lines) + "\n"
    write_json(out / "report.json", report)
    atomic_write_bytes(out / "report.txt", text.encode("utf-8"))
    if not args.quiet:
        sys.stdout.write(text)
    return 0
