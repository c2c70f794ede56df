"""``jsmplx gender``: label the persons of a data folder; ``jsmplx gender train``: train.

The main CLI wires it with ``add_parser(subparsers)``; the parser's ``func`` default is
:func:`run`. Nothing here imports JAX until a command runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

__all__ = ["add_parser", "run"]

_TRAIN_LAYOUT = """\
training data (--data DIR):
  DIR/male/*.png|jpg|jpeg|bmp|webp     one person crop per file (tight around the person,
  DIR/female/*.png|jpg|jpeg|bmp|webp   e.g. made by jsmplx.gender.extract_crop); files whose
                                       smaller side is under 200 px are skipped (§9.1)
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``gender`` command (and its ``train`` sub-command) to ``subparsers``."""
    p = subparsers.add_parser(
        "gender",
        help="gender classifier: label persons (gender_pd) or train",
        description=(
            "Label every person of DATA/keypoints/*_keypoints.json with gender_pd (male / "
            "female when the classifier's confidence is at least --threshold, else neutral; "
            "neutral too when the person fails the crop criteria of SMPLify-X supplementary "
            "§9.1) and gender_pd_conf, rewriting each file atomically. 'jsmplx fit "
            "--gender-label pd' then fits SMPLX_MALE / SMPLX_FEMALE for those persons."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="run 'jsmplx gender train --help' to train a classifier",
        allow_abbrev=False,
    )
    p.add_argument("--data-folder", "--data_folder", dest="data_folder", metavar="D",
                   help="folder with keypoints/ and images/")  # fmt: skip
    p.add_argument("--weights", default=None, metavar="W",
                   help="classifier weights (.npz of jsmplx gender train, or a fine-tuned "
                   "torchvision-layout .pth, 2-way head; default: the shipped demo)")  # fmt: skip
    p.add_argument("--threshold", type=float, default=0.9,
                   help="confidence for a gendered label (default 0.9)")  # fmt: skip
    p.add_argument("--min-joint-conf", type=float, default=0.3,
                   help="keypoint confidence that counts as detected (default 0.3)")  # fmt: skip
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    sub = p.add_subparsers(dest="gender_command", metavar="SUBCOMMAND")
    t = sub.add_parser(
        "train",
        help="train the classifier on a folder of labelled crops",
        description=(
            "Train the ResNet-18 gender classifier as in SMPLify-X supplementary §9.2: the head "
            "alone 2 epochs at each of 1e-3, 1e-4, 1e-5, 1e-6, then the whole network 2 epochs "
            "at each of 5e-5, 1e-5, 1e-6, 1e-7; Adam; cross-entropy + L2 on the weights."
        ),
        epilog=_TRAIN_LAYOUT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    t.add_argument("--data", required=True, metavar="DIR", help="folder with male/ and female/")
    t.add_argument("--out", required=True, help="output .npz (best held-out snapshot)")
    t.add_argument("--imagenet", default=None, metavar="PTH",
                   help="torchvision resnet18 .pth to start from (read without torch)")  # fmt: skip
    t.add_argument("--width", type=int, default=64,
                   help="stem width of a randomly initialised net (64 = ResNet-18)")  # fmt: skip
    t.add_argument("--scratch-epochs", type=int, default=0,
                   help="epochs of the whole net before §9.2, the learning rate "
                   "cosine-decayed from --scratch-lr (for nets without ImageNet weights; "
                   "default 0)")  # fmt: skip
    t.add_argument("--scratch-lr", type=float, default=1e-3)
    t.add_argument("--epochs-per-lr", type=int, default=2)
    t.add_argument("--head-lrs", type=float, nargs="+", default=[1e-3, 1e-4, 1e-5, 1e-6],
                   help="learning rates of the head-only stage (default: §9.2's)")  # fmt: skip
    t.add_argument("--full-lrs", type=float, nargs="+", default=[5e-5, 1e-5, 1e-6, 1e-7],
                   help="learning rates of the whole-network stage (default: §9.2's)")  # fmt: skip
    t.add_argument("--batch-size", type=int, default=32)
    t.add_argument("--weight-decay", type=float, default=1e-4)
    t.add_argument("--val-fraction", type=float, default=0.1)
    t.add_argument("--input-size", type=int, default=224,
                   help="side the crops are resampled to (default 224, as in §9.2)")  # fmt: skip
    t.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)
    return p


def _train(args: argparse.Namespace) -> int:
    from . import TrainConfig, load_crop_folder, load_imagenet, train

    x, y, skipped = load_crop_folder(args.data, size=args.input_size)
    for s in skipped:
        print(f"skipped {s}", file=sys.stderr)
    print(f"gender train: {len(x)} crops ({int((y == 0).sum())} male, {int((y == 1).sum())} "
          f"female), {len(skipped)} skipped")  # fmt: skip
    init = load_imagenet(args.imagenet) if args.imagenet else None
    config = TrainConfig(
        width=args.width if init is None else init.width, scratch_epochs=args.scratch_epochs,
        scratch_lr=args.scratch_lr, epochs_per_lr=args.epochs_per_lr,
        head_lrs=tuple(args.head_lrs), full_lrs=tuple(args.full_lrs),
        batch_size=args.batch_size, weight_decay=args.weight_decay,
        val_fraction=args.val_fraction, seed=args.seed,
    )  # fmt: skip
    t0 = time.perf_counter()
    res = train(x, y, config, init_params=init, out=args.out, log=print)
    print(f"best held-out loss {res.best_val_loss:.4f}, accuracy {res.best_val_accuracy:.3f} "
          f"({time.perf_counter() - t0:.0f} s); written to {args.out}")  # fmt: skip
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``jsmplx gender [train]`` from parsed arguments; returns the exit status."""
    try:
        if getattr(args, "gender_command", None) == "train":
            return _train(args)
        if not args.data_folder:
            print("jsmplx: gender: --data-folder is required (or use 'gender train')",
                  file=sys.stderr)  # fmt: skip
            return 2
        from . import label_folder, load

        params = load(args.weights) if args.weights else None
        log = None if args.quiet else print
        counts = label_folder(args.data_folder, params, threshold=args.threshold,
                              min_conf=args.min_joint_conf, log=log)  # fmt: skip
        if args.quiet:
            for e in counts["errors"]:
                print(e, file=sys.stderr)
        elif counts["male"] or counts["female"]:
            print("fit with 'jsmplx fit --gender-label pd' to use the gendered models")
        return 0 if counts["files"] else 1
    except (FileNotFoundError, ValueError) as err:
        print(f"jsmplx: gender: {err}", file=sys.stderr)
        return 2
