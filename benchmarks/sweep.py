"""Sensitivity of the fit to each weight λ (SMPL-X supplementary, Fig. A.7).

Each λ of the SMPLify-X schedule (data, body, shape, expression, hand, jaw, hand joints, face
joints; collision too with ``--collision``) is scaled by ``1 + f`` for ``f`` in −25 % … +25 %,
all weight sets are stacked and fitted by **one** compiled program (``jax.vmap`` of
``fit_rows`` over the weight axis, :func:`jsmplx._sweep.run_sweep`) on frames of the fixed
synthetic evaluation set with noisy 2D, and the relative change of the mean v2v error against
the unperturbed schedule is reported (the paper: under 6 %). The baseline measured in the
same run is the unperturbed schedule itself (weight set 0 of the same program). Writes the plot
``benchmarks/plots/sweep.png``.

    python -m benchmarks.sweep [--quick] [--frames 16] [--iters N] [--collision] [--no-write]
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from ._common import append_results, budget_text, command_line, fit_options
from .fit import demo_prior, eval_set, procedural_model

PLOTS = pathlib.Path(__file__).resolve().parent / "plots"


def main(argv: list[str] | None = None) -> None:
    from jsmplx import DEFAULT_FACTORS, plot_sensitivity, run_sweep

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="4 frames, factors ±25 %, 10 iterations")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument(
        "--iters", type=int, default=None, help="default: the library's iteration budget"
    )
    ap.add_argument("--factors", default=",".join(str(f) for f in DEFAULT_FACTORS))
    ap.add_argument("--collision", action="store_true", help="collision term on (and swept)")
    ap.add_argument("--exact", action="store_true", help="exact instead of noisy 2D")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        n, iters, factors = 4, 10, (-0.25, 0.25)
    else:
        n, iters, factors = (
            args.frames,
            args.iters,
            tuple(float(f) for f in args.factors.split(",")),
        )
    t0 = time.perf_counter()
    es = eval_set(n)
    model = procedural_model()
    opts = fit_options(iters, use_collision=args.collision)
    res = run_sweep(model, es.targets(not args.exact), es.image_sizes, es.vertices, es.joints,
                    prior=demo_prior(), focal_lengths=es.focal_lengths, options=opts,
                    factors=factors)  # fmt: skip
    elapsed = time.perf_counter() - t0
    w = len(res.labels)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    plot_sensitivity(res, ax, title=f"Fig. A.7 sweep: {n} frames, {w} weight sets, one vmap")
    fig.tight_layout()
    PLOTS.mkdir(parents=True, exist_ok=True)
    name = "sweep_quick.png" if args.quick else "sweep.png"  # the README shows a full run's
    fig.savefig(PLOTS / name, dpi=120)
    plt.close(fig)
    base_v2v = float(np.nanmean(res.v2v[0]) * 1000)
    body = (
        f"{n} frames of the synthetic evaluation set ({'exact' if args.exact else 'noisy'} 2D), "
        f"procedural body, float32, demo VPoser, {budget_text(opts)}, collision "
        f"{'on' if args.collision else 'off'}. {w} weight sets (base + each λ × "
        f"{len(factors)} factors) fitted as one `vmap` over the weight axis: "
        f"{res.v2v.shape[0] * res.v2v.shape[1]} fits in {res.seconds:.1f} s (compile included). "
        f"Baseline (weight set 0, same program): mean v2v {base_v2v:.1f} mm. Largest |relative "
        f"change| {100 * res.max_abs_relative:.2f} % (paper: < 6 %).\n\n"
        "Relative change of the mean v2v error (%; v2v after a similarity alignment of the "
        "fitted vertices to the true ones):\n\n"
        + res.table()
        + f"\n\nWall time of this benchmark: {elapsed:.0f} s. Plot: `benchmarks/plots/{name}`."
    )
    print(body)
    if not args.no_write:
        cmd = command_line("sweep", argv)
        append_results("Weight sensitivity sweep (Fig. A.7)", body, cmd)


if __name__ == "__main__":
    main()
