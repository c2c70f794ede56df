"""Procedural body: generation time, mesh size, file sizes, synthetic-frame throughput.

``python -m benchmarks.synthetic [--quick]`` generates the body from scratch in a temporary
cache folder (so nothing cached is re-used), writes the three layouts, times ``make_frames``
and appends the section "Procedural body" to ``benchmarks/RESULTS.md``. The baseline of the
mesh size is the official SMPL-X file (10,475 vertices, 20,908 faces).

``python -m benchmarks.synthetic --first-call [--rounds 2] [--no-write]`` times what a fresh
process pays for its first synthetic frames (``jsmplx demo`` writes 8 this way, the notebooks
and the evaluation set a few): ``make_frames(8)`` of the shipped body, rendered, with its
forward pass compiled (the default) against run op by op (``jit_forward=False``, the
baseline), each in its own new process, alternating, ``--rounds`` times each.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

from ._common import append_results, command_line, report

OFFICIAL_V, OFFICIAL_F = 10475, 20908


_FIRST_CALL = """
import sys, time
t0 = time.perf_counter()
from jsmplx import synthetic
t1 = time.perf_counter()
frames = synthetic.make_frames(8, 0, focal_length=5000.0, prefix="demo_",
                               jit_forward=sys.argv[1] == "1")
assert len(frames) == 8
print(t1 - t0, time.perf_counter() - t1)
"""


def first_call(rounds: int, write: bool) -> dict[str, list[float]]:
    """Seconds of ``make_frames(8)`` in fresh processes, compiled against op by op."""
    t_start = time.perf_counter()
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)  # float32, as users run it
    out: dict[str, list[float]] = {"compiled (default)": [], "op by op (baseline)": []}
    for _ in range(rounds):
        for name, flag in (("op by op (baseline)", "0"), ("compiled (default)", "1")):
            proc = subprocess.run([sys.executable, "-c", _FIRST_CALL, flag], env=env,
                                  capture_output=True, text=True, check=True)  # fmt: skip
            out[name].append(float(proc.stdout.split()[-1]))
    rows = [f"| {k} | {' / '.join(f'{x:.1f}' for x in v)} | {min(v):.1f} |" for k, v in out.items()]
    body = (
        "`jsmplx.synthetic.make_frames(8)` of the shipped body (640×640, rendered, float32), "
        "each in a new process (import excluded), the two forms alternating. The forward pass "
        "compiled once (`jit_forward=True`, the default) against run op by op "
        "(`jit_forward=False`): seconds per process.\n\n"
        "| forward pass | seconds, per round | best |\n|---|---|---:|\n" + "\n".join(rows)
    )
    report("Synthetic frames: the first call in a process", body, "synthetic",
           sys.argv[1:], write, t_start)  # fmt: skip
    return out


def main() -> None:
    """Run the measurements and append the results section."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer synthetic frames")
    ap.add_argument(
        "--first-call", action="store_true", help="time make_frames(8) in fresh processes"
    )
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    if args.first_call:
        first_call(args.rounds, not args.no_write)
        return
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["JSMPLX_CACHE"] = tmp
        import numpy as np

        from jsmplx import synthetic

        t0 = time.perf_counter()
        body = synthetic.generate_arrays()
        t_gen = time.perf_counter() - t0
        t0 = time.perf_counter()
        paths = synthetic.write_models(body)
        t_write = time.perf_counter() - t0
        mesh_s, rig_s, mc_v, mc_f, tries = body["generation_stats"]
        nv, nf = body["v_template"].shape[0], body["f"].shape[0]
        sizes = {k: os.path.getsize(p) / 1e6 for k, p in paths.items()}
        n = 2 if args.quick else 8
        synthetic.make_frames(1, seed=0, render=False)  # compile the forward pass
        t0 = time.perf_counter()
        frames = synthetic.make_frames(n, seed=1)
        t_frames = (time.perf_counter() - t0) / n
        assert len(frames) == n and np.isfinite(frames[0].ground_truth["joints"]).all()
    lines = [
        "Generation from scratch on this machine (implicit surface → marching cubes at 2.5 mm → "
        "quadric decimation → rig, blend shapes, landmarks), then the three `.npz` layouts "
        "written compressed; baseline: the official SMPL-X mesh size.",
        "",
        "| quantity | value |",
        "|---|---:|",
        f"| generation, total | {t_gen:.1f} s |",
        f"| — surface (sampling, marching cubes, decimation) | {mesh_s:.1f} s |",
        f"| — rig, blend shapes, landmarks | {rig_s:.1f} s |",
        f"| writing SMPL-X + SMPL+H + SMPL files | {t_write:.1f} s |",
        f"| marching-cubes mesh | {int(mc_v):,} vertices, {int(mc_f):,} faces |",
        f"| decimation attempts | {int(tries)} |",
        f"| vertices (official {OFFICIAL_V:,}) | {nv:,} ({nv / OFFICIAL_V:.3f}×) |",
        f"| faces (official {OFFICIAL_F:,}) | {nf:,} ({nf / OFFICIAL_F:.3f}×) |",
        f"| file sizes SMPL-X / SMPL+H / SMPL | {sizes['smplx']:.2f} / {sizes['smplh']:.2f} / "
        f"{sizes['smpl']:.2f} MB |",
        f"| make_frames (640×640, 1 person, rendered), per frame | {t_frames:.2f} s (n={n}) |",
    ]
    append_results("Procedural body", "\n".join(lines), command_line("synthetic"))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
