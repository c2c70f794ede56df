"""Collision stages with the pair vertices' pose correctives frozen per detection block.

``FitOptions.frozen_correctives`` (the default) poses the colliding triangles of a collision
stage with the pose-corrective offsets ``P·f(θ₀)`` of the block's start (the detection's pose)
held fixed for the block's iterations, instead of evaluating the ``486 × 3M`` corrective product
and its transpose at every evaluation. The embedded procedural body has no pose correctives
(its ``posedirs`` are zero), so there the two are the same fit bit for bit and only the time
differs. To bound what the approximation changes on a body that has them, this benchmark also
fits a copy of the procedural body given smooth pose correctives of SMPL's size
(:func:`corrective_arrays`: near each body joint, proportional to the joint's ``R − I``,
about 1.5 cm at a right-angle bend), on frames rendered from that body.

Measured, each option compiled once, then called alternately (``--rounds``): seconds per
person, issue 12's eight everyday poses (exact and noisy 2D, one batch of 16, two host
devices), body PA-MPJPE per pose, final losses and colliding pairs of the final mesh; the
live correctives are the baseline.

    python -m benchmarks.correctives [--rounds 2] [--quick] [--no-write]
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile
import time
from typing import Any

import numpy as np

from ._common import body_error_mm, report


def corrective_arrays(path: pathlib.Path, alpha: float = 0.3, sigma: float = 0.08) -> dict:
    """The model arrays of the file at ``path`` with synthetic pose correctives: for each body
    joint ``j`` (1–21) and vertex ``v``, the offset ``α g_vj (R_j − I)(v − c_j)`` with
    ``g_vj = (w_vj + w_v,parent(j)) exp(−|v − c_j|² / 2σ²)`` (skinning weights ``w``, rest
    joint ``c_j``), linear in the entries of ``R_j − I`` as a pose blend shape is (SMPL's
    ``posedirs``, REFERENCE §3 step 4): bulges near the joint of a few centimetres at a
    right-angle bend. A stand-in for the learned correctives of the licensed files."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    v = np.asarray(arrays["v_template"], np.float64)
    w = np.asarray(arrays["weights"], np.float64)
    parents = np.asarray(arrays["kintree_table"])[0].astype(np.int64)
    centers = np.asarray(arrays["J_regressor"], np.float64) @ v
    pd = np.zeros(arrays["posedirs"].shape)  # (V, 3, 9·(J−1)), feature 9(j−1) + 3r + c
    for j in range(1, 22):
        d = v - centers[j]
        g = (w[:, j] + w[:, parents[j]]) * np.exp(-np.sum(d * d, 1) / (2 * sigma**2))
        for r in range(3):
            for c in range(3):
                pd[:, r, 9 * (j - 1) + 3 * r + c] = alpha * g * d[:, c]
    arrays["posedirs"] = pd.astype(arrays["posedirs"].dtype)
    return arrays


def _fits(model: Any, prior: Any, frames: tuple, rounds: int) -> dict[str, dict[str, Any]]:
    import jsmplx

    t, sizes, focal = frames
    variants = {"frozen (default)": True, "live (baseline)": False}
    res: dict[str, dict[str, Any]] = {}
    for name, frozen in variants.items():  # compile, and the result
        opts = jsmplx.FitOptions(frozen_correctives=frozen)
        out = jsmplx.fit(model, t, sizes, prior=prior, focal_lengths=focal, options=opts)
        res[name] = dict(out=out, secs=[], opts=opts)
    for _ in range(rounds):
        for r in res.values():
            t0 = time.perf_counter()
            jsmplx.fit(model, t, sizes, prior=prior, focal_lengths=focal, options=r["opts"])
            r["secs"].append((time.perf_counter() - t0) / len(t))
    return res


def _table(res: dict, gt: np.ndarray, names: list[str]) -> tuple[str, list[np.ndarray]]:
    errs = {k: body_error_mm(r["out"]["joints"][:, :22], gt) for k, r in res.items()}
    lines = ["| variant | s / person (every round) | exact 2D: mean / median / max (mm) | "
             "noisy 2D: mean / median / max (mm) | mean final loss | colliding pairs, final "
             "mesh (sum) |", "|---|---|---|---|---:|---:|"]  # fmt: skip
    n = len(names)
    for k, r in res.items():
        e = errs[k]
        cells = [f"{e[s].mean():.1f} / {np.median(e[s]):.1f} / {e[s].max():.1f}"
                 for s in (slice(0, n), slice(n, 2 * n))]  # fmt: skip
        secs = " / ".join(f"{x:.3f}" for x in r["secs"])
        lines.append(f"| {k} | {secs} | {cells[0]} | {cells[1]} | "
                     f"{np.mean(r['out']['loss']):.1f} | {int(np.sum(r['out']['collisions']))} |")
    return "\n".join(lines), list(errs.values())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="one timed round")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.rounds = 1

    import jax

    jax.config.update("jax_num_cpu_devices", 2)
    import jsmplx

    from .fit import demo_prior
    from .hypotheses import EVERYDAY_POSES, hard_frames

    t_start = time.perf_counter()
    prior = demo_prior()
    src = jsmplx.synthetic.model_path()
    sections = []
    with tempfile.TemporaryDirectory() as tmp:
        bodies = {"procedural body (no correctives)": src}
        dst = pathlib.Path(tmp) / "SMPLX_NEUTRAL.npz"
        np.savez(dst, **corrective_arrays(src))
        bodies["procedural body with synthetic correctives"] = dst
        for label, path in bodies.items():
            model = jsmplx.load_model(path)
            ev = hard_frames(model, (5000.0,), EVERYDAY_POSES, 1000)
            noise = jsmplx.NoiseOptions(pixel_sigma=3.0, drop=0.1, wrong=0.0)
            noisy = jsmplx.corrupt_targets(ev["targets"], noise, np.random.default_rng(0))
            t = np.concatenate([ev["targets"], noisy])
            sizes = np.concatenate([ev["sizes"]] * 2)
            focal = np.concatenate([ev["focal"]] * 2)
            gt = np.concatenate([ev["joints"]] * 2)
            print(label, flush=True)
            res = _fits(model, prior, (t, sizes, focal), args.rounds)
            table, errs = _table(res, gt, ev["names"])
            diff = np.abs(errs[0] - errs[1])
            same = all(np.array_equal(np.asarray(res[k]["out"]["vertices"]),
                                      np.asarray(next(iter(res.values()))["out"]["vertices"]))
                       for k in res)  # fmt: skip
            per = " ".join(f"{x:.1f}" for x in errs[0] - errs[1])
            sections.append(
                f"**{label}.**\n\n{table}\n\nFinal vertices bit-for-bit equal: {same}. "
                f"|Δ PA-MPJPE| per frame, frozen − live: mean {diff.mean():.2f}, max "
                f"{diff.max():.2f} mm (exact then noisy, pose order: {per}).")
            print(sections[-1], flush=True)
    body = (
        "`jsmplx.fit` with `FitOptions(frozen_correctives=True)` (the default) and `False` (the "
        "baseline), otherwise the defaults (8 hypotheses, collision), float32, demo VPoser, "
        "two host devices, issue 12's eight everyday poses (1000 px, f = 5000 px), exact 2D "
        "and 3 px noise with 10 % of the points dropped, one batch of 16; each option "
        f"compiled by a first call, then {args.rounds} timed rounds alternating. Synthetic "
        "correctives: `benchmarks.correctives.corrective_arrays` (alpha 0.3, sigma 0.08 m), the "
        "frames rendered from that body.\n\n" + "\n\n".join(sections))  # fmt: skip
    report("Collision stages: pose correctives frozen per detection block", body,
           "correctives", argv, not args.no_write, t_start)


if __name__ == "__main__":
    main()
