"""End-to-end scale: ``jsmplx fit`` of many synthetic frames, peak memory and frames/s.

For each size ``N`` (default 200 and 1,000 frames) the synthetic single-person frames of
:func:`jsmplx.synthetic.make_frames` are written as a data folder, then ``python -m jsmplx fit``
runs on it as a user runs it (default options: VPoser demo prior, collision stages, overlays,
meshes; ``--batch-size 64``; a fresh compile-cache folder per size, so each size pays the same
compilation). Recorded per size: wall time of the whole command, s/frame and frames/s, the
command's own fit timing from ``summary.json``, and its peak resident memory (``ru_maxrss`` of
that child process from ``os.wait4``). Memory that does not grow from the small to the large
size shows that frames are streamed (keypoints, images and results are not all held). The
baseline of the target is the original SMPLify-X's 29.3 s/frame on this CPU (issue 14). The
load average at the start and end is recorded: the machine may be shared.

    python -m benchmarks.scale [--quick] [--frames 200,1000] [--batch-size 64] [--no-record]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from ._common import append_results, command_line

ORIGINAL_S_PER_FRAME = 29.3  # the original SMPLify-X on this 2-core CPU (issue 14)


def write_data(folder: pathlib.Path, n: int, seed: int = 0) -> pathlib.Path:
    """``n`` synthetic frames in the reference data-folder layout (images/, keypoints/)."""
    from jsmplx import synthetic

    frames = synthetic.make_frames(n, seed, prefix="scale_", render=False)  # grey images
    return synthetic.write_frames(frames, folder)


def run_fit(
    data: pathlib.Path, out: pathlib.Path, cache: pathlib.Path, extra: list[str]
) -> dict[str, float]:
    """One ``python -m jsmplx fit`` process: wall s, peak RSS (MiB) and its summary timing."""
    env = dict(os.environ, JSMPLX_CACHE=str(cache))
    cmd = [sys.executable, "-m", "jsmplx", "fit", "--data-folder", str(data),
           "--output-folder", str(out), "--no-progress", "-q", *extra]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}")
    summary = json.loads((out / "summary.json").read_text())
    peak_kib = usage.ru_maxrss  # KiB on Linux
    return {
        "wall_s": wall,
        "peak_rss_mib": peak_kib / 1024.0,
        "frames": summary["frames"]["fitted"],
        "fit_s": summary["timing"]["fit_s"],
        "engine_init_s": summary["timing"]["engine_init_s"],
        "render_s": summary["timing"]["render_s"],
        "write_s": summary["timing"]["write_s"],
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="8 and 16 frames, 2 iterations a stage")
    ap.add_argument("--frames", default=None, help="comma-separated sizes (default 200,1000)")
    ap.add_argument("--batch-size", type=int, default=None, help="default 64 (quick: 8)")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in (args.frames or ("8,16" if args.quick else "200,1000")).split(",")]
    bs = args.batch_size or (8 if args.quick else 64)
    extra = ["--batch-size", str(bs)] + (["--maxiters", "2"] if args.quick else [])
    load0 = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp)
        for n in sizes:
            data = write_data(root / f"data{n}", n)
            r = run_fit(data, root / f"out{n}", root / f"cache{n}", extra)
            rows.append((n, r))
            print(f"N={n}: {r['wall_s']:.1f} s wall, {r['wall_s'] / n:.3f} s/frame, "
                  f"peak RSS {r['peak_rss_mib']:.0f} MiB", flush=True)  # fmt: skip
    load1 = os.getloadavg()
    table = [
        "| frames | wall (s) | s/frame | frames/s | × original | fit (s) | engine init (s) | "
        "render + write (s) | peak RSS (MiB) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n, r in rows:
        spf = r["wall_s"] / n
        table.append(
            f"| {n} | {r['wall_s']:.1f} | {spf:.3f} | {1 / spf:.2f} | "
            f"{ORIGINAL_S_PER_FRAME / spf:.0f}× | {r['fit_s']:.1f} | {r['engine_init_s']:.1f} | "
            f"{r['render_s'] + r['write_s']:.1f} | {r['peak_rss_mib']:.0f} |"
        )
    (n0, r0), (n1, r1) = rows[0], rows[-1]
    growth = (r1["peak_rss_mib"] - r0["peak_rss_mib"]) / max(n1 - n0, 1) * 1024
    body = (
        f"`jsmplx fit` end to end on synthetic single-person frames (procedural body, exact 2D "
        f"keypoints), {' '.join(extra)}, otherwise the default options (VPoser demo prior, "
        "collision stages, overlays and meshes written), a fresh compile cache per size "
        "(compilation included in the wall time). Peak RSS = ru_maxrss of the fit process. "
        f"Memory growth from {n0} to {n1} frames: {growth:.1f} KiB/frame. Baseline: the original "
        f"SMPLify-X at {ORIGINAL_S_PER_FRAME} s/frame on this CPU. Load average (1/5/15 min) at "
        f"the start {load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f}, at the end "
        f"{load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f} on {os.cpu_count()} cores: with a "
        "loaded machine the times are upper bounds.\n\n" + "\n".join(table)
    )
    print(body)
    if not args.no_record:
        append_results("Scale (end to end)", body, command_line("scale", argv))


if __name__ == "__main__":
    main()
