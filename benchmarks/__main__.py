"""Run every benchmark program of this folder: ``python -m benchmarks [--quick] [--only a,b]``.

Each module runs as its own ``python -m benchmarks.<name>`` process, so its JAX settings
(float64, forced host devices) cannot leak into the next one; each appends its own section to
``benchmarks/RESULTS.md``. ``--quick`` runs the speed benchmarks (forward pass, VPoser,
collision, solvers, fit throughput with 2-device scaling) at small sizes, in under 5 minutes on
a 2-core CPU; ``--quick --all`` adds the accuracy experiments (procedural body, evaluation,
sweep, iteration budget) at their quick sizes. Modules that are scripts rather than
benchmarks (``train_demo_vposer``) are skipped. The exit status is non-zero when any module
failed.

The modules share one persistent XLA compilation cache, a fresh folder per run (unless
``JAX_COMPILATION_CACHE_DIR`` is set): a program compiled by one module is loaded, not
compiled again, by a later one (the quick fit programs of ``benchmarks.fit`` are those of
``benchmarks.evaluation --quick``). Compile times recorded by the first module that builds a
program are therefore real. The per-module wall times are appended to RESULTS.md as well.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
#: Not benchmarks: helper modules and one-off scripts.
SKIP = {
    "__init__", "__main__", "_common", "train_demo_vposer", "train_demo_gender",
    "make_gender_fixture",
}
#: The accuracy experiments (they also have ``--quick`` sizes): left out of ``--quick``
#: unless ``--all``, which keeps the quick run to the speed benchmarks of the suite.
ACCURACY = {
    "synthetic", "evaluation", "sweep", "budget", "formats", "real_photos", "hypotheses", "gender",
    "sequence", "correctives",
}
#: End-to-end and accelerator runs (whole `jsmplx fit` commands; a GPU-sized benchmark): left
#: out of ``--quick`` unless ``--all`` or ``--only``, like the accuracy experiments.
END_TO_END = {"scale", "gpu"}
#: Preferred order (cheap first); modules not named here run after, alphabetically.
ORDER = ("forward", "vposer", "collision", "solvers", "synthetic", "fit", "evaluation", "sweep")


def discover() -> list[str]:
    """Benchmark module names present in this folder, in :data:`ORDER`."""
    names = sorted(
        p.stem for p in HERE.glob("*.py") if p.stem not in SKIP and not p.stem.startswith("_")
    )
    rank = {n: i for i, n in enumerate(ORDER)}
    return sorted(names, key=lambda n: (rank.get(n, len(ORDER)), n))


def command(name: str, quick: bool, record: bool) -> list[str]:
    """The command line of one module: ``--quick`` and its no-record flag when it has them."""
    src = (HERE / f"{name}.py").read_text()
    cmd = [sys.executable, "-m", f"benchmarks.{name}"]
    if quick and '"--quick"' in src:
        cmd.append("--quick")
    if not record:
        for flag in ("--no-write", "--no-record"):
            if f'"{flag}"' in src:
                cmd.append(flag)
                break
    return cmd


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument(
        "--quick",
        action="store_true",
        help="small sizes; the speed benchmarks only (forward, vposer, collision, solvers, "
        "fit with 2-device scaling) unless --all",
    )
    ap.add_argument("--all", action="store_true", help="with --quick: the accuracy experiments too")
    ap.add_argument("--only", default="", help="comma-separated module names")
    ap.add_argument("--skip", default="", help="comma-separated module names to leave out")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per module")
    ap.add_argument(
        "--no-shared-cache", action="store_true", help="each module compiles its own programs"
    )
    args = ap.parse_args(argv)
    names = discover()
    if args.only:
        wanted = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = sorted(set(wanted) - set(names))
        if unknown:
            ap.error(f"unknown benchmark(s) {unknown}; present: {names}")
        names = [n for n in names if n in wanted]
    skip = {n.strip() for n in args.skip.split(",") if n.strip()}
    if args.quick and not args.all and not args.only:
        skip |= ACCURACY | END_TO_END
    names = [n for n in names if n not in skip]
    env = dict(os.environ)
    cache = None
    if not args.no_shared_cache and not env.get("JAX_COMPILATION_CACHE_DIR"):
        cache = tempfile.mkdtemp(prefix="jsmplx-bench-xla-")
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    failed, times = [], {}
    t_all = time.perf_counter()
    try:
        for name in names:
            cmd = command(name, args.quick, not args.no_record)
            print(f"== {' '.join(cmd[1:])}", flush=True)
            t0 = time.perf_counter()
            try:
                rc = subprocess.run(cmd, cwd=HERE.parent, timeout=args.timeout, env=env).returncode
            except subprocess.TimeoutExpired:
                rc = -1
                print(f"!! {name}: timed out after {args.timeout:.0f} s", flush=True)
            times[name] = time.perf_counter() - t0
            if rc != 0:
                failed.append(name)
                print(f"!! {name}: exit status {rc}", flush=True)
    finally:
        if cache:
            shutil.rmtree(cache, ignore_errors=True)
    total = time.perf_counter() - t_all
    table = ["| module | wall time (s) | status |", "|---|---:|---|"] + [
        f"| {n} | {t:.1f} | {'FAILED' if n in failed else 'ok'} |" for n, t in times.items()
    ]
    table.append(f"| **total** | **{total:.1f}** | |")
    print("\n".join(table))
    if not args.no_record and names:
        from ._common import append_results

        flags = " --quick" if args.quick else ""
        sizes = "small sizes (--quick), " if args.quick else ""
        shared = "one shared compilation cache (fresh folder)" if cache else "no shared cache"
        body = (
            f"Every module as its own process, in this order, {sizes}{shared}; wall time per "
            "module including start-up and compilation.\n\n" + "\n".join(table)
        )
        append_results("Benchmark suite", body, "python -m benchmarks" + flags)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
