"""Collision stages run to convergence: accuracy and cost against the capped default.

Issue 12 asks that every stage, the collision stages included, runs until its relative loss
change is ≤ rtol, with the cap only a safety net. The default caps a collision stage at
``FitOptions.collision_iters`` = 60 L-BFGS iterations, with colliding pairs detected every
``collision_every`` = 30, and every person of the evaluation hits that cap. This script fits the
same frames with other ``(collision_iters, collision_every)`` pairs, for example ``1000:100``
(a cap that is never the usual stop, and one detection per 100 iterations), and optionally
another number of hypotheses kept after the pruning stage (``60:30:4``; default 2 of 8),
and optionally the stages from the 0-based stage N on solved in Jacobi-scaled variables
(``60:30:2:p3``: :attr:`jsmplx.FitOptions.precondition` = 3, stages 4 and 5), and optionally
another cap on the stages without collision (``60:30:2:m100``: :attr:`jsmplx.FitOptions.max_iters`
= 100 for stages 1–3, default 200), and optionally the L-BFGS memory carried from each stage
to the next or not (``60:30:2:c1`` / ``60:30:2:c0``: :attr:`jsmplx.FitOptions.carry_memory`,
default on), through the public
:func:`jsmplx.fit` with the library's other defaults (8 hypotheses, pruned after stage 3):

- issue 12's eight everyday poses (:data:`benchmarks.hypotheses.EVERYDAY_POSES`, 1000 px,
  f = 5000 px), exact 2D and with 3 px noise and 10 % of the points dropped, fitted as one batch
  of 16 persons, twice: the second call, with the program compiled, gives the time per person;
- the fixed evaluation set (:func:`jsmplx.make_eval_set`, exact and noisy) and the hard poses
  (:data:`benchmarks.hypotheses.HARD_POSES`), fitted as one batch.

Reported: body PA-MPJPE (22 joints, mm) mean / median / max per set, the rows with a capped
stage (any stage: the collision stages or the 200-iteration cap of the others), the mean
L-BFGS iterations of the two collision stages, and seconds per person. Run it with the command
line's two host devices (``JAX_NUM_CPU_DEVICES=2``) to measure what ``jsmplx fit`` does.

    JAX_NUM_CPU_DEVICES=2 python -m benchmarks.convergence
        [--configs 60:30,1000:100,60:30:2:p3,60:30:2:m100,60:30:2:c0] [--frames N] [--no-write]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import jsmplx

from ._common import body_error_mm, report
from .fit import demo_prior, procedural_model
from .hypotheses import HARD_POSES, everyday_frames, hard_frames


def _stats(err: np.ndarray) -> str:
    return f"{err.mean():.1f} / {np.median(err):.1f} / {err.max():.1f}"


def _parse_config(text: str) -> tuple[int, int, int, int | None, int, bool]:
    """``collision_iters:collision_every[:keep][:pN][:mN][:c0|c1]`` as ``(cap, every, keep,
    pre, max_iters, carry)``; keep defaults to 2, pN (precondition) to none, mN (max_iters) and
    c0/c1 (carry_memory off/on) to the library's defaults."""
    nums, tags = [], {}
    for f in text.split(":"):
        if f[:1] in ("p", "m", "c"):
            if f[0] in tags or not f[1:].isdigit():
                raise ValueError(f"bad config field {f!r} in {text!r}")
            tags[f[0]] = int(f[1:])
        elif tags:
            raise ValueError(f"numbers come before pN/mN/cN in {text!r}")
        else:
            nums.append(int(f))
    if not 2 <= len(nums) <= 3:
        raise ValueError(f"expected collision_iters:collision_every[:keep] in {text!r}")
    if tags.get("c", 0) not in (0, 1):
        raise ValueError(f"c0 or c1 expected in {text!r}")
    default = jsmplx.FitOptions()
    return (*(nums + [2])[:3], tags.get("p"), tags.get("m", default.max_iters),
            bool(tags.get("c", default.carry_memory)))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="60:30,1000:100",
                    help="comma-separated collision_iters:collision_every[:keep][:pN][:mN][:cN] "
                    "(keep: hypotheses kept after the pruning stage, default 2; pN: diagonal "
                    "scaling from the 0-based stage N, FitOptions.precondition; mN: cap of the "
                    "stages without collision, FitOptions.max_iters; c0/c1: the L-BFGS memory "
                    "not carried / carried across stages, FitOptions.carry_memory)")  # fmt: skip
    ap.add_argument("--frames", type=int, default=24, help="frames of the evaluation set")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    configs = [_parse_config(c) for c in args.configs.split(",")]
    t_start = time.perf_counter()

    model, prior = procedural_model(), demo_prior()
    ev, noisy = everyday_frames(model)
    n_ev = len(ev["targets"])
    day = (np.concatenate([ev["targets"], noisy]), np.concatenate([ev["sizes"]] * 2),
           np.concatenate([ev["focal"]] * 2), np.concatenate([ev["joints"]] * 2))  # fmt: skip
    es = jsmplx.make_eval_set(args.frames, seed=0)
    hard = hard_frames(model, (5000.0, 1000.0), HARD_POSES, 640)
    parts = [("evaluation set, exact", es.targets_exact, es.image_sizes, es.focal_lengths,
              es.joints),
             ("evaluation set, noisy", es.targets_noisy, es.image_sizes, es.focal_lengths,
              es.joints),
             ("hard poses, exact", hard["targets"], hard["sizes"], hard["focal"],
              hard["joints"])]  # fmt: skip
    sizes = [len(p[1]) for p in parts]
    rest = tuple(
        np.concatenate([p[i][:, :22] if i == 4 else p[i] for p in parts]) for i in (1, 2, 3, 4)
    )

    rows, out = [], {}
    default = jsmplx.FitOptions()
    for cap, every, keep, pre, iters, carry in configs:
        opts = jsmplx.FitOptions(collision_iters=cap, collision_every=every, keep=keep,
                                 precondition=pre, max_iters=iters,
                                 carry_memory=carry)  # fmt: skip
        label = f"cap {cap}, detection every {every}, keep {keep}"
        if pre is not None:
            label += f", preconditioned from stage {pre + 1}"
        if iters != default.max_iters:
            label += f", stages 1–3 capped at {iters}"
        if carry != default.carry_memory:
            label += (", L-BFGS memory carried across stages" if carry else
                      ", L-BFGS memory restarted at every stage")  # fmt: skip
        if opts == default:
            label += " (default)"
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            res = jsmplx.fit(model, day[0], day[1], prior=prior, focal_lengths=day[2],
                             options=opts, batch_size=len(day[0]))  # fmt: skip
            np.asarray(res["joints"])
            times.append(time.perf_counter() - t0)
        e = body_error_mm(res["joints"], day[3])
        coll = np.asarray(res["stage_steps"])[:, -2:].mean(0)
        its = " / ".join(f"{x:.0f}" for x in np.asarray(res["stage_steps"]).mean(0))
        capped = np.asarray(res["stage_capped"]).any(1)
        per = times[1] / len(day[0])
        cells = [_stats(e[:n_ev]), f"{e[n_ev:].mean():.1f}",
                 f"{int(capped.sum())} of {len(capped)}",
                 f"{coll[0]:.0f} / {coll[1]:.0f}", its, f"{per:.3f}"]  # fmt: skip
        res2 = jsmplx.fit(model, rest[0], rest[1], prior=prior, focal_lengths=rest[2],
                          options=opts, batch_size=len(rest[0]))  # fmt: skip
        e2 = body_error_mm(res2["joints"], rest[3])
        cap2 = np.asarray(res2["stage_capped"]).any(1)
        lo = 0
        for n in sizes:
            cells.append(f"{_stats(e2[lo : lo + n])} ({int(cap2[lo : lo + n].sum())})")
            lo += n
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
        print(rows[-1], flush=True)
        out[(cap, every, keep, pre, iters, carry)] = {
            "everyday_exact": float(e[:n_ev].mean()),
            "everyday_noisy": float(e[n_ev:].mean()),
            "s_per_person": per,
        }
    head = ("| collision stages | everyday exact: mean / median / max | everyday noisy: mean "
            "| everyday rows capped | collision-stage iterations (stage 4 / 5) "
            "| winners' iterations per stage (camera, 1–5; everyday, mean) "
            "| s / person (B = 16, compiled) | " + " | ".join(
                f"{p[0]}: mean / median / max (rows capped)" for p in parts) + " |")  # fmt: skip
    body = (
        f"Device {jax.devices()[0].platform} x{jax.device_count()}. Procedural body, demo "
        "VPoser, float32, `jsmplx.fit` with the default options except the collision "
        "stages' cap (`collision_iters`), their detection cadence (`collision_every`) and the "
        "hypotheses kept after pruning (`keep`) and, where the row says so, the stages "
        "solved in Jacobi-scaled variables (`precondition`) or another cap on the stages "
        "without collision (`max_iters`, default 200) or the L-BFGS memory carried from "
        "each stage to the next (`carry_memory`). Everyday: "
        "issue 12's eight poses (1000 px, f = 5000 px), exact, and 3 px noise with 10 % of "
        "the points dropped, one batch of 16, fitted twice (the time is the second, compiled "
        f"call). Evaluation set: {args.frames} frames (seed 0), exact and noisy; hard poses: "
        f"{sizes[2]} frames. Body PA-MPJPE (22 joints) in mm; a row is capped where any of "
        "its stages stopped on its cap.\n\n" + head + "\n|---|" + "---|" * (6 + len(parts))
        + "\n" + "\n".join(rows) + "\n"
    )  # fmt: skip
    report("Collision stages run to convergence", body, "convergence", argv,
           not args.no_write, t_start)  # fmt: skip
    return out


if __name__ == "__main__":
    main()
