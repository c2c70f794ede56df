"""Train the demonstration gender classifier shipped as ``jsmplx/data/gender_demo.npz``.

No licensed data and no ImageNet weights can ship, so the demo is a *narrow* ResNet-18 (stem
width 8 instead of 64: the same 18-layer topology with 1/8 of the channels, ~1/64 of the
weights) trained on rendered crops of the male and female procedural bodies
(:func:`jsmplx.gender.render_crops`: random poses, shapes, cameras, lighting, clothing colours
and backgrounds; §9.1 crop criteria). Training follows §9.2 (head alone 2 epochs at each of
1e-3..1e-6, then the whole net 2 epochs at each of 5e-5..1e-7, Adam, cross-entropy + L2), after
a from-scratch stage of the whole network that stands in for the ImageNet initialisation: the
same loss plus two auxiliary tasks on the renders' exact keypoints, through throw-away heads:
the regression of body measurements in the crop (:func:`body_measurements`) and heatmaps of
the 15 main joints from the stride-8 and stride-16 stage maps
(:func:`jsmplx.gender.heatmap_loss`), with a cosine-decayed learning rate. Held-out crops
come from other seeds (other bodies, poses and cameras); the script reports, overall and per
gender, the held-out accuracy, the share accepted at confidence 0.9 and the accuracy among
those, with the classifier file it replaces evaluated on the same crops as the baseline.

    python -m benchmarks.train_demo_gender [--renders 1500@0,4000@1000,4000@2000]
        [--test-frames 300 --width 8 --heatmap-weight 1]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

import numpy as np

from jsmplx import gender

from ._common import append_results, command_line

ROOT = pathlib.Path(__file__).resolve().parents[1]


#: The 15 main BODY_25 joints (nose, neck, arms, mid-hip, legs) and their mirror images.
_MAIN = np.arange(15)
_MIRROR = np.array([0, 1, 5, 6, 7, 2, 3, 4, 8, 12, 13, 14, 9, 10, 11])


def body_measurements(kps: np.ndarray, size: int = gender.INPUT_SIZE) -> np.ndarray:
    """Auxiliary targets of the scratch stage: the distances between the 15 main joints in the
    crop (exact projections ``(N, 25, 3)``, crop pixels), in units of the crop side, averaged
    with those of the mirrored joints so that a horizontal flip leaves them unchanged; NaN
    where a joint is outside the image. ``(N, 105)``."""
    xy = np.where(kps[:, _MAIN, 2:3] > 0, kps[:, _MAIN, :2], np.nan) / size
    d = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1)
    d = 0.5 * (d + d[:, _MIRROR][:, :, _MIRROR])
    iu = np.triu_indices(len(_MAIN), 1)
    return d[:, iu[0], iu[1]]


def make_data(
    frames: int | list[tuple[int, int]], seed: int = 0
) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Crops of ``frames`` male and ``frames`` female renders (or of each ``(count, seed)``
    chunk of a list, per gender); labels; rejected count; the exact keypoints in the crops."""
    chunks = [(frames, seed)] if isinstance(frames, int) else frames
    xs, ys, ks, rej = [], [], [], 0
    for n, s in chunks:
        for label, g in enumerate(gender.CLASSES):
            t0 = time.perf_counter()
            c, r, k = gender.render_crops(n, g, seed=s + 7919 * label, with_keypoints=True)
            print(f"rendered {n} {g} frames (seed {s}): {len(c)} crops, {r} rejected "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
            xs.append(c)
            ys.append(np.full(len(c), label))
            ks.append(k)
            rej += r
    return np.concatenate(xs), np.concatenate(ys), rej, np.concatenate(ks)


def _chunks(text: str) -> list[tuple[int, int]]:
    """``"1500@0,4000@1000"`` → ``[(1500, 0), (4000, 1000)]``: renders per gender @ seed."""
    out = []
    for part in text.split(","):
        n, _, s = part.partition("@")
        out.append((int(n), int(s or 0)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "jsmplx" / "data" / "gender_demo.npz"))
    ap.add_argument("--frames", type=int, default=1500, help="training renders per gender")
    ap.add_argument("--renders", default=None, metavar="N@SEED,...",
                    help="training renders per gender in chunks of N renders from SEED "
                         "(replaces --frames and --seed for the training crops)")
    ap.add_argument("--test-frames", type=int, default=300, help="held-out renders per gender")
    ap.add_argument("--width", type=int, default=8)
    ap.add_argument("--scratch-epochs", type=int, default=10)
    ap.add_argument("--scratch-lr", type=float, default=2e-3)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument(
        "--aux-weight",
        type=float,
        default=1.0,
        help="weight of the body-measurement regression in the scratch stage",
    )
    ap.add_argument("--heatmap-weight", type=float, default=1.0,
                    help="weight of the keypoint heatmaps (15 main joints) in the scratch stage")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data-cache", default=None, help="npz to keep / reuse the rendered crops")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    ap.add_argument("--evaluate-seed", type=int, default=None, metavar="S",
                    help="no training: score the classifier file --out on a fresh held-out set "
                         "of --test-frames renders per gender from seed S, as it is and "
                         "averaged with its mirror image")
    args = ap.parse_args()
    if args.evaluate_seed is not None:
        _evaluate_only(args)
        return

    load0 = os.getloadavg()[0]
    out = pathlib.Path(args.out)
    baseline = gender.load(out) if out.exists() else None
    t0 = time.perf_counter()
    cache = pathlib.Path(args.data_cache) if args.data_cache else None
    if cache is not None and cache.exists():
        z = np.load(cache)
        x, y, xt, yt, kp = z["x"], z["y"], z["xt"], z["yt"], z["kp"]
        rej, rej_t = int(z["rej"]), int(z["rej_t"])
        if "frames" in z.files:  # the render counts of the cached crops
            args.frames, args.test_frames = int(z["frames"]), int(z["test_frames"])
        if "renders" in z.files:
            args.renders = str(z["renders"])
    else:
        x, y, rej, kp = make_data(_chunks(args.renders) if args.renders else args.frames,
                                  args.seed)  # fmt: skip
        xt, yt, rej_t, _ = make_data(args.test_frames, args.seed + 100_003)
        if cache is not None:
            np.savez(cache, x=x, y=y, xt=xt, yt=yt, rej=rej, rej_t=rej_t, kp=kp,
                     frames=args.frames, test_frames=args.test_frames,
                     renders=args.renders or f"{args.frames}@{args.seed}")  # fmt: skip
    if args.renders:
        args.frames = sum(n for n, _ in _chunks(args.renders))
    t_data = time.perf_counter() - t0
    print(f"data: {len(x)} train crops ({rej} renders rejected by §9.1), {len(xt)} held-out "
          f"({rej_t} rejected), {t_data:.0f} s")  # fmt: skip

    config = gender.TrainConfig(
        width=args.width, scratch_epochs=args.scratch_epochs, scratch_lr=args.scratch_lr,
        batch_size=args.batch_size, seed=args.seed, aux_weight=args.aux_weight,
        heatmap_weight=args.heatmap_weight,
    )  # fmt: skip
    t1 = time.perf_counter()
    aux = body_measurements(kp)
    aux = (aux - np.nanmean(aux, 0)) / np.nanstd(aux, 0)  # unit variance per target
    res = gender.train(x, y, config, aux_targets=aux if args.aux_weight > 0 else None,
                       aux_keypoints=kp[:, _MAIN] if args.heatmap_weight > 0 else None,
                       keypoint_mirror=_MIRROR, log=lambda m: print(m, flush=True))  # fmt: skip
    t_train = time.perf_counter() - t1

    ev = gender.evaluate(res.params, xt, yt)
    rows = {"all": _scores(ev["probs"], yt)}
    rows.update({g: _scores(ev["probs"], yt, k) for k, g in enumerate(gender.CLASSES)})
    base_rows = None
    if baseline is not None:  # the classifier the run replaces, on the same held-out crops
        bp = gender.evaluate(baseline, xt, yt)["probs"]
        base_rows = {"all": _scores(bp, yt)}
        base_rows.update({g: _scores(bp, yt, k) for k, g in enumerate(gender.CLASSES)})
    summary = {
        "train_crops": int(len(x)), "heldout_crops": int(len(xt)),
        "criteria_rejected_train": rej, "criteria_rejected_heldout": rej_t,
        "heldout": rows, "baseline_heldout": base_rows,
        "best_val_loss": res.best_val_loss, "best_val_accuracy": res.best_val_accuracy,
        "width": args.width, "data_s": t_data, "train_s": t_train,
    }  # fmt: skip
    print(json.dumps(summary, indent=1))
    al = rows["all"]
    gender.save(
        args.out, res.params,
        description="jsmplx demonstration gender classifier: ResNet-18 of width "
        f"{args.width}, trained on rendered procedural bodies only (not real people)",
        heldout_accuracy=al["accuracy"], accepted_at_threshold=al["accepted"],
        accuracy_among_accepted=al["accuracy_accepted"], train_crops=len(x), seed=args.seed,
    )  # fmt: skip
    print(f"wrote {args.out} ({pathlib.Path(args.out).stat().st_size / 1e3:.0f} kB)")
    if not args.no_record:
        load = os.getloadavg()
        table = ["| classifier | crops | accuracy | accepted at 0.9 | accuracy among accepted |",
                 "|---|---|---|---|---|"]  # fmt: skip
        for name, rs in (("this run", rows), ("replaced file (baseline)", base_rows)):
            for k, r in (rs or {}).items():
                table.append(f"| {name}: {k} | {r['n']} | {100 * r['accuracy']:.1f} % | "
                             f"{100 * r['accepted']:.1f} % | "
                             f"{100 * r['accuracy_accepted']:.1f} % |")  # fmt: skip
        body = (
            f"Narrow ResNet-18 (width {args.width}, {_n_weights(res.params)} weights) trained "
            f"on {len(x)} rendered crops of the male/female procedural bodies ({args.frames} "
            f"renders per gender; {rej} failed the §9.1 criteria); held out: {len(xt)} crops "
            f"from other seeds ({args.test_frames} renders per gender, {rej_t} failed the "
            "criteria). Baseline in the same run: the classifier file this run replaces, on the "
            "same held-out crops.\n\n" + "\n".join(table) + "\n\n"
            f"Rendering {t_data:.0f} s, training {t_train:.0f} s (shared 2-core machine, load "
            f"average {load0:.1f} at the start, {load[0]:.1f} at the end: upper bounds). "
            f"Schedule: {args.scratch_epochs} scratch epochs at {args.scratch_lr:g} "
            f"(cosine decay; auxiliary body-measurement regression weighted {args.aux_weight:g}, "
            f"keypoint heatmaps of stages {config.heatmap_stages} weighted "
            f"{args.heatmap_weight:g}), "
            "then §9.2 (head 4×2 epochs, full 4×2 epochs); the snapshot with the best "
            "validation loss is kept.\n"
        )
        append_results("Gender classifier (demo)", body, command_line("train_demo_gender"))


def _evaluate_only(args: argparse.Namespace) -> None:
    """A second held-out check of a shipped classifier on renders from unseen seeds."""
    load0 = os.getloadavg()[0]
    params = gender.load(args.out)
    t0 = time.perf_counter()
    xt, yt, rej_t, _ = make_data(args.test_frames, args.evaluate_seed)
    t_data = time.perf_counter() - t0
    p = gender.classify_crops(params, xt)
    pm = (p + gender.classify_crops(params, xt[:, :, ::-1])) / 2  # mirror average
    table = ["| scoring | crops | accuracy | accepted at 0.9 | accuracy among accepted |",
             "|---|---|---|---|---|"]  # fmt: skip
    for name, probs in (("as shipped", p), ("mean with the mirrored crop", pm)):
        rows = {"all": _scores(probs, yt)}
        rows.update({g: _scores(probs, yt, k) for k, g in enumerate(gender.CLASSES)})
        for k, r in rows.items():
            table.append(f"| {name}: {k} | {r['n']} | {100 * r['accuracy']:.1f} % | "
                         f"{100 * r['accepted']:.1f} % | {100 * r['accuracy_accepted']:.1f} % |")
    body = (f"`{pathlib.Path(args.out).name}` on a fresh held-out set: {len(xt)} crops of "
            f"{args.test_frames} renders per gender from seed {args.evaluate_seed} (not used in "
            f"training or in the first held-out set; {rej_t} renders failed the §9.1 criteria). "
            "No training. Rendering "
            f"{t_data:.0f} s; load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} "
            "at the end.\n\n" + "\n".join(table) + "\n")  # fmt: skip
    print(body)
    if not args.no_record:
        append_results("Gender classifier (demo): second held-out set", body,
                       command_line("train_demo_gender"))


def _scores(probs: np.ndarray, labels: np.ndarray, cls: int | None = None) -> dict[str, float]:
    """Accuracy, share accepted at the 0.9 threshold and accuracy among those (of class
    ``cls`` only, or all)."""
    sel = np.ones(len(labels), bool) if cls is None else labels == cls
    p, y = probs[sel], labels[sel]
    pred, ok = p.argmax(1), p.max(1) >= gender.THRESHOLD
    return {
        "n": int(sel.sum()),
        "accuracy": float((pred == y).mean()),
        "accepted": float(ok.mean()),
        "accuracy_accepted": float((pred[ok] == y[ok]).mean()) if ok.any() else float("nan"),
    }


def _n_weights(params: object) -> int:
    import jax

    return sum(int(np.size(a)) for a in jax.tree_util.tree_leaves(params))


if __name__ == "__main__":
    main()
