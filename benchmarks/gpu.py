"""Fitting throughput on an accelerator: frames/s at B = 256 and 1,024, with and without the
collision stages.

The whole SMPLify-X procedure (camera initialisation, camera stage, the annealing stages) is one
compiled :func:`jsmplx.fit_rows` program per batch size, on the procedural body of official size
in float32 with the shipped demo VPoser, fed the exact 2D targets of synthetic frames (tiled to
``B`` rows). Per configuration: the compile time (first call minus a compiled call), the wall
time of one compiled call and frames/s. The backend-specific choices in use
(:mod:`jsmplx._backend`: collision detection under ``lax.map`` or ``vmap``, pair capacity) are
recorded with the numbers; ``--batching map,vmap`` times both detection forms. The baseline in
the same run is B = 1 on the same device (one frame at a time). Sized to finish in under 5
minutes on one GPU; ``--quick`` runs the collision program at B = 2 with one iteration a stage,
a CPU check of the script (tests/test_backend.py).

    python -m benchmarks.gpu [--quick] [--batches 256,1024] [--iters N] [--batching vmap]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import jsmplx
from jsmplx import synthetic

from ._common import append_results, command_line


def _targets(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SMPLify-X targets, image sizes and focal lengths of ``n`` synthetic frames."""
    frames = synthetic.make_frames(n, 0, prefix="gpu_", render=False)
    t = np.stack([jsmplx.openpose.person_targets(f.keypoints["people"][0]) for f in frames])
    sizes = np.array([[f.image.shape[1], f.image.shape[0]] for f in frames], np.float64)
    return t, sizes, np.full(n, 5000.0)


def bench(
    batches: list[int], collision: bool, iters: int | None, frames: tuple[np.ndarray, ...]
) -> dict[int, dict[str, float]]:
    """Compile time, call time and frames/s of ``fit_rows`` for each batch size."""
    model = jsmplx.load_model(synthetic.model_path(layout="smplx"))
    prior = jsmplx.BodyPrior(kind="vposer", vposer=jsmplx.vposer.load_demo())
    sched = jsmplx.default_schedule(jnp.float32)
    kw = {} if iters is None else {"max_iters": iters, "camera_iters": iters,
                                   "collision_iters": iters}  # fmt: skip
    opts = jsmplx.FitOptions(use_collision=collision, **kw).for_schedule(sched)
    cap = jsmplx.backend_choices().collision_capacity
    coll = jsmplx.self_collision(model, max_collisions=cap) if collision else None
    problem = jsmplx.make_problem(model, prior, collision=coll)
    targets, sizes, focal = frames
    out = {}
    for b in batches:
        idx = np.arange(b) % targets.shape[0]
        data, _ = jsmplx.prepare_frames(targets[idx], sizes[idx], focal[idx], jnp.float32)
        orient = jnp.tile(jnp.asarray([np.pi, 0.0, 0.0], jnp.float32), (b, 1))
        t0 = time.perf_counter()
        jax.block_until_ready(jsmplx.fit_rows(problem, sched, data, orient, opts))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = jax.block_until_ready(jsmplx.fit_rows(problem, sched, data, orient, opts))
        call = time.perf_counter() - t0
        out[b] = {"compile_s": max(first - call, 0.0), "call_s": call, "fps": b / call,
                  "finite": float(np.mean(np.isfinite(np.asarray(res.loss))))}  # fmt: skip
        print(f"collision={collision!s:5} B={b:5d}: {b / call:9.2f} frames/s (call {call:.2f} s, "
              f"compile {first - call:.1f} s)", flush=True)  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> dict[str, dict[int, dict[str, float]]]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="B = 2, collision, 1 iteration")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (256,1024)")
    ap.add_argument("--iters", type=int, default=None, help="L-BFGS iterations a stage")
    ap.add_argument("--batching", default=None, help="detection forms, e.g. map,vmap")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args(argv)
    batches = [int(b) for b in (args.batches or ("2" if args.quick else "256,1024")).split(",")]
    iters = 1 if args.quick and args.iters is None else args.iters
    frames = _targets(4 if args.quick else 16)
    choices = jsmplx.backend_choices()
    forms = args.batching.split(",") if args.batching else [choices.collision_batching]
    base = [1]
    results: dict[str, dict[int, dict[str, float]]] = {}
    if not args.quick:  # quick: the collision program only (one compilation)
        results["no collision"] = bench(base + batches, False, iters, frames)
    for form in forms:
        os.environ["JSMPLX_COLLISION_BATCHING"] = form
        results[f"collision ({form})"] = bench(batches, True, iters, frames)
    os.environ.pop("JSMPLX_COLLISION_BATCHING", None)
    dev = jax.devices()[0]
    rows = ["| configuration | B | frames/s | call (s) | compile (s) |", "|---|---|---|---|---|"]
    for name, res in results.items():
        for b, r in res.items():
            rows.append(f"| {name} | {b} | {r['fps']:.1f} | {r['call_s']:.2f} | "
                        f"{r['compile_s']:.1f} |")  # fmt: skip
    budget = "the default iteration budget" if iters is None else f"{iters} iterations a stage"
    body = (
        f"Device: {dev.platform} {getattr(dev, 'device_kind', '')}. `fit_rows` of the procedural "
        f"body (official size), float32, demo VPoser, {budget}, exact synthetic 2D targets. "
        f"Backend choices: detection batching {choices.collision_batching}, pair capacity "
        f"{choices.collision_capacity}, default batch size {choices.batch_size}. Baseline: B = 1 "
        "on the same device, same run (no collision row)."
        + (f" Load average at the end: {os.getloadavg()[0]:.1f}." if dev.platform == "cpu" else "")
        + "\n\n" + "\n".join(rows)
    )  # fmt: skip
    print(body)
    if not args.no_record:
        append_results("Accelerator throughput", body, command_line("gpu", argv))
    return results


if __name__ == "__main__":
    main()
