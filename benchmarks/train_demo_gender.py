"""Train the demonstration gender classifier shipped as ``jsmplx/data/gender_demo.npz``.

No licensed data and no ImageNet weights can ship, so the demo is a *narrow* ResNet-18 (stem
width 8 instead of 64: the same 18-layer topology with 1/8 of the channels, ~1/64 of the
weights) trained on rendered crops of the male and female procedural bodies
(:func:`jsmplx.gender.render_crops`: random poses, shapes, cameras, lighting, clothing colours
and backgrounds; §9.1 crop criteria). Training follows §9.2 (head alone 2 epochs at each of
1e-3..1e-6, then the whole net 2 epochs at each of 5e-5..1e-7, Adam, cross-entropy + L2), after
a from-scratch stage of the whole network that stands in for the ImageNet initialisation.
Held-out crops come from other seeds (other bodies, poses and cameras); the script reports the
held-out accuracy, the share accepted at confidence 0.9 and the accuracy among those.

    python -m benchmarks.train_demo_gender [--frames 350 --test-frames 120 --width 8]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from jsmplx import gender

from ._common import append_results, command_line

ROOT = pathlib.Path(__file__).resolve().parents[1]


def make_data(frames: int, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Crops of ``frames`` male and ``frames`` female renders; labels; rejected count."""
    xs, ys, rej = [], [], 0
    for label, g in enumerate(gender.CLASSES):
        t0 = time.perf_counter()
        c, r = gender.render_crops(frames, g, seed=seed + 7919 * label)
        print(f"rendered {frames} {g} frames: {len(c)} crops, {r} rejected "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
        xs.append(c)
        ys.append(np.full(len(c), label))
        rej += r
    return np.concatenate(xs), np.concatenate(ys), rej


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "jsmplx" / "data" / "gender_demo.npz"))
    ap.add_argument("--frames", type=int, default=350, help="training renders per gender")
    ap.add_argument("--test-frames", type=int, default=120, help="held-out renders per gender")
    ap.add_argument("--width", type=int, default=8)
    ap.add_argument("--scratch-epochs", type=int, default=10)
    ap.add_argument("--scratch-lr", type=float, default=2e-3)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data-cache", default=None, help="npz to keep / reuse the rendered crops")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args()

    t0 = time.perf_counter()
    cache = pathlib.Path(args.data_cache) if args.data_cache else None
    if cache is not None and cache.exists():
        z = np.load(cache)
        x, y, xt, yt = z["x"], z["y"], z["xt"], z["yt"]
        rej, rej_t = int(z["rej"]), int(z["rej_t"])
    else:
        x, y, rej = make_data(args.frames, args.seed)
        xt, yt, rej_t = make_data(args.test_frames, args.seed + 100_003)
        if cache is not None:
            np.savez(cache, x=x, y=y, xt=xt, yt=yt, rej=rej, rej_t=rej_t)
    t_data = time.perf_counter() - t0
    print(f"data: {len(x)} train crops ({rej} renders rejected by §9.1), {len(xt)} held-out "
          f"({rej_t} rejected), {t_data:.0f} s")  # fmt: skip

    config = gender.TrainConfig(
        width=args.width, scratch_epochs=args.scratch_epochs, scratch_lr=args.scratch_lr,
        batch_size=args.batch_size, seed=args.seed,
    )  # fmt: skip
    t1 = time.perf_counter()
    res = gender.train(x, y, config, log=lambda m: print(m, flush=True))
    t_train = time.perf_counter() - t1

    ev = gender.evaluate(res.params, xt, yt)
    conf = ev["probs"].max(1)
    pred = ev["probs"].argmax(1)
    acc_mask = conf >= gender.THRESHOLD
    accepted = float(acc_mask.mean())
    acc_acc = float((pred[acc_mask] == yt[acc_mask]).mean()) if acc_mask.any() else float("nan")
    per = {g: float((pred[yt == k] == k).mean()) for k, g in enumerate(gender.CLASSES)}
    summary = {
        "train_crops": int(len(x)), "heldout_crops": int(len(xt)),
        "criteria_rejected_train": rej, "criteria_rejected_heldout": rej_t,
        "heldout_accuracy": ev["accuracy"], "accepted_at_0.9": accepted,
        "accuracy_among_accepted": acc_acc, "per_class_accuracy": per,
        "best_val_loss": res.best_val_loss, "best_val_accuracy": res.best_val_accuracy,
        "width": args.width, "data_s": t_data, "train_s": t_train,
    }  # fmt: skip
    print(json.dumps(summary, indent=1))
    gender.save(
        args.out, res.params,
        description="jsmplx demonstration gender classifier: ResNet-18 of width "
        f"{args.width}, trained on rendered procedural bodies only (not real people)",
        heldout_accuracy=ev["accuracy"], accepted_at_threshold=accepted,
        accuracy_among_accepted=acc_acc, train_crops=len(x), seed=args.seed,
    )  # fmt: skip
    print(f"wrote {args.out} ({pathlib.Path(args.out).stat().st_size / 1e3:.0f} kB)")
    if not args.no_record:
        import os

        load = os.getloadavg()
        body = (
            f"Narrow ResNet-18 (width {args.width}) trained on {len(x)} rendered crops of the "
            f"male/female procedural bodies ({args.frames} renders per gender; {rej} failed the "
            f"§9.1 criteria); held out: {len(xt)} crops from other seeds ({rej_t} renders "
            "failed the criteria).\n\n"
            "| held-out accuracy | accepted at 0.9 | accuracy among accepted | male | female |\n"
            "|---|---|---|---|---|\n"
            f"| {100 * ev['accuracy']:.1f} % | {100 * accepted:.1f} % | {100 * acc_acc:.1f} % | "
            f"{100 * per['male']:.1f} % | {100 * per['female']:.1f} % |\n\n"
            f"Rendering {t_data:.0f} s, training {t_train:.0f} s (shared 2-core machine, load "
            f"average {load[0]:.1f}: upper bounds). Schedule: {args.scratch_epochs} scratch "
            f"epochs at {args.scratch_lr:g}, then §9.2 (head 4×2 epochs, full 4×2 epochs).\n"
        )
        append_results("Gender classifier (demo)", body, command_line("train_demo_gender"))


if __name__ == "__main__":
    main()
