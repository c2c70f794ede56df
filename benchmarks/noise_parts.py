"""Where the noisy-2D error comes from: noise on the body points against noise on hands and face.

Issue 12's noisy frames put 3 px of Gaussian noise on every keypoint and drop 10 % of them.
This script splits that corruption by part, on issue 12's eight everyday poses
(:data:`benchmarks.hypotheses.EVERYDAY_POSES`, 1000 px, f = 5000 px): the same corrupted
targets (seed 0) on all 118 points, on the 25 body points only (hands and face exact), and on
the hands and face only (body exact). Each is fitted with :func:`jsmplx.fit` and the library's
defaults, once with the collision term and once without, in one batch of 24 persons. Reported:
body PA-MPJPE (22 joints, mm), mean and per pose.

    python -m benchmarks.noise_parts [--no-write]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import jsmplx

from ._common import body_error_mm, report
from .fit import demo_prior, procedural_model
from .hypotheses import everyday_frames

#: OpenPose BODY_25 points come first in the SMPLify-X targets (then 2 × 21 hand, 51 face)
BODY_POINTS = 25


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    model, prior = procedural_model(), demo_prior()
    ev, noisy = everyday_frames(model)
    exact = ev["targets"]
    body = exact.copy()
    body[:, :BODY_POINTS] = noisy[:, :BODY_POINTS]
    rest = exact.copy()
    rest[:, BODY_POINTS:] = noisy[:, BODY_POINTS:]
    variants = (("all points noisy", noisy), ("body points noisy, hands and face exact", body),
                ("hands and face noisy, body points exact", rest))  # fmt: skip
    n = len(exact)
    targets = np.concatenate([v for _, v in variants])
    sizes = np.concatenate([ev["sizes"]] * len(variants))
    focal = np.concatenate([ev["focal"]] * len(variants))
    gt = np.concatenate([ev["joints"]] * len(variants))
    poses = [name.split(",")[0] for name in ev["names"]]
    lines = ["| corruption | collision | mean (mm) | " + " | ".join(poses) + " |",
             "|---|---|---:|" + "---:|" * n]  # fmt: skip
    out = {}
    for use in (True, False):
        opts = jsmplx.FitOptions(use_collision=use)
        res = jsmplx.fit(model, targets, sizes, prior=prior, focal_lengths=focal,
                         options=opts, batch_size=len(targets))  # fmt: skip
        err = body_error_mm(res["joints"], gt)
        for k, (name, _) in enumerate(variants):
            e = err[k * n : (k + 1) * n]
            out[(name, use)] = float(e.mean())
            lines.append(f"| {name} | {'on' if use else 'off'} | {e.mean():.1f} | "
                         + " | ".join(f"{x:.1f}" for x in e) + " |")  # fmt: skip
            print(lines[-1], flush=True)
    text = (
        f"Device {jax.devices()[0].platform} x{jax.device_count()}. Issue 12's eight everyday "
        "poses rebuilt (1000 px, f = 5000 px), procedural body, demo VPoser, float32, "
        "`jsmplx.fit` with the default options (collision on, then off). The corruption is "
        "that of the noisy set (3 px, 10 % of the points dropped, seed 0), applied to all "
        "points, to the 25 body points only, or to the hands and face only. Body PA-MPJPE "
        "(22 joints) in mm.\n\n" + "\n".join(lines) + "\n"
    )  # fmt: skip
    report("Noisy 2D: which points' noise costs the accuracy", text, "noise_parts", argv,
           not args.no_write, t_start)  # fmt: skip
    return out


if __name__ == "__main__":
    main()
