"""``jsmplx vposer train``: train a VPoser prior on AMASS-style ``.npz`` files.

The main CLI wires it with ``add_train_parser(vposer_subparsers)``; the parser's ``func``
default is :func:`run_train`.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

__all__ = ["add_train_parser", "run_train"]


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` sub-command to ``subparsers`` (of the ``vposer`` command)."""
    p = subparsers.add_parser(
        "train",
        help="train a VPoser prior on AMASS-style .npz files",
        description=(
            "Train VPoser (SMPLify-X supplementary §8) on every *.npz with a 'poses' array "
            "under --data (body joints 1-21 = columns 3:66). Losses KL + reconstruction + "
            "orthogonality + det + weight L2, Adam over the learning rates, 5% validation "
            "split; the best-validation snapshot is written to --out (.npz, loadable with "
            "jsmplx.vposer.load)."
        ),
    )
    p.add_argument(
        "--data", required=True, help="folder of AMASS-style .npz files (searched recursively)"
    )
    p.add_argument("--out", required=True, help="output .npz of the best snapshot")
    p.add_argument(
        "--holdout",
        action="append",
        default=[],
        metavar="PATTERN",
        help="glob of files (relative to --data) held out of training, e.g. 'CMU/*'; repeatable",
    )
    p.add_argument(
        "--version", type=int, choices=(1, 2), default=2, help="architecture (default 2)"
    )
    p.add_argument(
        "--epochs-per-lr", type=int, default=60, help="epochs at each learning rate (default 60)"
    )
    p.add_argument(
        "--lr", type=float, nargs="+", default=[5e-4, 1e-4, 5e-5], help="learning-rate steps"
    )
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--latent-dim", type=int, default=32)
    p.add_argument("--hidden", type=int, default=512)
    p.add_argument("--val-fraction", type=float, default=0.05)
    p.add_argument("--frame-stride", type=int, default=1, help="use every k-th frame")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress bar, one line per epoch")
    p.set_defaults(func=run_train)
    return p


def run_train(args: argparse.Namespace) -> int:
    """Run ``jsmplx vposer train`` from parsed arguments; returns the exit status."""
    from ._train import TrainConfig, evaluate, load_amass_poses, train

    train_poses, held, train_files, held_files = load_amass_poses(
        args.data, holdout=args.holdout, frame_stride=args.frame_stride
    )
    print(
        f"vposer train: {len(train_poses)} frames from {len(train_files)} files"
        + (f"; {len(held)} held-out frames from {len(held_files)} files" if held_files else "")
    )
    config = TrainConfig(
        version=args.version,
        latent_dim=args.latent_dim,
        hidden=args.hidden,
        batch_size=args.batch_size,
        learning_rates=tuple(args.lr),
        epochs_per_lr=args.epochs_per_lr,
        val_fraction=args.val_fraction,
        seed=args.seed,
    )
    t0 = time.perf_counter()
    result = train(
        train_poses,
        config,
        out=args.out,
        progress=not args.no_progress,
        log=print if args.no_progress else None,
    )
    print(
        f"best validation loss {result.best_val_loss:.5f} at epoch {result.best_epoch} "
        f"({time.perf_counter() - t0:.0f} s); snapshot written to {args.out}"
    )
    if len(held):
        terms = evaluate(result.params, held, config)
        print(f"held-out loss {terms['total']:.5f} (reconstruction {terms['rec']:.5f})")
    return 0
