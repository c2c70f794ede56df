"""Procedural body: generation time, mesh size, file sizes, synthetic-frame throughput.

``python -m benchmarks.synthetic [--quick]`` generates the body from scratch in a temporary
cache folder (so nothing cached is re-used), writes the three layouts, times ``make_frames``
and appends the section "Procedural body" to ``benchmarks/RESULTS.md``. The baseline of the
mesh size is the official SMPL-X file (10,475 vertices, 20,908 faces).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from ._common import append_results, command_line

OFFICIAL_V, OFFICIAL_F = 10475, 20908


def main() -> None:
    """Run the measurements and append the results section."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer synthetic frames")
    args = ap.parse_args()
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
