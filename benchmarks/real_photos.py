"""Real OpenPose output through ``jsmplx fit``: are all persons fitted, and how well?

The two photos of ``tests/data/real_openpose`` (5 persons, real OpenPose BODY_25 + hands + face,
one person with negative face confidences) are fitted by the command line's path
(:func:`jsmplx.main`, the SMPLify-X engine, embedded procedural body, demo VPoser). Reported per
person: the median 2D distance between the detected and the fitted body keypoints (detected
points only; Neck and hips, which SMPLify-X does not fit, left out) as a fraction of the
person's height in the image (the vertical extent of the detected body keypoints); the
issue's target is a median over persons of at most 3 %. There is no ground truth.

    python -m benchmarks.real_photos [--quick] [--iters N] [--no-write]
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile
import time

import numpy as np

import jsmplx

from ._common import append_results, command_line

DATA = pathlib.Path(__file__).resolve().parents[1] / "tests" / "data" / "real_openpose"


def reprojection(out: pathlib.Path) -> list[tuple[str, float, float]]:
    """``(image/person, median body error px, height px)`` of every saved result."""
    rows = []
    for f in sorted((out / "results").glob("*/*.npz")):
        with np.load(f) as z:
            kp, fit = z["keypoints_2d"][:25], z["joints_2d"][:25]
        use = kp[:, 2] > 0
        use[list(jsmplx.openpose.zero_weight_targets())] = False
        err = np.linalg.norm(kp[use, :2] - fit[use], axis=1)
        ys = kp[kp[:, 2] > 0, 1]
        name = f"{f.parent.name}/{f.stem}"
        rows.append((name, float(np.median(err)), float(ys.max() - ys.min())))
    return rows


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 iterations per stage")
    ap.add_argument("--iters", type=int, default=None,
                    help="cap per stage (default: the command line's, as a user runs it)")
    ap.add_argument("--no-write", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args(argv)
    iters = args.iters or (3 if args.quick else None)
    budget = [] if iters is None else ["--maxiters", str(iters)]
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "out"
        t0 = time.perf_counter()
        code = jsmplx.main(["fit", "--data-folder", str(DATA), "--output-folder", str(out),
                            *budget, "--batch-size", "5", "--no-progress", "-q"])  # fmt: skip
        wall = time.perf_counter() - t0
        rows = reprojection(out)
    rel = [e / h * 100 for _, e, h in rows]
    lines = ["| person | median body error (px) | height (px) | error / height |",
             "|---|---:|---:|---:|"]  # fmt: skip
    for (n, e, h), r in zip(rows, rel, strict=True):
        lines.append(f"| {n} | {e:.1f} | {h:.0f} | {r:.2f} % |")
    body = (
        "The 2 photos of `tests/data/real_openpose` (5 persons), `jsmplx fit` with "
        + ("the command line's defaults (search, collision, stopping tolerance and caps)"
           if iters is None else f"at most {iters} L-BFGS iterations per stage")
        + ", the embedded procedural body and the demo VPoser, "
        f"batch of 5 (exit code {code}; wall time {wall:.0f} s, compilation included unless the "
        "compile cache had the program; shared "
        f"machine: an upper bound). Persons fitted: {len(rows)} of 5. Median over persons of "
        f"the body reprojection error relative to the person's height: **{np.median(rel):.2f} %** "
        "(target ≤ 3 %).\n\n" + "\n".join(lines) + "\n"
    )  # fmt: skip
    print(body)
    if not args.no_write:
        append_results("Real OpenPose photos through jsmplx fit", body, command_line("real_photos"))
    return {"persons": len(rows), "median_rel_pct": float(np.median(rel))}


if __name__ == "__main__":
    main()
