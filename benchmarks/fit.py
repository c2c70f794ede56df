"""Fitting throughput: frames/s against batch size, with and without the collision term.

The whole SMPLify-X procedure (camera initialisation, camera stage, five stages) is one compiled
``fit_rows`` program per batch size (one starting point per row, no hypothesis search: the cost
per person of ``jsmplx.fit`` with its search is measured by ``benchmarks.hypotheses``), on the
procedural body of official size (10,456 vertices, 20,908 faces) in float32 with the shipped
demo VPoser, fed exact 2D targets of the fixed synthetic evaluation set. For every batch size
``B`` we record the compile (first call) time, the best wall time of a compiled call, frames/s
and, beside the speed, the accuracy of those fits (v2v and PA-MPJPE, mm, similarity-aligned).
The baseline, measured in the same run, is the
B = 1 program called once per frame (a sequential loop): its frames/s is ``1 / t(B=1)``.
Two-device scaling runs in a subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``
(the rows sharded over two host devices vs the same rows on one). A PNG of frames/s against B
goes to ``benchmarks/plots/fit_fps.png``.

    python -m benchmarks.fit [--quick] [--batches 1,4,16,64,256] [--iters N] [--no-write]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import textwrap
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._common import append_results, budget_text, command_line, fit_options

PLOTS = pathlib.Path(__file__).resolve().parent / "plots"


# ------------------------------------------------------------------ shared set-up (also used by
# benchmarks.evaluation and benchmarks.sweep)


def procedural_model(layout: str = "smplx", dtype: Any = jnp.float32, **kw: Any):  # noqa: ANN201
    """The embedded procedural body in ``layout`` (smplx / smplh / smpl), loaded like an
    official file (6 hand PCA components, 10 + 10 blend shapes)."""
    import jsmplx
    from jsmplx import synthetic

    return jsmplx.load_model(synthetic.model_path(layout=layout), dtype=dtype, **kw)


def demo_prior():  # noqa: ANN201
    """The shipped demo VPoser as a :class:`BodyPrior`."""
    from jsmplx import BodyPrior, vposer

    return BodyPrior(kind="vposer", vposer=vposer.load_demo())


def eval_set(n: int, seed: int = 0):  # noqa: ANN201
    """The fixed synthetic evaluation set of ``n`` frames
    (:func:`jsmplx._evalset.make_eval_set`)."""
    from jsmplx import make_eval_set

    return make_eval_set(n, seed=seed)


def accuracy_mm(joints: np.ndarray, vertices: np.ndarray, es: Any) -> dict[str, float]:
    """Mean v2v and PA-MPJPE (all part joints) in mm of fits of the frames of ``es``."""
    from jsmplx import evaluate as ev

    idx = ev.part_joint_indices("smplx")["all"]
    return {
        "v2v_mm": float(np.mean(ev.v2v(vertices, es.vertices)) * 1000),
        "pa_mpjpe_mm": float(np.mean(ev.pa_mpjpe(joints[:, idx], es.joints[:, idx])) * 1000),
    }


# ------------------------------------------------------------------ throughput


def _rows(es: Any, b: int, dtype: Any) -> tuple[Any, Any, np.ndarray]:
    from jsmplx import initial_orientations, prepare_frames

    idx = np.arange(b) % len(es)
    data, _ = prepare_frames(
        es.targets_exact[idx], es.image_sizes[idx], es.focal_lengths[idx], dtype
    )
    orient = jnp.asarray(np.tile(initial_orientations(False), (b, 1)), dtype)
    return data, orient, idx


def bench_batches(
    model: Any, es: Any, batches: list[int], collision: bool, iters: int | None, repeat: int
) -> dict[int, dict[str, float]]:
    """Compile time, best call time, frames/s and accuracy of ``fit_rows`` per batch size."""
    from jsmplx import default_schedule, fit_rows, make_problem, self_collision

    sched = default_schedule(jnp.float32)
    opts = fit_options(iters, use_collision=collision).for_schedule(sched)
    problem = make_problem(
        model, demo_prior(), collision=self_collision(model) if collision else None
    )
    out = {}
    for b in batches:
        data, orient, idx = _rows(es, b, jnp.float32)
        t0 = time.perf_counter()
        res = jax.block_until_ready(fit_rows(problem, sched, data, orient, opts))
        first = time.perf_counter() - t0
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            res = jax.block_until_ready(fit_rows(problem, sched, data, orient, opts))
            best = min(best, time.perf_counter() - t0)
        n = min(b, len(es))
        acc = accuracy_mm(
            np.asarray(res.joints)[:n], np.asarray(res.vertices)[:n], es.subset(idx[:n])
        )
        row = dict(compile_s=first - best, call_s=best, fps=b / best, **acc)
        row["collisions"] = float(np.mean(np.asarray(res.collisions)))
        out[b] = row
        print(f"collision={collision!s:5} B={b:4d}: {b / best:8.2f} frames/s  (call {best:.2f} s, "
              f"compile {first - best:.1f} s, v2v {acc['v2v_mm']:.1f} mm)", flush=True)  # fmt: skip
    return out


_SCALING = textwrap.dedent(
    """
    import json, sys, time, numpy as np, jax, jax.numpy as jnp
    from benchmarks._common import fit_options
    from benchmarks.fit import procedural_model, demo_prior, eval_set, _rows
    from jsmplx import default_schedule, fit_rows, make_problem
    assert jax.device_count() == 2, jax.devices()
    b, iters = int(sys.argv[1]), (None if sys.argv[2] == "default" else int(sys.argv[2]))
    m = procedural_model()
    es = eval_set(min(b, 8))
    problem = make_problem(m, demo_prior())
    sched = default_schedule(jnp.float32)
    opts = fit_options(iters, use_collision=False)
    data, orient, _ = _rows(es, b, jnp.float32)
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("batch",))
    sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    one = jax.devices()[0]
    out = {}
    for name, args in (("1 device", jax.device_put((data, orient), one)),
                       ("2 devices", jax.device_put((data, orient), sh))):
        jax.block_until_ready(fit_rows(problem, sched, *args, opts))
        t0 = time.perf_counter()
        jax.block_until_ready(fit_rows(problem, sched, *args, opts))
        out[name] = time.perf_counter() - t0
    print(json.dumps(out))
    """
)


def bench_scaling(b: int, iters: int | None) -> dict[str, float] | None:
    """Call time of ``B`` rows on one vs two forced host devices (subprocess)."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        cmd = [sys.executable, "-c", _SCALING, str(b), "default" if iters is None else str(iters)]
        proc = subprocess.run(cmd, env=env, cwd=root,
                              capture_output=True, text=True, timeout=3600, check=True)  # fmt: skip
    except (OSError, subprocess.SubprocessError) as e:
        print(f"2-device scaling not measured: {e}", getattr(e, "stderr", "")[-2000:])
        return None
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"2-device scaling B={b}: {res}")
    return res


def plot(results: dict[str, dict[int, dict[str, float]]], path: pathlib.Path, title: str) -> None:
    """frames/s against B (log–log), one line per configuration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for label, rows in results.items():
        bs = sorted(rows)
        ax.plot(bs, [rows[b]["fps"] for b in bs], marker="o", label=label)
    base = results.get("no collision", {}).get(1)
    if base:
        ax.axhline(base["fps"], color="0.6", ls="--", lw=1, label="baseline: B=1 loop")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("batch size B")
    ax.set_ylabel("frames / s")
    ax.set_title(title, fontsize="medium")
    ax.legend(fontsize="small")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="B = 1, 4; collision at B = 4; 2-device run at B = 4; 10 iterations",
    )
    ap.add_argument("--batches", default="1,4,16,64,256")
    ap.add_argument("--collision-batches", default=None, help="default: the same as --batches")
    ap.add_argument(
        "--iters",
        type=int,
        default=None,
        help="L-BFGS iterations per stage (default: the library's budget)",
    )
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument(
        "--scaling-batch", type=int, default=16, help="rows of the 2-device run (0: skip)"
    )
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        batches, cbatches, iters, repeat, sb = [1, 4], [4], 10, 1, 4
    else:
        batches = [int(x) for x in args.batches.split(",")]
        cbatches = [int(x) for x in (args.collision_batches or args.batches).split(",")]
        iters, repeat, sb = args.iters, args.repeat, args.scaling_batch
    t_start = time.perf_counter()
    model = procedural_model()
    es = eval_set(min(max(batches + cbatches), 32))
    res = {"no collision": bench_batches(model, es, batches, False, iters, repeat)}
    if cbatches:
        res["collision"] = bench_batches(model, es, cbatches, True, iters, repeat)
    scaling = bench_scaling(sb, iters) if sb else None
    elapsed = time.perf_counter() - t_start
    base = res["no collision"].get(1)
    lines = ["| collision | B | frames/s | × B=1 loop | call (s) | compile (s) | v2v (mm) "
             "| PA-MPJPE (mm) | colliding pairs |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for label, rows in res.items():
        for b, r in sorted(rows.items()):
            ratio = f"{r['fps'] / base['fps']:.2f}" if base else "–"
            pairs = f"{r['collisions']:.1f}" if label == "collision" else "–"
            on = "on" if label == "collision" else "off"
            lines.append(f"| {on} | {b} | {r['fps']:.2f} | {ratio} | "
                         f"{r['call_s']:.2f} | {r['compile_s']:.1f} | {r['v2v_mm']:.1f} | "
                         f"{r['pa_mpjpe_mm']:.1f} | {pairs} |")  # fmt: skip
    body = (
        f"Procedural body ({model.num_vertices} vertices, {int(model.faces.shape[0])} faces), "
        "float32, "
        f"demo VPoser, {budget_text(fit_options(iters))}, exact 2D of the "
        f"synthetic evaluation set ({len(es)} distinct frames, tiled to B). Baseline (same run): "
        "the B = 1 program in a sequential loop, frames/s = 1 / t(B=1). Accuracy: v2v and "
        "PA-MPJPE over body + hands + face joints after similarity Procrustes.\n\n"
        + "\n".join(lines)
    )
    if scaling:
        t1, t2 = scaling["1 device"], scaling["2 devices"]
        body += (f"\n\n2-device scaling (forced host devices, B = {sb}, no collision): one device "
                 f"{t1:.2f} s, two devices {t2:.2f} s, speed-up {t1 / t2:.2f}× "
                 f"(the host has {os.cpu_count()} cores shared by both devices).")  # fmt: skip
    body += (
        f"\n\nWall time of this benchmark: {elapsed:.0f} s. Plot: `benchmarks/plots/"
        f"{'fit_fps_quick' if args.quick else 'fit_fps'}.png`."
    )
    it = fit_options(iters).max_iters
    # --quick writes its own file, so the README's plot stays that of a full run
    png = PLOTS / ("fit_fps_quick.png" if args.quick else "fit_fps.png")
    plot(res, png, f"SMPLify-X fit, {jax.devices()[0].platform}, {it} it/stage")
    print(body)
    if not args.no_write:
        cmd = command_line("fit", argv)
        append_results("Fit throughput (frames/s vs batch size)", body, cmd)


if __name__ == "__main__":
    main()
