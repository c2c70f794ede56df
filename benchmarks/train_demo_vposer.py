"""Train the demonstration VPoser prior shipped as ``jsmplx/data/vposer_demo.npz``.

The licensed AMASS-trained V02_05 cannot be shipped, so the embedded default is a VPoser v2
(same architecture and sizes: 63 → 512 → 32 → 512 → 126) trained on synthetic, joint-limit
aware poses of :mod:`jsmplx._posegen`. It is a *demonstration* prior: it keeps decoded poses
anatomically plausible but knows nothing of real motion statistics.

    .venv/bin/python -m benchmarks.train_demo_vposer [--out jsmplx/data/vposer_demo.npz]
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from jsmplx import sample_body_poses, vposer

ROOT = pathlib.Path(__file__).resolve().parents[1]


def make_data(n: int, seed: int) -> np.ndarray:
    """70 % typical poses (plausibility 0.8) and 30 % broader ones (0.5)."""
    n_typ = int(0.7 * n)
    typical = sample_body_poses(n_typ, seed, plausibility=0.8)
    broad = sample_body_poses(n - n_typ, seed + 1, plausibility=0.5)
    return np.concatenate([typical, broad]).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "jsmplx" / "data" / "vposer_demo.npz"))
    ap.add_argument("--poses", type=int, default=40_000)
    ap.add_argument("--epochs-per-lr", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    data = make_data(args.poses, args.seed)
    config = vposer.TrainConfig(
        version=2, epochs_per_lr=args.epochs_per_lr, batch_size=args.batch_size, seed=args.seed
    )
    t0 = time.perf_counter()
    result = vposer.train(data, config, progress=False, log=print)
    seconds = time.perf_counter() - t0
    vposer.save(
        args.out,
        result.params,
        description="jsmplx demonstration VPoser v2 trained on synthetic poses (not AMASS)",
        generator="jsmplx._posegen.sample_body_poses (70% plausibility 0.8, 30% 0.5)",
        poses=args.poses,
        epochs_per_lr=args.epochs_per_lr,
        batch_size=args.batch_size,
        seed=args.seed,
        best_epoch=result.best_epoch,
        best_val_loss=result.best_val_loss,
        train_seconds=seconds,
    )
    last = result.history[-1]
    print(
        f"wrote {args.out}: best val {result.best_val_loss:.4f} (epoch {result.best_epoch}), "
        f"last val rec {last['val_rec']:.4f} kl {last['val_kl']:.4f}, {seconds:.0f} s"
    )


if __name__ == "__main__":
    main()
