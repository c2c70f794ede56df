"""End-to-end scale: ``jsmplx fit`` of many synthetic frames, peak memory and frames/s.

For each size ``N`` (default 100 and 1,000 frames) the synthetic single-person frames of
:func:`jsmplx.synthetic.make_frames` are written as a data folder, then ``python -m jsmplx fit``
runs on it as a user runs it (default options: VPoser demo prior, collision stages, overlays,
meshes; ``--batch-size 64``; a fresh compile-cache folder per size, so each size pays the same
compilation). Recorded per size: wall time of the whole command, s/frame and frames/s, the
command's own fit timing from ``summary.json``, and its peak resident memory (``ru_maxrss`` of
that child process from ``os.wait4``). Memory that does not grow from the small to the large
size shows that frames are streamed (keypoints, images and results are not all held). The
baseline of the target is the original SMPLify-X's 29.3 s/frame on this CPU (issue 14). The
load average at the start and end is recorded: the machine may be shared.

    python -m benchmarks.scale [--quick] [--frames 100,1000] [--batch-size 64] [--no-record]
    python -m benchmarks.scale --small-job 8
    python -m benchmarks.scale --frames 192 --baseline-tree ../old --rounds 2

``--baseline-tree PATH`` runs every size also with the ``jsmplx`` package of another source
tree (for example a ``git worktree`` of an earlier commit), alternating with this tree for
``--rounds`` rounds, each run with its own fresh cache: a paired, same-session comparison.
``--warm-cache`` times a user's second job: each run's compile cache is filled first by an
untimed 2-frame job with the same options (one person per compiled call, so the same
program). ``--baseline-python PATH`` (small job) runs the baseline pair with another
interpreter, for example a virtual environment with other dependency versions, on the same
source tree.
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


def write_data(folder: pathlib.Path, n: int, base: pathlib.Path) -> pathlib.Path:
    """``n`` frames in the reference data-folder layout (images/, keypoints/): the frames of the
    ``base`` folder repeated under new names (making a synthetic frame costs more than
    fitting it)."""
    kin = sorted((base / "keypoints").glob("*_keypoints.json"))
    for sub in ("keypoints", "images"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for k in range(n):
        src = kin[k % len(kin)]
        stem = src.name[: -len("_keypoints.json")]
        (folder / "keypoints" / f"f{k:06d}_keypoints.json").write_bytes(src.read_bytes())
        img = next((base / "images").glob(f"{stem}.*"))
        (folder / "images" / f"f{k:06d}{img.suffix}").write_bytes(img.read_bytes())
    return folder


def write_base(folder: pathlib.Path, n: int, seed: int = 0) -> pathlib.Path:
    """``n`` distinct synthetic frames (grey images, exact keypoints)."""
    from jsmplx import synthetic

    frames = synthetic.make_frames(n, seed, prefix="scale_", render=False)
    return synthetic.write_frames(frames, folder)


def run_fit(
    data: pathlib.Path,
    out: pathlib.Path,
    cache: pathlib.Path,
    extra: list[str],
    tree: pathlib.Path | None = None,
    python: pathlib.Path | None = None,
) -> dict[str, float]:
    """One ``python -m jsmplx fit`` process: wall s, peak RSS (MiB) and its summary timing.
    ``tree``: the source tree whose ``jsmplx`` runs (put first on ``PYTHONPATH``); default the
    installed one. ``python``: the interpreter (default this one)."""
    env = dict(os.environ, JSMPLX_CACHE=str(cache))
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        )
    cmd = [str(python or sys.executable), "-m", "jsmplx", "fit", "--data-folder", str(data),
           "--output-folder", str(out), "--no-progress", "-q", *extra]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, cwd=tree)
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


def small_job(
    n: int,
    argv: list[str] | None,
    record: bool,
    baseline_tree: pathlib.Path | None = None,
    baseline_python: pathlib.Path | None = None,
) -> None:
    """A user's small job: ``jsmplx fit`` of ``n`` frames with a fresh cache folder (cold:
    everything compiled), then the same command again (warm: programs from the cache). The
    baseline in the same run is the same pair with ``--cpu-devices 1`` (one XLA:CPU device, as
    before the command line split the CPU into host devices), or, with ``baseline_tree``, the
    same pair with that source tree's ``jsmplx``, or, with ``baseline_python``, the same pair
    run by that interpreter (its own installed dependencies) on this source tree."""
    from jsmplx import cpu_device_count

    load0 = os.getloadavg()
    default = f"default ({cpu_device_count()} host devices)"
    here = pathlib.Path(__file__).resolve().parents[1]
    configs: list[tuple[str, list[str], pathlib.Path | None, pathlib.Path | None]] = [
        ("--cpu-devices 1 (baseline)", ["--cpu-devices", "1"], None, None),
        (default, [], None, None),
    ]
    if baseline_tree is not None:
        configs[0] = (f"baseline {baseline_tree.resolve()}, {default}", [], baseline_tree, None)
    elif baseline_python is not None:
        configs[0] = (f"baseline interpreter {baseline_python}, {default}", [], here,
                      baseline_python)  # fmt: skip
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp)
        data = write_base(root / "data", n)
        for c, (label, extra, tree, python) in enumerate(configs):
            for k, kind in enumerate(("cold (fresh cache)", "warm (same cache)")):
                r = run_fit(data, root / f"out{c}{k}", root / f"cache{c}", extra, tree, python)
                runs.append((f"{label}, {kind}", r))
                print(f"{label}, {kind}: {r['wall_s']:.1f} s", flush=True)
    load1 = os.getloadavg()
    rows = ["| run | wall (s) | engine init (s) | fit (s) | render + write (s) | other (s) |",
            "|---|---|---|---|---|---|"]  # fmt: skip
    for name, r in runs:
        rest = r["wall_s"] - r["engine_init_s"] - r["fit_s"] - r["render_s"] - r["write_s"]
        rows.append(f"| {name} | {r['wall_s']:.1f} | {r['engine_init_s']:.1f} | {r['fit_s']:.1f} "
                    f"| {r['render_s'] + r['write_s']:.1f} | {rest:.1f} |")  # fmt: skip
    body = (
        f"`jsmplx fit` of {n} synthetic frames with the default options, as a user runs it: "
        "first with an empty JSMPLX_CACHE folder, then again with the same folder; "
        + (
            "once with a baseline source tree and once with this one. 'other' is "
            if baseline_tree is not None
            else "once with a baseline interpreter (its own installed dependencies, this source "
            "tree) and once with this one. 'other' is "
            if baseline_python is not None
            else "once with one XLA:CPU device (baseline) and once with the default host "
            "devices. 'other' is "
        )
        + "start-up (imports, scan) and exit. Load average (1 min) "
        f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end on {os.cpu_count()} cores: "
        "upper bounds when loaded.\n\n" + "\n".join(rows)
    )
    print(body)
    if record:
        append_results("Small job (cold and warm cache)", body, command_line("scale", argv))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="8 and 16 frames, 2 iterations a stage")
    ap.add_argument("--frames", default=None, help="comma-separated sizes (default 100,1000)")
    ap.add_argument("--batch-size", type=int, default=None, help="default 64 (quick: 8)")
    ap.add_argument("--distinct", type=int, default=50, help="distinct synthetic frames")
    ap.add_argument("--fit-args", default="", help="further jsmplx fit options, one string")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    ap.add_argument("--small-job", type=int, default=None, metavar="N",
                    help="instead: N frames cold then warm (issue 14: 8)")  # fmt: skip
    ap.add_argument("--baseline-tree", type=pathlib.Path, default=None, metavar="PATH",
                    help="also run each size with this tree's jsmplx, alternating")  # fmt: skip
    ap.add_argument("--baseline-python", type=pathlib.Path, default=None, metavar="PATH",
                    help="small job: the baseline pair with this interpreter")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=1, help="runs per tree and size")
    ap.add_argument("--warm-cache", action="store_true",
                    help="fill each run's cache with a 2-frame job first (untimed)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.baseline_python is not None and (not args.small_job or args.baseline_tree):
        ap.error("--baseline-python goes with --small-job, without --baseline-tree")
    if args.small_job:
        small_job(args.small_job, argv, not args.no_record, args.baseline_tree,
                  args.baseline_python)  # fmt: skip
        return
    sizes = [int(s) for s in (args.frames or ("8,16" if args.quick else "100,1000")).split(",")]
    bs = args.batch_size or (8 if args.quick else 64)
    extra = ["--batch-size", str(bs)] + (["--maxiters", "2"] if args.quick else [])
    extra += args.fit_args.split()
    load0 = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp)
        base = write_base(root / "base", min(max(sizes), args.distinct))
        trees: list[tuple[str, pathlib.Path | None]] = [("this tree", None)]
        if args.baseline_tree is not None:
            trees.append((f"baseline {args.baseline_tree.resolve()}", args.baseline_tree))
        warm_data = write_data(root / "warm", 2, base) if args.warm_cache else None
        for n in sizes:
            data = write_data(root / f"data{n}", n, base)
            for k in range(args.rounds):
                for name, tree in trees:
                    tag = f"{n}_{k}_{len(rows)}"
                    if args.warm_cache:  # the same compiled program: one person per call
                        run_fit(warm_data, root / f"warm{tag}", root / f"cache{tag}", extra, tree)
                    r = run_fit(data, root / f"out{tag}", root / f"cache{tag}", extra, tree)
                    rows.append((n, dict(r, tree=name, round=k + 1)))
                    print(f"N={n} {name} round {k + 1}: {r['wall_s']:.1f} s wall, "
                          f"{r['wall_s'] / n:.3f} s/frame, peak RSS {r['peak_rss_mib']:.0f} MiB",
                          flush=True)  # fmt: skip
    load1 = os.getloadavg()
    paired = args.baseline_tree is not None
    table = [
        "| frames | "
        + ("source tree | round | " if paired else "")
        + "wall (s) | s/frame | frames/s | × original | fit (s) | engine init (s) | "
        "render + write (s) | peak RSS (MiB) |",
        "|---|" + ("---|---|" if paired else "") + "---|---|---|---|---|---|---|---|",
    ]
    for n, r in rows:
        spf = r["wall_s"] / n
        who = f"{r['tree']} | {r['round']} | " if paired else ""
        table.append(
            f"| {n} | {who}{r['wall_s']:.1f} | {spf:.3f} | {1 / spf:.2f} | "
            f"{ORIGINAL_S_PER_FRAME / spf:.0f}× | {r['fit_s']:.1f} | {r['engine_init_s']:.1f} | "
            f"{r['render_s'] + r['write_s']:.1f} | {r['peak_rss_mib']:.0f} |"
        )
    # memory growth between the smallest and the largest size (this tree, first round)
    own = {n: r for n, r in reversed(rows) if r.get("tree", "this tree") == "this tree"}
    n0, n1 = min(own), max(own)
    growth_text = (
        f"Memory growth from {n0} to {n1} frames: "
        f"{(own[n1]['peak_rss_mib'] - own[n0]['peak_rss_mib']) / (n1 - n0) * 1024:.1f} KiB/frame. "
        if n1 > n0
        else "One size only: no memory growth measured. "
    )
    body = (
        f"`jsmplx fit` end to end on synthetic single-person frames (procedural body, exact 2D "
        f"keypoints; {args.distinct} distinct frames repeated under new names), "
        f"options `{' '.join(extra)}`, the others at their defaults (default: VPoser demo "
        "prior, collision stages, overlays and meshes written), "
        + (
            "each run's compile cache filled first by a 2-frame job with the same options (a "
            "user's second job: the programs are loaded, not compiled; the 2-frame job is not "
            "timed). "
            if args.warm_cache
            else "a fresh compile cache per run (compilation included in the wall time). "
        )
        + "Peak RSS = ru_maxrss of the fit process. "
        "The command line writes each batch on a worker thread while it fits the next, so the "
        "fit and render + write columns overlap and add up to more than the wall time. "
        + growth_text
        + f"Baseline: the original SMPLify-X at {ORIGINAL_S_PER_FRAME} s/frame on this CPU. "
        f"Load average (1/5/15 min) at "
        f"the start {load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f}, at the end "
        f"{load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f} on {os.cpu_count()} cores: with a "
        "loaded machine the times are upper bounds.\n\n" + "\n".join(table)
    )
    print(body)
    if not args.no_record:
        append_results("Scale (end to end)", body, command_line("scale", argv))


if __name__ == "__main__":
    main()
