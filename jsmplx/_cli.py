"""The ``jsmplx`` command line: ``fit``, ``demo``, ``render``, ``evaluate``, ``vposer train``,
``gender [train]``.

Every multi-word flag has the dash spelling and the reference's underscore spelling
(``--data-folder`` / ``--data_folder``); the reference's ``fit_smplx.yaml`` works as
``--config``. Precedence: built-in defaults < ``--config`` file < command-line flags. Exit
codes: 0 when at least one frame is fitted, 1 when none could be, 2 for usage/configuration
errors, 130 after Ctrl-C (completed frames are kept; rerun to resume).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import warnings
from collections.abc import Sequence
from typing import Any

__all__ = ["main", "build_parser"]

_EPILOG_FIT = """\
inputs:
  DATA/keypoints/<stem>_keypoints.json   OpenPose JSON, 0..many people (hands/face optional)
  DATA/keypoints/<stem>.json             or MMPose / plain {"people": [{"keypoints": ...}]}
                                         (COCO-17, COCO-WholeBody-133; see --keypoint-format)
  DATA/images/<stem>.png|.jpg|.jpeg      the image (its size is needed; else --image-size)
outputs (per person P of image I):
  OUT/results/I/P.pkl, .npz   parameters (reference keys + body_pose_aa, full_pose,
                              joints_3d, vertices, focal_length, loss, gender)
  OUT/meshes/I/P.obj, .ply    the mesh (camera coordinates; see --mesh-convention)
  OUT/images/I/P/output.png   overlay at the image's size; side.png the side view
  OUT/images/I/scene.png      all fitted persons of the image in one picture
  OUT/summary.json            frames, persons, failures with reasons, timing
bad inputs are reported one line each and listed in summary.json; the other frames are
fitted. A rerun skips persons whose outputs are complete and whose inputs and settings
are unchanged; it refits the others (summary.json: persons.refit_changed; --overwrite: all).
exit codes: 0 some frame fitted, 1 none could be, 2 usage error, 130 interrupted.
"""


def _str2bool(v: str) -> bool:
    s = v.strip().lower()
    if s in ("1", "true", "yes", "on"):
        return True
    if s in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {v!r}")


def _keypoint_formats() -> list[str]:
    from .keypoints import FORMATS

    return list(FORMATS)


def _add_fit_options(p: argparse.ArgumentParser, *, demo: bool) -> None:
    """Flags shared by ``fit`` and ``demo``."""
    p.add_argument(
        "--sequence",
        action="store_true",
        help="the frames are a video: track persons, fit each track with temporal terms and "
        "one shape, write animations/track_<id>.npz (AMASS SMPL-X layout); demo: a "
        "synthetic video of two walking persons whose paths cross",
    )
    g = p.add_argument_group("model and prior")
    g.add_argument(
        "--model-folder",
        "--model_folder",
        dest="model_folder",
        default=None,
        metavar="M",
        help="folder with SMPLX_{NEUTRAL,MALE,FEMALE}.npz/.pkl (default: "
        "the embedded procedural body)",
    )
    g.add_argument(
        "--gender",
        choices=("neutral", "male", "female"),
        default=None,
        help="body model for every person (default: neutral)",
    )
    g.add_argument(
        "--gender-label",
        "--gender_lbl_type",
        dest="gender_label",
        choices=("none", "gt", "pd"),
        default=None,
        help="use each person's gender_gt / gender_pd from the keypoint files when "
        "present (default: none = always --gender)",
    )
    g.add_argument(
        "--vposer-ckpt",
        "--vposer_ckpt",
        dest="vposer_ckpt",
        default=None,
        metavar="P",
        help="VPoser checkpoint (v1 .pt snapshot folder/file or v2 "
        ".ckpt; default: the demo prior shipped with jsmplx)",
    )
    g = p.add_argument_group("fit settings (override --config)")
    g.add_argument(
        "-c",
        "--config",
        dest="config",
        default=None,
        metavar="fit.yaml",
        help="YAML fit configuration with the reference's keys (its "
        "cfg_files/fit_smplx.yaml works)",
    )
    g.add_argument(
        "--batch-size",
        "--batch_size",
        dest="batch_size",
        type=int,
        default=None,
        metavar="N",
        help="persons per compiled batch (default: 8 on a CPU, 256 on a GPU); the last "
        "batch is padded",
    )
    g.add_argument(
        "--focal-length",
        "--focal_length",
        dest="focal_length",
        type=float,
        default=None,
        metavar="F",
        help="focal length in pixels (default: 5000)",
    )
    g.add_argument(
        "--use-face-contour",
        "--use_face_contour",
        dest="use_face_contour",
        nargs="?",
        const=True,
        type=_str2bool,
        default=None,
        metavar="BOOL",
        help="also fit the 17 face-contour keypoints (135 targets instead of 118)",
    )
    g.add_argument(
        "--no-collision",
        dest="no_collision",
        action="store_true",
        help="switch the interpenetration (collision) term off",
    )
    g.add_argument(
        "--interpenetration",
        dest="interpenetration",
        nargs="?",
        const=True,
        type=_str2bool,
        default=None,
        metavar="BOOL",
        help="the reference's switch for the collision term (true/false)",
    )
    g.add_argument(
        "--maxiters",
        type=int,
        default=None,
        metavar="N",
        help="cap on the L-BFGS iterations of each stage (default: 200; collision stages: 60)",
    )
    g.add_argument(
        "--hypotheses",
        type=int,
        default=None,
        metavar="K",
        help="starting hypotheses per person (orientations, poses); the lowest final loss wins "
        "(default: 8)",
    )
    g.add_argument(
        "--ftol",
        type=float,
        default=None,
        metavar="RTOL",
        help="a stage ends when its relative loss change over 5 iterations is below this "
        "(default: 1e-3; --maxiters caps it)",
    )
    g.add_argument(
        "--num-pca-comps",
        "--num_pca_comps",
        dest="num_pca_comps",
        type=int,
        default=None,
        metavar="N",
        help="hand PCA components (default: 12)",
    )
    g = p.add_argument_group("input and output")
    if not demo:
        g.add_argument(
            "--max-persons",
            "--max_persons",
            dest="max_persons",
            type=int,
            default=None,
            metavar="K",
            help="fit at most the first K people of each frame (default: all)",
        )
        g.add_argument(
            "--image-size",
            "--image_size",
            dest="image_size",
            type=int,
            nargs=2,
            default=None,
            metavar=("W", "H"),
            help="image size for frames whose image is missing or unreadable",
        )
        g.add_argument(
            "--img-folder",
            "--img_folder",
            dest="img_folder",
            default=None,
            help="image sub-folder of the data folder (default: images)",
        )
        g.add_argument(
            "--keyp-folder",
            "--keyp_folder",
            dest="keyp_folder",
            default=None,
            help="keypoint sub-folder of the data folder (default: keypoints)",
        )
        g.add_argument(
            "--keypoint-format",
            "--keypoint_format",
            dest="keypoint_format",
            default=None,
            choices=_keypoint_formats(),
            help="format of the keypoint files (default: detected per file: OpenPose "
            "BODY_25 / COCO-18 JSON, or by the keypoint count of MMPose / plain files)",
        )
    g.add_argument(
        "--overwrite",
        action="store_true",
        help="redo persons whose outputs already exist (default: skip them while their "
        "inputs and settings are unchanged)",
    )
    g.add_argument(
        "--mesh-convention",
        dest="mesh_convention",
        default="camera",
        choices=("camera", "opengl", "reference"),
        help="coordinates of the saved meshes: camera (x right, y down, z forward; "
        "default), opengl (y up, z backward) or reference (smplify-x: body frame "
        "rotated 180 deg about x, no camera translation)",
    )
    g.add_argument(
        "--no-ply", dest="write_ply", action="store_false", help="write only .obj meshes"
    )
    g.add_argument(
        "--no-vertices",
        dest="save_vertices",
        action="store_false",
        help="leave vertices out of the .pkl/.npz files",
    )
    g.add_argument(
        "--no-render", dest="render", action="store_false", help="skip overlays and side views"
    )
    g.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    g.add_argument("--log-batches", action="store_true",
                   help="a message as each batch's fit starts (batch number, persons, gender)")
    g.add_argument("-q", "--quiet", action="store_true", help="no messages (summary.json only)")
    g.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        metavar="N",
        help="split a CPU into N XLA host devices, one person fitted on each at once (default: "
        "the largest power of two <= min(cores, 8); 1: one device; ignored on a GPU and when "
        "XLA_FLAGS already sets xla_force_host_platform_device_count)",
    )
    g.add_argument(
        "--no-compile-cache",
        dest="compile_cache",
        action="store_false",
        help="do not keep compiled programs between runs (default: kept in "
        "$JSMPLX_CACHE/xla or ~/.cache/jsmplx/xla, unless JAX_COMPILATION_CACHE_DIR is set)",
    )
    if not demo:
        _add_process_options(p)


def _add_process_options(p: argparse.ArgumentParser) -> None:
    """Options of a run split over several processes or hosts (each fits its share)."""
    g = p.add_argument_group(
        "several processes or hosts (each fits every N-th frame of the sorted frame names)"
    )
    g.add_argument(
        "--shard",
        default=None,
        metavar="I/N",
        help="fit share I of N (0 <= I < N) without any communication, e.g. in a SLURM array: "
        "--shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT",
    )
    g.add_argument(
        "--distributed",
        action="store_true",
        help="start jax.distributed (coordinator, process count and id detected from the "
        "cluster, e.g. SLURM srun) and fit the share of jax.process_index()",
    )
    g.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="jax.distributed coordinator address (with --num-processes and --process-id)",
    )
    g.add_argument("--num-processes", dest="num_processes", type=int, default=None, metavar="N")
    g.add_argument("--process-id", dest="process_id", type=int, default=None, metavar="I")


def _process_share(args: argparse.Namespace) -> tuple[int, int] | str:
    """``(index, count)`` of this process (starting ``jax.distributed`` when asked), or a
    one-line error."""
    shard = getattr(args, "shard", None)
    coordinator = getattr(args, "coordinator", None)
    if shard is not None:
        try:
            i, n = (int(x) for x in shard.split("/"))
        except ValueError:
            return f"fit: --shard {shard!r}: expected I/N with integers"
        if not 0 <= i < n:
            return f"fit: --shard {shard!r}: need 0 <= I < N"
        return i, n
    if coordinator is None and not getattr(args, "distributed", False):
        return 0, 1
    import jax

    if coordinator is not None:
        if args.num_processes is None or args.process_id is None:
            return "fit: --coordinator needs --num-processes and --process-id"
        jax.distributed.initialize(
            coordinator_address=coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
        )
    else:
        jax.distributed.initialize()
    return jax.process_index(), jax.process_count()


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser. ``argv`` is looked at only to decide whether to import the VPoser
    training sub-parser (it is imported only for ``jsmplx vposer ...``)."""
    parser = argparse.ArgumentParser(
        prog="jsmplx",
        description="Batched SMPLify-X: fit SMPL-X to OpenPose keypoints (JAX).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="run 'jsmplx COMMAND --help' for the options of a command",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "fit",
        help="fit every person of a data folder",
        description="Fit SMPL-X to the OpenPose keypoints of a data folder "
        "(SMPLify-X, in fixed-size batches) and write parameters, meshes, "
        "overlays and summary.json.",
        epilog=_EPILOG_FIT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = p.add_argument_group("folders")
    g.add_argument(
        "--data-folder",
        "--data_folder",
        dest="data_folder",
        default=None,
        metavar="D",
        help="folder with keypoints/ and images/ (required unless the "
        "--config file sets data_folder)",
    )
    g.add_argument(
        "--output-folder",
        "--output_folder",
        dest="output_folder",
        default=None,
        metavar="O",
        help="where results/, meshes/, images/, summary.json go "
        "(default: the config's output_folder, else ./output)",
    )
    _add_fit_options(p, demo=False)

    p = sub.add_parser(
        "demo",
        help="synthetic frames with ground truth: fit, report accuracy",
        description="Make synthetic frames with known ground truth, fit them, "
        "write every output of 'fit' plus report.txt / report.json with "
        "accuracy (PA-MPJPE, v2v) and speed.",
    )
    p.add_argument(
        "--frames", type=int, default=8, metavar="N", help="number of synthetic frames (default: 8)"
    )
    p.add_argument(
        "--output-folder",
        "--output_folder",
        dest="output_folder",
        default="demo_output",
        metavar="O",
        help="output folder; the synthetic data go to O/data (default: demo_output)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the synthetic frames")
    _add_fit_options(p, demo=True)

    p = sub.add_parser(
        "render",
        help="re-render overlays from saved results",
        description="Re-render images/<image>/<person>/output.png and side.png "
        "from the results/ and meshes/ of an earlier fit.",
    )
    p.add_argument(
        "--results",
        "--output-folder",
        "--output_folder",
        dest="results",
        required=True,
        metavar="O",
        help="output folder of an earlier 'jsmplx fit'",
    )
    p.add_argument(
        "--data-folder",
        "--data_folder",
        dest="data_folder",
        default=None,
        metavar="D",
        help="data folder to find the images in, if they moved",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("-q", "--quiet", action="store_true", help="no messages")

    p = sub.add_parser(
        "evaluate",
        help="PA-MPJPE / v2v of results against ground truth",
        description="Compare saved results with ground truth "
        "(<gt>/<image>/<person:03d>.npz holding joints_3d and vertices) after "
        "a similarity Procrustes alignment; writes O/evaluation.json.",
    )
    p.add_argument(
        "--results",
        "--output-folder",
        "--output_folder",
        dest="results",
        required=True,
        metavar="O",
        help="output folder of an earlier 'jsmplx fit'",
    )
    p.add_argument(
        "--ground-truth",
        "--ground_truth",
        dest="ground_truth",
        required=True,
        metavar="G",
        help="folder of ground-truth npz files",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no messages")

    p = sub.add_parser(
        "vposer", help="VPoser tools (train)", description="VPoser body-pose prior tools."
    )
    vsub = p.add_subparsers(dest="vposer_command", metavar="SUBCOMMAND")
    wants_vposer = argv is not None and len(argv) > 0 and argv[0] == "vposer"
    wired = False
    if wants_vposer:
        try:
            from .vposer import _cli as vcli  # noqa: PLC0415 - imported only when needed
        except ImportError:
            vcli = None
        if vcli is not None and hasattr(vcli, "add_train_parser"):
            vcli.add_train_parser(vsub)
            wired = True
    if not wired:
        t = vsub.add_parser(
            "train",
            help="train a VPoser prior on AMASS-style pose files",
            description="Train a VPoser prior (provided by jsmplx.vposer._cli).",
        )
        t.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    from .gender import _cli as gcli  # noqa: PLC0415 - argparse only; no JAX until it runs

    gcli.add_parser(sub)
    return parser


# --------------------------------------------------------------------------------------------
# command handlers
# --------------------------------------------------------------------------------------------


def _err(msg: str) -> None:
    print(f"jsmplx: {msg}", file=sys.stderr)


def _build_config(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """FitConfig and run options from defaults < --config < flags; raises ConfigError."""
    from ._config import FitConfig, load_config

    run: dict[str, Any] = {}
    cfg = FitConfig()
    if args.config:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cfg, run = load_config(args.config)
        for w in caught:
            _err(f"warning: {w.message}")
    if args.batch_size is not None:
        cfg.batch_size = args.batch_size
    elif not args.config:  # neither the command line nor a config file: the backend's default
        from ._backend import default_batch_size

        cfg.batch_size = default_batch_size()
    if args.focal_length is not None:
        cfg.focal_length = args.focal_length
    if args.use_face_contour is not None:
        cfg.use_face_contour = bool(args.use_face_contour)
    if args.interpenetration is not None:
        cfg.interpenetration = bool(args.interpenetration)
    if args.no_collision:
        cfg.interpenetration = False
    if args.maxiters is not None:
        cfg.maxiters = args.maxiters
    if args.num_pca_comps is not None:
        cfg.num_pca_comps = args.num_pca_comps
    if args.hypotheses is not None:
        cfg.hypotheses = args.hypotheses
    if args.ftol is not None:
        cfg.ftol = args.ftol
    return cfg.validate("command line"), run


def _optional_path(cli: str | None, cfg_value: Any, what: str) -> pathlib.Path | None:
    """A CLI path is taken as given (a wrong one is reported by the engine); a config-file
    path that does not exist falls back to the embedded default with a warning (the
    reference's fit_smplx.yaml names folders that rarely exist as written)."""
    if cli:
        return pathlib.Path(cli)
    if cfg_value:
        p = pathlib.Path(str(cfg_value))
        if p.exists():
            return p
        _err(
            f"warning: config {what} {str(cfg_value)!r} does not exist; using the embedded default"
        )
    return None


def _default_engine_factory(options: Any) -> Any:
    """The SMPLify-X engine (:func:`jsmplx._engine.make_engine`), imported when first needed."""
    from ._engine import make_engine

    return make_engine(options)


def _run_options(args: argparse.Namespace, run: dict[str, Any], data: str, out: str) -> Any:
    from ._pipeline import RunOptions

    def pick(name: str, default: Any) -> Any:
        v = getattr(args, name, None)
        if v is not None:
            return v
        v = run.get(name)
        return default if v is None else v

    gender_label = args.gender_label or run.get("gender_lbl_type") or "none"
    max_persons = pick("max_persons", None)
    size = getattr(args, "image_size", None)
    return RunOptions(
        data_folder=pathlib.Path(data),
        output_folder=pathlib.Path(out),
        model_folder=_optional_path(args.model_folder, run.get("model_folder"), "model_folder"),
        vposer_ckpt=_optional_path(args.vposer_ckpt, run.get("vposer_ckpt"), "vposer_ckpt"),
        gender=pick("gender", "neutral"),
        gender_label=str(gender_label),
        image_size=tuple(size) if size else None,
        max_persons=int(max_persons) if max_persons is not None else None,
        overwrite=args.overwrite,
        mesh_convention=args.mesh_convention,
        write_ply=args.write_ply,
        save_vertices=args.save_vertices,
        render=args.render,
        progress=args.progress,
        log_batches=getattr(args, "log_batches", False),
        img_folder=pick("img_folder", "images"),
        keyp_folder=pick("keyp_folder", "keypoints"),
        keypoint_format=pick("keypoint_format", None),
    )


def _cmd_fit(args: argparse.Namespace, engine_factory: Any) -> int:
    from ._config import ConfigError
    from ._pipeline import EXIT_USAGE, run_fit

    share = _process_share(args)  # before anything starts a JAX backend
    if isinstance(share, str):
        _err(share)
        return EXIT_USAGE
    try:
        cfg, run = _build_config(args)
    except ConfigError as err:
        _err(str(err))
        return EXIT_USAGE
    data = args.data_folder or run.get("data_folder")
    if not data:
        _err("fit: --data-folder is required (or data_folder in the --config file)")
        return EXIT_USAGE
    out = args.output_folder or run.get("output_folder") or "output"
    if run.get("gender") not in (None, "neutral", "male", "female"):
        _err(f"{args.config}: gender must be neutral, male or female")
        return EXIT_USAGE
    if args.image_size is not None and min(args.image_size) <= 0:
        _err("fit: --image-size needs two positive integers W H")
        return EXIT_USAGE
    opts = _run_options(args, run, str(data), str(out))
    if opts.keypoint_format is not None and opts.keypoint_format not in _keypoint_formats():
        _err(f"{args.config}: keypoint_format {opts.keypoint_format!r} is not one of "
             f"{', '.join(_keypoint_formats())}")  # fmt: skip
        return EXIT_USAGE
    opts.process_index, opts.process_count = share
    if args.sequence:
        from .sequence._demo import fit_sequence_command

        return fit_sequence_command(opts, cfg, quiet=args.quiet)
    summary = run_fit(opts, cfg, engine_factory, quiet=args.quiet)
    return summary.exit_code


def _cmd_demo(args: argparse.Namespace, engine_factory: Any, demo_writer: Any) -> int:
    import time

    from ._config import ConfigError
    from ._pipeline import EXIT_USAGE, run_evaluate, run_fit
    from ._write import atomic_write_bytes, write_json

    try:
        cfg, run = _build_config(args)
    except ConfigError as err:
        _err(str(err))
        return EXIT_USAGE
    if args.frames < 1:
        _err("demo: --frames must be >= 1")
        return EXIT_USAGE
    if args.sequence:
        from .sequence._demo import demo_sequence_command

        return demo_sequence_command(args, cfg)
    out = pathlib.Path(args.output_folder)
    data = out / "data"
    if args.overwrite or not (data / "keypoints").is_dir():
        if demo_writer is None:
            from ._demo import write_demo_frames as demo_writer
        writer = demo_writer
        t0 = time.perf_counter()
        writer(data, args.frames, seed=args.seed, focal_length=cfg.focal_length)
        if not args.quiet:
            _err(
                f"demo: wrote {args.frames} synthetic frames to {data} "
                f"({time.perf_counter() - t0:.1f} s)"
            )
    opts = _run_options(args, {}, str(data), str(out))
    summary = run_fit(opts, cfg, engine_factory, quiet=args.quiet)
    evaluation = run_evaluate(out, data / "ground_truth", quiet=args.quiet)
    t = summary.timing
    report = {
        "frames": summary.frames_total,
        "persons_fitted": summary.persons_fitted,
        "failures": len(summary.failures),
        "accuracy_mm": evaluation["mean"],
        "timing": {
            k: t.get(k)
            for k in (
                "total_s",
                "fit_s",
                "engine_init_s",
                "render_s",
                "write_s",
                "frames_per_s",
                "persons_per_s",
            )
        },
        "batch_size": cfg.batch_size,
    }
    lines = [
        "jsmplx demo report",
        f"  frames {report['frames']}, persons fitted {report['persons_fitted']}, "
        f"failures {report['failures']}",
    ]
    for k, v in evaluation["mean"].items():
        lines.append(f"  {k:18s} {v:8.1f}")
    lines.append(
        f"  total {t.get('total_s', 0):.1f} s (engine init {t.get('engine_init_s', 0):.1f}"
        f" s, fit {t.get('fit_s', 0):.1f} s, render {t.get('render_s', 0):.1f} s), "
        f"{t.get('frames_per_s', 0):.2f} frames/s, batch size {cfg.batch_size}"
    )
    text = "\n".join(lines) + "\n"
    write_json(out / "report.json", report)
    atomic_write_bytes(out / "report.txt", text.encode("utf-8"))
    if not args.quiet:
        sys.stdout.write(text)
    return summary.exit_code


def _cmd_render(args: argparse.Namespace) -> int:
    from ._pipeline import run_render

    return run_render(
        pathlib.Path(args.results),
        pathlib.Path(args.data_folder) if args.data_folder else None,
        quiet=args.quiet,
        progress=args.progress,
    )


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from ._pipeline import EXIT_NOTHING_FITTED, EXIT_OK, run_evaluate

    if not pathlib.Path(args.ground_truth).is_dir():
        _err(f"{args.ground_truth}: ground-truth folder does not exist")
        return EXIT_NOTHING_FITTED
    rep = run_evaluate(
        pathlib.Path(args.results), pathlib.Path(args.ground_truth), quiet=args.quiet
    )
    if not args.quiet:
        means = ", ".join(f"{k} {v:.1f}" for k, v in rep["mean"].items())
        print(f"evaluated {rep['persons']} persons: {means or 'nothing to compare'}")
    return EXIT_OK if rep["persons"] else EXIT_NOTHING_FITTED


def _cmd_vposer(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.vposer_command != "train":
        _err("vposer: choose a subcommand: train (see 'jsmplx vposer --help')")
        return 2
    try:
        from .vposer import _cli as vcli  # noqa: PLC0415
    except ImportError as err:
        _err(f"vposer train is not available ({err})")
        return 2
    if not hasattr(vcli, "run_train"):
        _err("vposer train is not available (jsmplx.vposer._cli has no run_train)")
        return 2
    return int(vcli.run_train(args) or 0)


def compile_cache_dir() -> pathlib.Path:
    """Where ``jsmplx fit`` and ``jsmplx demo`` keep compiled XLA programs between runs:
    ``$JSMPLX_CACHE/xla``, else ``~/.cache/jsmplx/xla``."""
    root = os.environ.get("JSMPLX_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "jsmplx"
    )
    return pathlib.Path(root) / "xla"


def _enable_compile_cache(args: argparse.Namespace) -> None:
    """Turn on JAX's persistent compilation cache for this process, so a second run with the
    same batch size, options and model sizes skips compilation (tens of seconds on a CPU).
    Left alone when the user disabled it or set ``JAX_COMPILATION_CACHE_DIR`` themselves."""
    if not getattr(args, "compile_cache", False) or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    import jax

    path = compile_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        _err(f"{path}: compile cache disabled ({err.strerror or err})")
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    from ._export import set_cache_dir

    set_cache_dir(path.parent / "export")  # serialised fit programs: no tracing next time
    # keep every program, also the many that compile in well under JAX's default 1 s threshold
    # (a warm run then compiles nothing)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _configure_cpu_devices(args: argparse.Namespace) -> None:
    """Split a CPU into host devices before JAX starts (:func:`jsmplx._backend.cpu_device_count`).

    Only the CPU backend reads ``jax_num_cpu_devices``; on a machine with a GPU the fit runs on
    the GPU's devices as before. Left alone when ``XLA_FLAGS`` sets the count itself, and when
    JAX is already running in this process (``main`` called from Python after JAX work)."""
    want = getattr(args, "cpu_devices", None)
    if want is not None and want < 1:
        raise SystemExit(f"jsmplx: error: --cpu-devices {want}: expected a count >= 1")
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    import jax

    from ._backend import cpu_device_count

    try:
        jax.config.update("jax_num_cpu_devices", cpu_device_count() if want is None else want)
    except RuntimeError:  # backends already initialised: keep the devices this process has
        pass


def run(argv: Sequence[str] | None = None, **kwargs: Any) -> None:
    """The console script and ``python -m jsmplx``: :func:`main`, then the process exits with
    its code. After ``fit`` and ``demo`` it exits without the interpreter's teardown
    (``os._exit``), once their outputs are complete (every file is written atomically before
    :func:`main` returns; pending JAX effects are awaited, ``jax.distributed`` is shut down,
    logs and the standard streams are flushed): freeing JAX's compiled programs and arrays at
    exit took 0.55–0.9 s of a warm 8-frame job on the 2-core CPU. An exception leaves the
    normal way."""
    argv = list(sys.argv[1:] if argv is None else argv)
    code = main(argv, **kwargs)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command in ("fit", "demo"):
        jax = sys.modules.get("jax")
        if jax is not None:
            jax.effects_barrier()
            jax.distributed.shutdown()
        import logging

        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        os._exit(code)
    raise SystemExit(code)


def main(
    argv: Sequence[str] | None = None,
    *,
    engine_factory: Any = None,
    demo_writer: Any = None,
) -> int:
    """Entry point of the ``jsmplx`` console script and ``python -m jsmplx``; returns the exit
    code (see the module docstring).

    ``engine_factory`` (a :data:`jsmplx.EngineFactory`: ``EngineOptions -> FitEngine``) replaces
    the SMPLify-X engine of ``fit`` / ``demo``, and ``demo_writer`` (a
    :class:`jsmplx.DemoDataWriter`) the synthetic frames of ``demo``: Python objects passed in
    the same process (tests pass a fake engine this way), never names to import."""
    engine_factory = engine_factory or _default_engine_factory
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command in ("fit", "demo"):
        _configure_cpu_devices(args)
        _enable_compile_cache(args)
    if args.command == "fit":
        return _cmd_fit(args, engine_factory)
    if args.command == "demo":
        return _cmd_demo(args, engine_factory, demo_writer)
    if args.command == "render":
        return _cmd_render(args)
    if args.command == "evaluate":
        return _cmd_evaluate(args)
    if args.command == "vposer":
        return _cmd_vposer(args, parser)
    if args.command == "gender":
        return int(args.func(args))
    parser.error(f"unknown command {args.command}")
    return 2
