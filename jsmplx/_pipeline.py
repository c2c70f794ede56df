"""The run driver: data folder → batches → fitting engine → rendered, written outputs.

The pipeline owns everything around the optimisation: scanning and validating the inputs
(:mod:`jsmplx._data`), fixed-size batching, the progress bar, rendering
(:mod:`jsmplx._render`), atomic writing and resume (:mod:`jsmplx._write`), ``summary.json``,
failure records, interrupts and exit codes. The optimisation itself sits behind the narrow
:class:`FitEngine` protocol: ``engine.fit_batch(batch) -> [PersonResult, ...]``.

Robustness contract: bad input never raises out of :func:`run_fit`; it becomes a
:class:`~jsmplx._data.Failure` (printed as one line naming the file, listed in
``summary.json``) and the other persons are fitted and written. An engine that raises on a
batch fails only that batch's persons; a factory that raises (corrupt model or checkpoint) fails
only the persons of that gender. Ctrl-C finishes the person being written, writes the summary
and returns 130.
"""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._config import FitConfig
from ._data import (
    Batch,
    Failure,
    PersonRow,
    ScanResult,
    make_batches,
    process_share,
    scan_data_folder,
    summary_name,
)
from ._openpose_io import num_targets
from ._resume import REFIT_REASONS, Fingerprints, engine_id, stale_reasons
from ._write import (
    MESH_CONVENTIONS,
    mesh_vertices,
    person_paths,
    read_done_marker,
    write_json,
    write_person_result,
    write_png,
)

__all__ = [
    "PersonResult",
    "FitEngine",
    "EngineOptions",
    "EngineFactory",
    "DemoDataWriter",
    "RunOptions",
    "RunSummary",
    "result_to_dict",
    "run_fit",
    "run_render",
    "write_scene",
    "scene_path",
    "run_evaluate",
    "procrustes_align",
    "EXIT_OK",
    "EXIT_NOTHING_FITTED",
    "EXIT_USAGE",
    "EXIT_INTERRUPTED",
]

EXIT_OK = 0
"""At least one frame is fitted (in this run or an earlier one that this run resumed)."""
EXIT_NOTHING_FITTED = 1
"""No frame could be fitted."""
EXIT_USAGE = 2
"""Bad command line or configuration."""
EXIT_INTERRUPTED = 130
"""Interrupted (Ctrl-C); completed persons are intact."""

# --------------------------------------------------------------------------------------------
# The engine interface
# --------------------------------------------------------------------------------------------


@dataclass
class PersonResult:
    """The fit of one person, as returned by :meth:`FitEngine.fit_batch` (numpy or jax arrays).

    Parameters (the reference's output keys, REFERENCE.md §8; shapes without batch axis):

    * ``camera_rotation`` ``(3, 3)``, ``camera_translation`` ``(3,)``: the camera extrinsics;
      a body-model point ``v`` is at ``R·v + t`` in the camera frame (x right, y down, z
      forward; pixel ``u = f·X/Z + cx``, ``v = f·Y/Z + cy``).
    * ``betas`` ``(num_betas,)``, ``expression`` ``(num_expression,)``.
    * ``global_orient``, ``jaw_pose``, ``leye_pose``, ``reye_pose`` ``(3,)`` axis-angle.
    * ``left_hand_pose``, ``right_hand_pose``: ``(num_pca_comps,)`` PCA coefficients (``(45,)``
      axis-angle without PCA), as the reference stores them.
    * ``body_pose`` ``(32,)``: the VPoser latent (what the reference stores under this key);
      ``body_pose_aa`` ``(63,)`` its decoded axis-angle body pose (joints 1–21).
    * ``full_pose`` ``(165,)``: global, body, jaw, eyes, hands (axis-angle, hand mean added as
      the forward pass uses it).

    Geometry (body-model frame, i.e. before the camera transform, metres):

    * ``vertices`` ``(V, 3)``, ``faces`` ``(F, 3)`` int, ``joints_3d`` ``(J, 3)`` (the model's
      output joints, 127 or 144).
    * ``joints_2d`` ``(K, 2)`` or ``None``: the fitted joints projected to pixels, in the
      target order of the batch's keypoints (K = 118/135), drawn on the overlay.

    Camera intrinsics and bookkeeping:

    * ``focal_length`` (px, fx = fy), ``camera_center`` ``(2,)`` px or ``None`` (image centre).
    * ``loss``: final loss of each stage (floats, first to last).
    * ``gender``: the body model used.
    * ``failed`` / ``reason``: a fit that ran but must not be written (e.g. non-finite loss);
      it becomes a ``fit`` failure with that reason. The pipeline also rejects non-finite
      vertices or camera by itself.
    * ``extras``: engine-specific named arrays/values added to the result files as they are
      (e.g. ``{"orientation_flipped": True}``).
    """

    camera_rotation: Any
    camera_translation: Any
    betas: Any
    global_orient: Any
    body_pose: Any
    left_hand_pose: Any
    right_hand_pose: Any
    jaw_pose: Any
    leye_pose: Any
    reye_pose: Any
    expression: Any
    body_pose_aa: Any
    full_pose: Any
    joints_3d: Any
    vertices: Any
    faces: Any
    focal_length: float
    loss: Sequence[float] = ()
    gender: str = "neutral"
    joints_2d: Any = None
    camera_center: Any = None
    failed: bool = False
    reason: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class FitEngine(Protocol):
    """What the pipeline needs from a fitter: one method.

    ``fit_batch(batch)`` fits every slot of a :class:`~jsmplx._data.Batch` (fixed
    ``batch.batch_size`` slots, all of ``batch.gender``; slots ``>= batch.n_valid`` are padding
    that repeats a real slot) and returns one :class:`PersonResult` per **real** slot, in slot
    order (``len == batch.n_valid``; returning all ``batch_size`` results is accepted too, the
    padded ones are dropped).

    The inputs are ``batch.keypoints`` ``(B, K, 3)`` float32 SMPLify-X targets (x, y px,
    confidence; K = 118, or 135 with the face contour — order in
    :func:`jsmplx._openpose_io.smplifyx_targets`), ``batch.image_size`` ``(B, 2)`` int ``(W,
    H)`` and ``batch.valid`` ``(B,)``; ``batch.rows[i]`` gives file names for messages.

    Errors: raising any ``Exception`` fails the persons of this batch (message = the
    exception's text, so name the cause); the run goes on. A result with ``failed=True`` fails
    one person. ``KeyboardInterrupt`` is left to propagate (the pipeline handles it).
    Shapes being fixed, an engine can compile once for ``(B, K)`` and reuse the program.
    """

    def fit_batch(self, batch: Batch) -> Sequence[PersonResult]:
        """Fit one batch; see the class docstring."""
        ...


@dataclass(frozen=True)
class EngineOptions:
    """Everything an :data:`EngineFactory` receives to build an engine for one gender.

    ``model_folder`` / ``vposer_ckpt`` ``None`` mean the embedded procedural body and the demo
    VPoser. ``num_targets`` is K (118 or 135) and ``batch_size`` is B of every batch the engine
    will see; ``config`` carries the schedule (``config.use_face_contour`` agrees with K).
    """

    config: FitConfig
    gender: str
    model_folder: pathlib.Path | None
    vposer_ckpt: pathlib.Path | None
    num_targets: int
    batch_size: int


EngineFactory = Callable[[EngineOptions], FitEngine]
"""Builds an engine for one gender. Called lazily, once per gender present in the data. Raise
an exception with a one-line message naming the file for a missing / corrupt model or
checkpoint (``"models/SMPLX_MALE.npz: shapedirs has shape (10, 3), expected (V, 3, n)"``);
that gender's persons fail, the others are still fitted."""


class DemoDataWriter(Protocol):
    """Writes synthetic frames with ground truth for ``jsmplx demo``.

    Called as ``writer(data_folder, n_frames, seed=..., focal_length=...)``; it must create
    ``data_folder/images/<stem>.png``, ``data_folder/keypoints/<stem>_keypoints.json`` (OpenPose
    layout) and ``data_folder/ground_truth/<stem>/<person:03d>.npz`` holding ``joints_3d``
    ``(J, 3)`` and ``vertices`` ``(V, 3)`` of the true body (any frame: evaluation aligns by
    a similarity Procrustes).
    """

    def __call__(
        self, data_folder: pathlib.Path, n_frames: int, *, seed: int, focal_length: float
    ) -> None:
        """Write the frames; see the class docstring."""
        ...


# --------------------------------------------------------------------------------------------
# Options, summary
# --------------------------------------------------------------------------------------------


@dataclass
class RunOptions:
    """Options of one ``jsmplx fit`` run besides the :class:`FitConfig`.

    ``image_size`` is the ``(W, H)`` fallback for frames without a readable image;
    ``mesh_convention`` one of :data:`jsmplx._write.MESH_CONVENTIONS`; ``save_vertices`` keeps
    the vertices in the result files; ``render`` writes overlays, side views and the scene
    picture of each image; ``keypoint_format`` forces a format of
    :data:`jsmplx.keypoints.FORMATS` (``None``: detected per file).
    """

    data_folder: pathlib.Path
    output_folder: pathlib.Path
    model_folder: pathlib.Path | None = None
    vposer_ckpt: pathlib.Path | None = None
    gender: str = "neutral"
    gender_label: str = "none"
    image_size: tuple[int, int] | None = None
    max_persons: int | None = None
    overwrite: bool = False
    mesh_convention: str = "camera"
    write_ply: bool = True
    save_vertices: bool = True
    render: bool = True
    progress: bool = True
    log_batches: bool = False  # a message as each batch's fit starts (not part of any digest)
    img_folder: str = "images"
    keyp_folder: str = "keypoints"
    keypoint_format: str | None = None
    process_index: int = 0  # this process fits share process_index of process_count
    process_count: int = 1  # (jsmplx._data.process_share); >1 writes summary.I-of-N.json


@dataclass
class RunSummary:
    """Outcome of :func:`run_fit`; :meth:`to_json` is what goes to ``summary.json``.

    ``timing`` holds seconds per phase: ``scan_s``, ``engine_init_s`` and ``fit_s`` on the
    fitting thread, ``render_s`` and ``write_s`` on the writer thread, which overlap with the
    fits of later batches; ``total_s`` is the wall time of the run."""

    status: str = "running"
    exit_code: int = EXIT_OK
    frames_total: int = 0
    frames_fitted: int = 0
    frames_skipped_existing: int = 0
    frames_failed: int = 0
    persons_total: int = 0
    persons_fitted: int = 0
    persons_skipped_existing: int = 0
    persons_failed: int = 0
    persons_refit_changed: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(REFIT_REASONS, 0)
    )
    failures: list[Failure] = field(default_factory=list)
    skipped: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    timing: dict[str, float] = field(default_factory=dict)
    fitted: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable dict (the content of ``summary.json``)."""
        return {
            "status": self.status,
            "exit_code": self.exit_code,
            "frames": {
                "total": self.frames_total,
                "fitted": self.frames_fitted,
                "skipped_existing": self.frames_skipped_existing,
                "failed": self.frames_failed,
            },
            "persons": {
                "total": self.persons_total,
                "fitted": self.persons_fitted,
                "skipped_existing": self.persons_skipped_existing,
                "failed": self.persons_failed,
                "refit_changed": self.persons_refit_changed,
            },
            "failures": [f.to_json() for f in self.failures],
            "skipped": self.skipped,
            "warnings": self.warnings,
            "timing": self.timing,
            "fitted": self.fitted,
            **self.extra,
        }


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _devices() -> dict[str, Any]:
    """The platform and local devices the fit programs run on (``summary.json``: a CPU is
    split into host devices by the command line, :func:`jsmplx._backend.cpu_device_count`)."""
    import jax

    return {"platform": jax.default_backend(), "local_devices": jax.local_device_count()}


class _Log:
    """One-line messages to stderr that do not break the progress bar."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet

    def __call__(self, msg: str) -> None:
        if self.quiet:
            return
        try:
            from tqdm import tqdm

            tqdm.write(f"jsmplx: {msg}", file=sys.stderr)
        except Exception:  # pragma: no cover - tqdm missing or broken stream
            print(f"jsmplx: {msg}", file=sys.stderr)


@contextlib.contextmanager
def _defer_interrupt() -> Iterator[None]:
    """Hold SIGINT during the block (main thread only) and re-raise it after, so the person
    being written is finished before the run stops."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hit: list[bool] = []
    try:
        old = signal.signal(signal.SIGINT, lambda *_: hit.append(True))
    except (ValueError, OSError):  # pragma: no cover - no signal support here
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if hit:
        raise KeyboardInterrupt


def _one_line(err: BaseException, limit: int = 300, with_type: bool = True) -> str:
    """``"Type: first line of the message"``, at most ``limit`` characters (JAX and numpy
    errors span many lines; messages and summary entries are one line)."""
    text = next((ln.strip() for ln in str(err).splitlines() if ln.strip()), "")
    if with_type or not text:
        text = f"{type(err).__name__}: {text}" if text else type(err).__name__
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _np(x: Any, dtype: Any = np.float32) -> np.ndarray:
    return np.asarray(x, dtype=dtype)


def result_to_dict(
    result: PersonResult, row: PersonRow, options: RunOptions | None = None
) -> dict[str, Any]:
    """The content of ``<person>.pkl`` / ``.npz``: plain numpy arrays, floats and strings.

    The reference's keys keep its shapes, with a leading batch axis of 1 (``betas`` ``(1,
    10)``, ``camera_rotation`` ``(1, 3, 3)``, ``body_pose`` ``(1, 32)`` latent …), so scripts
    written for its pkl files work unchanged; ``body_pose_aa`` ``(1, 63)`` and ``full_pose``
    ``(1, 165)`` follow the same rule. Geometry has no batch axis: ``joints_3d`` ``(J, 3)``
    and ``vertices`` ``(V, 3)`` in the body-model frame, ``joints_3d_camera`` in the camera
    frame, ``joints_2d`` ``(K, 2)`` projected, ``keypoints_2d`` ``(K, 3)`` the targets.
    """
    save_vertices = True if options is None else options.save_vertices
    conv = "camera" if options is None else options.mesh_convention
    rot = _np(result.camera_rotation).reshape(3, 3)
    t = _np(result.camera_translation).reshape(3)
    d: dict[str, Any] = {
        "camera_rotation": rot[None],
        "camera_translation": t[None],
    }
    for key in (
        "betas",
        "global_orient",
        "left_hand_pose",
        "right_hand_pose",
        "jaw_pose",
        "leye_pose",
        "reye_pose",
        "expression",
        "body_pose",
        "body_pose_aa",
        "full_pose",
    ):
        d[key] = _np(getattr(result, key)).reshape(1, -1)
    joints = _np(result.joints_3d).reshape(-1, 3)
    d["joints_3d"] = joints
    d["joints_3d_camera"] = (joints @ rot.T + t).astype(np.float32)
    if save_vertices:
        d["vertices"] = _np(result.vertices).reshape(-1, 3)
    if result.joints_2d is not None:
        d["joints_2d"] = _np(result.joints_2d).reshape(-1, 2)
    d["keypoints_2d"] = _np(row.keypoints)
    w, h = row.image_size
    center = (
        np.asarray([w / 2.0, h / 2.0])
        if result.camera_center is None
        else np.asarray(result.camera_center, np.float64).reshape(2)
    )
    d["focal_length"] = float(np.asarray(result.focal_length).reshape(-1)[0])
    d["camera_center"] = center.astype(np.float32)
    d["image_size"] = np.asarray([w, h], np.int32)
    d["loss"] = [float(x) for x in result.loss]
    d["final_loss"] = float(result.loss[-1]) if len(result.loss) else float("nan")
    d["gender"] = str(result.gender)
    d["image"] = row.frame
    d["person"] = int(row.person)
    d["keypoints_path"] = str(row.keypoint_path)
    pid = getattr(row.raw, "person_id", None)  # the detector's track id; -1: none
    d["person_id"] = -1 if pid is None else int(pid)
    d["keypoint_format"] = str(getattr(row.raw, "keypoint_format", "openpose25"))
    d["image_path"] = "" if row.image_path is None else str(row.image_path)
    d["mesh_convention"] = conv
    for k, v in result.extras.items():
        if k not in d:
            d[k] = v
    return d


def _fit_summary(result: PersonResult, summary: RunSummary) -> dict[str, Any]:
    """The search and stop record of one person for ``summary.json`` (from the engine's
    extras, where present): the winning hypothesis, every hypothesis's final loss (None where
    pruned), the stages that stopped on their cap and whether a collision detection overflowed
    one of its fixed buffers (its pairs beyond the buffer were not penalised); counts persons
    with a capped stage in ``summary["fit"]["persons_with_capped_stages"]`` and, where the
    engine reports it, those with an overflow in ``["persons_with_collision_overflow"]``."""
    ex, out = result.extras, {}
    record = lambda: summary.extra.setdefault("fit", {"persons_with_capped_stages": 0})  # noqa: E731
    if "hypothesis" in ex:
        out["hypothesis"] = int(ex["hypothesis"])
        out["hypothesis_name"] = str(ex.get("hypothesis_name", ""))
        losses = np.asarray(ex.get("hypothesis_losses", []), np.float64).reshape(-1)
        out["hypothesis_losses"] = [float(x) if np.isfinite(x) else None for x in losses]
    if "stage_capped" in ex:
        capped = np.asarray(ex["stage_capped"], bool).reshape(-1)
        out["stages_capped"] = [int(i) for i in np.flatnonzero(capped)]
        record()["persons_with_capped_stages"] += int(capped.any())
    if "collision_overflow" in ex:
        over = bool(np.any(ex["collision_overflow"]))
        out["collision_overflow"] = over
        fit = record()
        fit["persons_with_collision_overflow"] = (
            fit.get("persons_with_collision_overflow", 0) + int(over)
        )
    return out


def _check_result(result: Any) -> str | None:
    """A reason why ``result`` must not be written, or ``None``."""
    if not isinstance(result, PersonResult):
        return f"engine returned a {type(result).__name__}, expected PersonResult"
    if result.failed:
        return result.reason or "fit failed"
    try:
        v = np.asarray(result.vertices, np.float64)
        f = np.asarray(result.faces)
        cam = np.concatenate(
            [
                np.asarray(result.camera_rotation, np.float64).reshape(-1),
                np.asarray(result.camera_translation, np.float64).reshape(-1),
            ]
        )
    except Exception as err:  # noqa: BLE001 - anything unconvertible is a bad result
        return f"result arrays are unusable ({_one_line(err)})"
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        return f"vertices {v.shape} / faces {f.shape} are not (V, 3) / (F, 3)"
    if not np.isfinite(v).all():
        return "non-finite vertices"
    if not np.isfinite(cam).all() or cam.size != 12:
        return "non-finite or malformed camera"
    loss = np.asarray(list(result.loss), np.float64)
    if loss.size and not np.isfinite(loss[-1]):
        return "non-finite final loss"
    return None


class _ImageCache:
    """The last loaded image (persons of one frame are consecutive)."""

    def __init__(self) -> None:
        self.key: pathlib.Path | None = None
        self.image: np.ndarray | None = None

    def get(self, path: pathlib.Path) -> np.ndarray:
        if self.key != path or self.image is None:
            from ._render import load_image

            self.image = load_image(path)
            self.key = path
        return self.image


def _render_person(
    vertices_cam: np.ndarray,
    faces: np.ndarray,
    focal: float,
    center: np.ndarray,
    size: tuple[int, int],
    image: np.ndarray | None,
    keypoints: np.ndarray | None,
    fitted_2d: np.ndarray | None,
    gender: str = "neutral",
) -> tuple[np.ndarray, np.ndarray, Any]:
    """The overlay and side view of one person, and the overlay's rasterisation cropped to the
    person (:func:`jsmplx._render.crop_raster`), which the frame's scene picture reuses."""
    from ._render import (
        GENDER_COLORS,
        MESH_COLOR,
        crop_raster,
        rasterize,
        render_overlay,
        render_side_view,
    )

    color = GENDER_COLORS.get(str(gender).lower(), MESH_COLOR)

    if image is not None and (image.shape[1], image.shape[0]) != tuple(size):
        image = None  # the image changed size since the scan; keep the fit's frame
    ras = rasterize(vertices_cam, faces, focal, center, size)
    overlay = render_overlay(image, vertices_cam, faces, focal, center, size=size,
                             keypoints=keypoints, fitted_2d=fitted_2d, color=color,
                             raster=ras)  # fmt: skip
    crop = crop_raster(ras)
    side = render_side_view(vertices_cam, faces, focal, center, size, color=color)
    return overlay, side, crop


@dataclass(frozen=True)
class _ScenePart:
    """What a frame's scene picture reuses of a person rendered by this run: its faces (the
    mesh file need not be parsed), and the camera-frame vertices, camera ``(focal, centre,
    (W, H))`` and cropped rasterisation of its overlay (used when the saved results give the
    same vertices and camera, so the scene is the same as one drawn from files)."""

    faces: np.ndarray
    vertices: np.ndarray | None = None
    camera: tuple[float, np.ndarray, tuple[int, int]] | None = None
    crop: Any = None


# --------------------------------------------------------------------------------------------
# fit
# --------------------------------------------------------------------------------------------


class _Writer:
    """One worker thread that runs tasks (the rendering, writing and bookkeeping of fitted
    batches) in the order they are submitted, while the caller fits the next batch.

    :meth:`submit` waits while ``depth`` tasks are queued, so at most ``depth`` fitted batches
    wait in memory. :meth:`close` waits until every task has run and re-raises the first
    error a task raised (tasks catch their own per-person errors; this is for bugs). Setting
    ``stopping`` makes the tasks stop after the person they are writing, and the remaining
    tasks are dropped. The thread is a daemon: it never holds up the exit. Waits are timed, so
    a Ctrl-C reaches the caller at once."""

    def __init__(self, depth: int = 1) -> None:
        self._queue: queue.Queue[Callable[[], None] | None] = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._closed = False
        self.stopping = False
        self._thread = threading.Thread(target=self._loop, name="jsmplx-write", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            task = self._queue.get()
            if task is None:
                return
            if self.stopping or self._error is not None:
                continue
            try:
                task()
            except BaseException as err:  # noqa: BLE001 - re-raised by close()
                self._error = err

    def _put(self, item: Callable[[], None] | None) -> None:
        while self._thread.is_alive():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def submit(self, task: Callable[[], None]) -> None:
        """Queue ``task``; waits while the queue is full."""
        if self._error is not None:
            raise self._error
        self._put(task)

    def close(self, drain: bool = True) -> None:
        """Run the queued tasks (``drain=False``: drop those not yet started), end the thread
        and re-raise a task's error."""
        if not drain:
            self.stopping = True
        if not self._closed:
            self._put(None)
            self._closed = True
        while self._thread.is_alive():
            self._thread.join(timeout=0.1)
        if self._error is not None:
            err, self._error = self._error, None
            raise err


def run_fit(
    options: RunOptions,
    config: FitConfig,
    engine_factory: EngineFactory,
    *,
    quiet: bool = False,
) -> RunSummary:
    """Fit every person of ``options.data_folder`` and write all outputs; never raises for
    bad input (see the module docstring). ``summary.json`` is written at the end, also after
    an interrupt. The exit code to return is ``summary.exit_code``.
    """
    log = _Log(quiet)
    t_start = time.perf_counter()
    out = pathlib.Path(options.output_folder)
    summary = RunSummary()
    timing = {"scan_s": 0.0, "engine_init_s": 0.0, "fit_s": 0.0, "render_s": 0.0, "write_s": 0.0}
    summary.timing = timing
    summary.extra = {
        "data_folder": str(options.data_folder),
        "output_folder": str(out),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "config": config.to_dict(),
        "options": {
            k: (str(v) if isinstance(v, pathlib.Path) else v)
            for k, v in dataclasses.asdict(options).items()
        },
    }
    if options.mesh_convention not in MESH_CONVENTIONS:
        raise ValueError(f"unknown mesh convention {options.mesh_convention!r}")
    frame_failed: set[str] = set()
    frame_fitted: set[str] = set()
    progress = None
    phase = "scan"  # where a Ctrl-C landed: scan, engine_init, fit, write (summary.json)
    try:
        t0 = time.perf_counter()
        scan: ScanResult = scan_data_folder(
            options.data_folder,
            image_size_fallback=options.image_size,
            use_face_contour=config.use_face_contour,
            gender=options.gender,
            gender_label=options.gender_label,
            max_persons=options.max_persons,
            img_folder=options.img_folder,
            keyp_folder=options.keyp_folder,
            keypoint_format=options.keypoint_format,
        )
        scan = process_share(scan, options.process_index, options.process_count)
        timing["scan_s"] = time.perf_counter() - t0
        summary.extra["keypoint_formats"] = dict(scan.formats)
        summary.extra["keypoint_repairs"] = dict(scan.repairs)
        summary.frames_total = len(scan.frames)
        summary.skipped = list(scan.skipped)
        summary.warnings = list(scan.warnings)
        for w in scan.warnings:
            log(f"warning: {w}")

        def fail(f: Failure) -> None:
            summary.failures.append(f)
            if f.frame is not None:
                frame_failed.add(f.frame)
            log(f.message())

        for f in scan.failures:
            fail(f)
        todo: list[PersonRow] = []
        done_before: set[tuple[str, int]] = set()
        prints = Fingerprints(config, options, engine_id(engine_factory))
        fingerprint = {(r.frame, r.person): prints.of(r) for r in scan.rows}
        refit: list[dict[str, Any]] = []
        for r in scan.rows:
            marker = None if options.overwrite else read_done_marker(out, r.frame, r.person)
            why = [] if marker is None else stale_reasons(marker, fingerprint[r.frame, r.person])
            if marker is not None and not why:
                done_before.add((r.frame, r.person))
                continue
            todo.append(r)
            if why:  # complete outputs of other inputs or settings: refit, say why
                refit.append({"frame": r.frame, "person": r.person, "reasons": why})
                for k in why:
                    summary.persons_refit_changed[k] += 1
        summary.extra["refit"] = refit
        summary.persons_total = len(scan.rows) + sum(
            1 for f in scan.failures if f.person is not None
        )
        summary.persons_skipped_existing = len(done_before)
        frames_with_rows = {r.frame for r in scan.rows}
        frames_todo = sorted({r.frame for r in todo})
        summary.frames_skipped_existing = len(frames_with_rows - set(frames_todo))
        if done_before:
            log(f"resuming: {len(done_before)} persons already done (--overwrite to redo)")
        if refit:
            why_text = ", ".join(f"{k} {n}" for k, n in summary.persons_refit_changed.items() if n)
            log(f"refitting {len(refit)} done persons: changed {why_text}")
        left = {fr: 0 for fr in frames_todo}
        for r in todo:
            left[r.frame] += 1
        out.mkdir(parents=True, exist_ok=True)
        batches = make_batches(todo, config.batch_size)
        summary.extra["batches"] = {"count": len(batches), "batch_size": config.batch_size}

        from tqdm import tqdm

        progress = tqdm(
            total=len(frames_todo),
            unit="frame",
            desc="jsmplx fit",
            disable=not options.progress or quiet,
            file=sys.stderr,
            dynamic_ncols=True,
            smoothing=0.1,
        )
        engines: dict[str, FitEngine] = {}
        dead: dict[str, str] = {}
        images = _ImageCache()
        k = num_targets(config.use_face_contour)
        # what the scene reuses of the persons written by this run, per frame, until it is drawn
        scene_parts: dict[str, dict[int, _ScenePart]] = {}

        def person_done(row: PersonRow) -> None:
            # a writer task: Ctrl-C reaches the fitting thread, never the middle of a scene
            left[row.frame] -= 1
            if left[row.frame] == 0 and options.render:
                t0 = time.perf_counter()
                _scene_after_frame(out, row, images, log, scene_parts.pop(row.frame, None))
                timing["render_s"] += time.perf_counter() - t0
            if left[row.frame] == 0 and progress is not None:
                progress.update(1)
                fitted = summary.persons_fitted
                el = max(time.perf_counter() - t_start, 1e-9)
                progress.set_postfix(
                    persons=fitted,
                    failed=len(summary.failures),
                    persons_s=f"{fitted / el:.2f}",
                    refresh=False,
                )

        # Writing runs on its own thread (:class:`_Writer`): while the results of batch i are
        # rendered and written there (numpy, zlib and file I/O), this thread fits batch i+1
        # (XLA runs without the GIL). Every bookkeeping step after a fit (failures, counts,
        # progress, scenes) is a task of the writer, so they happen in batch order on one
        # thread; a fitted batch waits at most one batch for the writer.
        writer = _Writer()

        def fail_batch(batch: Batch, reason: str, kind: str, say: bool = True) -> None:
            """Every person of ``batch`` failed (``say``: log each one)."""
            for row in batch.rows:
                path = str(row.keypoint_path)
                f = Failure(path, reason, kind, frame=row.frame, person=row.person)
                if say:
                    fail(f)
                else:
                    summary.failures.append(f)
                    frame_failed.add(row.frame)
                person_done(row)

        def write_batch(batch: Batch, results: list[PersonResult]) -> None:
            for row, res in zip(batch.rows, results[: batch.n_valid], strict=True):
                if writer.stopping:  # a second Ctrl-C: stop after the person being written
                    return
                bad = _check_result(res)
                if bad is not None:
                    fail(
                        Failure(
                            str(row.keypoint_path),
                            f"fit rejected: {bad}",
                            "fit",
                            frame=row.frame,
                            person=row.person,
                        )
                    )
                    person_done(row)
                    continue
                fp = fingerprint[row.frame, row.person]
                if _write_one(options, row, res, out, images, timing, fail, log, fp,
                              scene_parts):  # fmt: skip
                    summary.persons_fitted += 1
                    frame_fitted.add(row.frame)
                    summary.fitted.append(
                        {
                            "frame": row.frame,
                            "person": row.person,
                            "final_loss": float(res.loss[-1]) if len(res.loss) else None,
                            **_fit_summary(res, summary),
                        }
                    )
                person_done(row)

        try:
            for number, batch in enumerate(batches, 1):
                g = batch.gender
                if g not in engines and g not in dead:
                    phase = "engine_init"
                    t0 = time.perf_counter()
                    try:
                        eng = engine_factory(
                            EngineOptions(
                                config=config,
                                gender=g,
                                model_folder=options.model_folder,
                                vposer_ckpt=options.vposer_ckpt,
                                num_targets=k,
                                batch_size=config.batch_size,
                            )
                        )
                        if not callable(getattr(eng, "fit_batch", None)):
                            raise TypeError(
                                f"engine factory returned {type(eng).__name__} without fit_batch"
                            )
                        engines[g] = eng
                        summary.extra.setdefault("devices", _devices())
                    except Exception as err:  # noqa: BLE001 - any model/checkpoint problem
                        dead[g] = _one_line(err, with_type=False)
                        src = str(options.model_folder or "embedded body model")
                        why = f"cannot build the {g} fitting engine: {dead[g]}"
                        bad = Failure(src, why, "model")
                        writer.submit(lambda f=bad: fail(f))
                    timing["engine_init_s"] += time.perf_counter() - t0
                if g in dead:
                    why = f"not fitted: the {g} model could not be loaded"
                    writer.submit(lambda b=batch, r=why: fail_batch(b, r, "model", say=False))
                    continue
                phase = "fit"
                if options.log_batches:
                    log(f"batch {number}: fitting {batch.n_valid} {g} person(s)")
                t0 = time.perf_counter()
                try:
                    results = list(engines[g].fit_batch(batch))
                    if len(results) not in (batch.n_valid, batch.batch_size):
                        raise RuntimeError(
                            f"engine returned {len(results)} results for {batch.n_valid} persons"
                        )
                except Exception as err:  # noqa: BLE001 - an engine bug fails only this batch
                    timing["fit_s"] += time.perf_counter() - t0
                    reason = f"fitting failed: {_one_line(err)}"
                    writer.submit(lambda b=batch, r=reason: fail_batch(b, r, "engine"))
                    continue
                timing["fit_s"] += time.perf_counter() - t0
                phase = "write"  # waiting for the writer to take this batch
                writer.submit(lambda b=batch, r=results: write_batch(b, r))
            phase = "write"
            writer.close()
        except KeyboardInterrupt:
            # Interrupted while fitting: the batches fitted before are still written, as they
            # were when writing ran on this thread. Interrupted while waiting for the writer
            # (or a second time): the person being written is finished, nothing more.
            try:
                if phase != "fit":
                    raise
                log("interrupted: writing the persons fitted so far (Ctrl-C again to stop now)")
                writer.close()
            except KeyboardInterrupt:
                writer.close(drain=False)
            raise
        except BaseException:
            with contextlib.suppress(BaseException):  # the error below is the one to report
                writer.close(drain=False)
            raise
        summary.status = "complete"
    except KeyboardInterrupt:
        summary.status = "interrupted"
        summary.extra["interrupted_in"] = phase
        log("interrupted: completed persons are kept; run again to resume")
    except BaseException as err:
        summary.status = "error"
        summary.extra["error"] = f"{type(err).__name__}: {err}"
        raise
    finally:
        if progress is not None:
            progress.close()
        _finish(summary, options, frame_fitted, frame_failed, t_start, log)
    return summary


def _write_one(
    options: RunOptions,
    row: PersonRow,
    res: PersonResult,
    out: pathlib.Path,
    images: _ImageCache,
    timing: dict[str, float],
    fail: Callable[[Failure], None],
    log: Callable[[str], None],
    fingerprint: dict[str, str] | None = None,
    scene_parts: dict[str, dict[int, _ScenePart]] | None = None,
) -> bool:
    """Render and write one person (its done-marker records ``fingerprint``); any error
    becomes a failure (returns ``False``). What the frame's scene picture can reuse of a
    written person goes into ``scene_parts``."""
    try:
        d = result_to_dict(res, row, options)
        faces = np.asarray(res.faces, np.int64)
        # the saved (float32) vertices, so that the scene, drawn from the saved results, can
        # reuse this overlay's raster
        saved = d["vertices"] if "vertices" in d else _np(res.vertices)
        v_model = np.asarray(saved, np.float64).reshape(-1, 3)
        v_cam = mesh_vertices(v_model, d["camera_rotation"][0], d["camera_translation"][0])
        v_out = (
            v_cam
            if options.mesh_convention == "camera"
            else mesh_vertices(
                v_model,
                d["camera_rotation"][0],
                d["camera_translation"][0],
                options.mesh_convention,
            )
        )
        overlay = side = crop = None
        if options.render:
            t0 = time.perf_counter()
            image = None
            if row.image_path is not None:
                try:
                    image = images.get(row.image_path)
                except Exception as err:  # noqa: BLE001 - unreadable now: grey background
                    log(
                        f"warning: {row.image_path}: cannot load the image for the overlay "
                        f"({_one_line(err)}); grey background"
                    )
            overlay, side, crop = _render_person(
                v_cam,
                faces,
                d["focal_length"],
                d["camera_center"],
                row.image_size,
                image,
                row.keypoints,
                d.get("joints_2d"),
                str(d.get("gender", "neutral")),
            )
            timing["render_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        write_person_result(
            out,
            row.frame,
            row.person,
            d,
            v_out,
            faces,
            overlay,
            side,
            write_ply=options.write_ply,
            fingerprint=fingerprint,
        )
        timing["write_s"] += time.perf_counter() - t0
        if scene_parts is not None and options.render:
            camera = (float(d["focal_length"]), np.asarray(d["camera_center"], np.float64),
                      (int(row.image_size[0]), int(row.image_size[1])))  # fmt: skip
            scene_parts.setdefault(row.frame, {})[row.person] = _ScenePart(
                faces, v_cam, camera, crop
            )
        return True
    except KeyboardInterrupt:
        raise
    except Exception as err:  # noqa: BLE001 - a write/render problem fails one person
        fail(
            Failure(
                str(person_paths(out, row.frame, row.person)["pkl"].parent),
                f"cannot write outputs of person {row.person}: {_one_line(err)}",
                "write",
                frame=row.frame,
                person=row.person,
            )
        )
        return False


def _finish(
    summary: RunSummary,
    options: RunOptions,
    frame_fitted: set[str],
    frame_failed: set[str],
    t_start: float,
    log: Callable[[str], None],
) -> None:
    """Counts, exit code, timing; write ``summary.json`` and print the last line."""
    summary.frames_fitted = len(frame_fitted)
    summary.frames_failed = len(frame_failed - frame_fitted)
    summary.persons_failed = len(
        {(f.frame, f.person) for f in summary.failures if f.person is not None}
    )
    total = time.perf_counter() - t_start
    summary.timing["total_s"] = total
    summary.timing["frames_per_s"] = summary.frames_fitted / total if total > 0 else 0.0
    summary.timing["persons_per_s"] = summary.persons_fitted / total if total > 0 else 0.0
    summary.extra["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    if summary.status == "interrupted":
        summary.exit_code = EXIT_INTERRUPTED
    elif summary.persons_fitted > 0 or summary.persons_skipped_existing > 0:
        summary.exit_code = EXIT_OK
    else:
        summary.exit_code = EXIT_NOTHING_FITTED
    out = pathlib.Path(options.output_folder)
    name = summary_name(options.process_index, options.process_count)
    try:
        write_json(out / name, summary.to_json())
    except Exception as err:  # noqa: BLE001 - a summary problem must not hide the results
        log(f"{out / name}: cannot write the summary ({_one_line(err)})")
    log(
        f"{summary.status}: {summary.persons_fitted} persons in {summary.frames_fitted} frames "
        f"fitted, {summary.persons_skipped_existing} already done, "
        f"{len(summary.failures)} failures; {total:.1f} s "
        f"({summary.timing['frames_per_s']:.2f} frames/s); summary: {out / name}"
    )


# --------------------------------------------------------------------------------------------
# render (re-render overlays from saved results)
# --------------------------------------------------------------------------------------------


def _camera_vertices_from_files(
    npz: dict[str, np.ndarray], obj_path: pathlib.Path, faces: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame vertices and faces of a saved person (vertices from the npz if saved,
    else from the mesh file, whose convention is undone). ``faces``: the person's faces when
    the caller has them (a person fitted in this run); with vertices in the npz the mesh file
    is then not read (parsing it took about 0.1 s a person)."""
    rot = np.asarray(npz["camera_rotation"], np.float64).reshape(3, 3)
    t = np.asarray(npz["camera_translation"], np.float64).reshape(3)
    if faces is not None and "vertices" in npz:
        return mesh_vertices(npz["vertices"], rot, t, "camera"), np.asarray(faces, np.int64)
    import trimesh

    mesh = trimesh.load(obj_path, process=False, force="mesh")
    faces = np.asarray(mesh.faces, np.int64)
    if "vertices" in npz:
        return mesh_vertices(npz["vertices"], rot, t, "camera"), faces
    v = np.asarray(mesh.vertices, np.float64)
    conv = str(npz.get("mesh_convention", "camera"))
    flip = np.diag([1.0, -1.0, -1.0])
    if conv == "opengl":
        return v @ flip, faces
    if conv == "reference":
        return mesh_vertices(v @ flip, rot, t, "camera"), faces
    return v, faces


def scene_path(output_folder: pathlib.Path, image: str) -> pathlib.Path:
    """``<output>/images/<image>/scene.png``: all fitted persons of one image in one picture."""
    return pathlib.Path(output_folder) / "images" / image / "scene.png"


def write_scene(
    output_folder: pathlib.Path,
    image_stem: str,
    image: np.ndarray | None = None,
    faces: Mapping[int, np.ndarray] | None = None,
) -> pathlib.Path | None:
    """Render the scene picture of one image from its saved results and write it atomically.

    Every ``results/<image>/<person>.npz`` with its mesh is read back (so persons fitted by an
    earlier, resumed run are included) and all are drawn into one z-buffer
    (:func:`jsmplx._render.render_scene`) over ``image`` (grey when ``None`` or of another
    size; ``None`` tries the image path saved in the results). ``faces`` maps person numbers
    fitted by this process to their faces, so their mesh files need not be parsed again (the
    vertices still come from the saved results, so the picture is the same as from files).
    Returns the path written, or ``None`` when the image has no saved person.
    """
    parts = None if faces is None else {p: _ScenePart(f) for p, f in faces.items()}
    return _write_scene(output_folder, image_stem, image, parts)


def _write_scene(
    output_folder: pathlib.Path,
    image_stem: str,
    image: np.ndarray | None = None,
    parts: Mapping[int, _ScenePart] | None = None,
) -> pathlib.Path | None:
    """:func:`write_scene`, reusing what this run has of its persons (``parts``): their faces,
    and their overlays' rasterisations where the saved vertices and camera are the ones the
    overlay was drawn with (compared exactly), so the picture is the one drawn from files."""
    from ._render import render_scene

    out = pathlib.Path(output_folder)
    meshes = []
    crops: list[Any] = []
    cam: tuple[float, np.ndarray, tuple[int, int]] | None = None
    saved_image = ""
    for f in sorted((out / "results" / image_stem).glob("*.npz")):
        with np.load(f, allow_pickle=False) as z:
            npz = {k: z[k] for k in z.files}
        obj = person_paths(out, image_stem, int(f.stem))["obj"]
        if not obj.is_file():
            continue
        part = None if parts is None else parts.get(int(f.stem))
        v, fc = _camera_vertices_from_files(npz, obj, None if part is None else part.faces)
        meshes.append((v, fc))
        if cam is None:
            w, h = (int(x) for x in npz["image_size"])
            cam = (float(npz["focal_length"]), np.asarray(npz["camera_center"]), (w, h))
            saved_image = str(npz.get("image_path", ""))
        # an overlay's raster is reused where it was drawn from these vertices with this camera
        crop = None
        if part is not None and part.vertices is not None and part.camera is not None:
            pf, pc, ps = part.camera
            if (np.array_equal(part.vertices, v) and pf == cam[0]
                    and np.array_equal(pc, cam[1]) and tuple(ps) == cam[2]):  # fmt: skip
                crop = part.crop
        crops.append(crop)
    if cam is None:
        return None
    focal, center, size = cam
    if image is None and saved_image:
        from ._render import load_image

        try:
            image = load_image(saved_image)
        except Exception:  # noqa: BLE001 - the image moved or broke: grey background
            image = None
    if image is not None and (image.shape[1], image.shape[0]) != size:
        image = None
    path = scene_path(out, image_stem)
    write_png(path, render_scene(image, meshes, focal, center, size, crops=crops))
    return path


def _scene_after_frame(
    out: pathlib.Path,
    row: PersonRow,
    images: _ImageCache,
    log: Callable[[str], None],
    parts: Mapping[int, _ScenePart] | None = None,
) -> None:
    """The scene picture once the last person of ``row.frame`` is done; a problem is logged."""
    try:
        image = None
        if row.image_path is not None:
            try:
                image = images.get(row.image_path)
            except Exception:  # noqa: BLE001 - reported with the person's overlay already
                image = None
        _write_scene(out, row.frame, image, parts)
    except KeyboardInterrupt:
        raise
    except Exception as err:  # noqa: BLE001 - a scene problem must not stop the run
        log(f"{scene_path(out, row.frame)}: cannot write the scene ({_one_line(err)})")


def run_render(
    output_folder: pathlib.Path,
    data_folder: pathlib.Path | None = None,
    *,
    quiet: bool = False,
    progress: bool = True,
) -> int:
    """Re-render ``images/<image>/<person>/output.png`` and ``side.png`` from saved results,
    and after each image's persons its ``scene.png`` (:func:`write_scene`).

    Reads ``results/<image>/<person>.npz`` (never unpickles) and the mesh from ``meshes/``;
    the background image is the path saved in the results, else
    ``<data_folder>/images/<image>.*``, else grey. Returns an exit code (0 when at least one
    person was rendered).
    """
    from ._data import _find_images
    from ._render import load_image

    log = _Log(quiet)
    out = pathlib.Path(output_folder)
    files = sorted((out / "results").glob("*/*.npz"))
    if not files:
        log(f"{out / 'results'}: no saved results (*.npz) to render")
        return EXIT_NOTHING_FITTED
    imgs = _find_images(pathlib.Path(data_folder) / "images") if data_folder else {}
    n_ok = 0
    from tqdm import tqdm

    by_image: dict[str, list[pathlib.Path]] = {}
    for f in files:
        by_image.setdefault(f.parent.name, []).append(f)
    bar = tqdm(total=len(files), unit="person", desc="jsmplx render",
               disable=not progress or quiet, file=sys.stderr)  # fmt: skip
    # image by image: each person's overlay and side view, then the image's scene, which
    # reuses the persons' rasters (so only one image's rasters are held at a time)
    for image_stem, group in by_image.items():
        parts: dict[int, _ScenePart] = {}
        loaded: dict[str, np.ndarray | None] = {}
        for f in group:
            person = int(f.stem)
            try:
                with np.load(f, allow_pickle=False) as z:
                    npz = {k: z[k] for k in z.files}
                obj = person_paths(out, image_stem, person)["obj"]
                v_cam, faces = _camera_vertices_from_files(npz, obj)
                w, h = (int(x) for x in npz["image_size"])
                ipath = str(npz.get("image_path", ""))
                candidates = [pathlib.Path(ipath)] if ipath else []
                if image_stem in imgs:
                    candidates.insert(0, imgs[image_stem])
                image = None
                for c in candidates:
                    if str(c) not in loaded:
                        try:
                            loaded[str(c)] = load_image(c)
                        except Exception:  # noqa: BLE001 - try the next, then grey
                            loaded[str(c)] = None
                    image = loaded[str(c)]
                    if image is not None:
                        break
                focal, center = float(npz["focal_length"]), np.asarray(npz["camera_center"])
                overlay, side, crop = _render_person(
                    v_cam,
                    faces,
                    focal,
                    center,
                    (w, h),
                    image,
                    npz.get("keypoints_2d"),
                    npz.get("joints_2d"),
                    str(npz.get("gender", "neutral")),
                )
                paths = person_paths(out, image_stem, person)
                with _defer_interrupt():
                    write_png(paths["overlay"], overlay)
                    write_png(paths["side"], side)
                parts[person] = _ScenePart(faces, v_cam, (focal, center, (w, h)), crop)
                n_ok += 1
            except KeyboardInterrupt:
                log("interrupted")
                return EXIT_INTERRUPTED
            except Exception as err:  # noqa: BLE001 - one bad result file does not stop the rest
                log(f"{f}: cannot render ({_one_line(err)})")
            bar.update(1)
        try:
            bg = None
            if image_stem in imgs:
                key = str(imgs[image_stem])
                if key not in loaded:
                    try:
                        loaded[key] = load_image(imgs[image_stem])
                    except Exception:  # noqa: BLE001 - grey background
                        loaded[key] = None
                bg = loaded[key]
            with _defer_interrupt():
                _write_scene(out, image_stem, bg, parts)
        except KeyboardInterrupt:
            log("interrupted")
            return EXIT_INTERRUPTED
        except Exception as err:  # noqa: BLE001 - one bad image does not stop the rest
            log(f"{scene_path(out, image_stem)}: cannot render the scene ({_one_line(err)})")
    bar.close()
    log(f"rendered {n_ok} of {len(files)} persons")
    return EXIT_OK if n_ok else EXIT_NOTHING_FITTED


# --------------------------------------------------------------------------------------------
# evaluate (REFERENCE.md §9)
# --------------------------------------------------------------------------------------------


def procrustes_align(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``pred`` ``(N, 3)`` after the similarity transform (scale, rotation, translation) that
    best maps it onto ``gt`` in least squares (Umeyama 1991; :func:`jsmplx.evaluate.procrustes`)."""
    from .evaluate import procrustes_align as _align

    return _align(pred, gt)


def run_evaluate(
    output_folder: pathlib.Path,
    ground_truth: pathlib.Path,
    *,
    quiet: bool = False,
    body_joints: int = 22,
) -> dict[str, Any]:
    """PA-MPJPE and v2v (mm) of saved results against ground truth (:mod:`jsmplx.evaluate`).

    Ground truth: ``<ground_truth>/<image>/<person:03d>.npz`` with ``joints_3d`` (and
    ``vertices``), any frame. Each error of ``mean`` is computed after its own similarity
    Procrustes alignment: ``pa_mpjpe_body_mm`` on the first ``body_joints`` joints (pelvis …
    wrists), ``pa_mpjpe_mm`` on all joints the two share, ``v2v_mm`` on the vertices. When both
    joint sets have a known layout (127 / 144 / 73 / 45 joints), ``parts_mm`` adds the Table A.1
    breakdown (alignment on body or on body + hands + face joints; errors per part, v2v under
    the same alignment). Returns per-person rows and means; writes ``evaluation.json`` in
    ``output_folder``.
    """
    from . import evaluate as ev

    log = _Log(quiet)
    out = pathlib.Path(output_folder)
    rows: list[dict[str, Any]] = []
    missing: list[str] = []
    parts: list[dict[str, dict[str, float]]] = []
    for g in sorted(pathlib.Path(ground_truth).glob("*/*.npz")):
        res = out / "results" / g.parent.name / g.name
        if not res.is_file():
            missing.append(f"{g.parent.name}/{g.stem}")
            continue
        with np.load(g, allow_pickle=False) as zg, np.load(res, allow_pickle=False) as zr:
            row: dict[str, Any] = {"image": g.parent.name, "person": int(g.stem)}
            jg, jr = zg["joints_3d"].reshape(-1, 3), zr["joints_3d"].reshape(-1, 3)
            n = min(len(jg), len(jr))
            nb = min(body_joints, n)
            row["pa_mpjpe_body_mm"] = float(ev.pa_mpjpe(jr[:nb], jg[:nb]) * 1000.0)
            row["pa_mpjpe_mm"] = float(ev.pa_mpjpe(jr[:n], jg[:n]) * 1000.0)
            vg = vr = None
            if "vertices" in zg.files and "vertices" in zr.files:
                vg, vr = zg["vertices"].reshape(-1, 3), zr["vertices"].reshape(-1, 3)
                if vg.shape == vr.shape:
                    row["v2v_mm"] = float(ev.v2v(vr, vg) * 1000.0)
                else:
                    vg = vr = None
            if len(jg) == len(jr) and ev.infer_layout(len(jg)) is not None:
                tab = ev.mean_table(ev.evaluate_parts(jr, jg, vr, vg))
                tab.pop("self", None)
                row["parts_mm"] = tab
                parts.append(tab)
            rows.append(row)
    means = {
        k: float(np.mean([r[k] for r in rows if k in r]))
        for k in ("pa_mpjpe_body_mm", "pa_mpjpe_mm", "v2v_mm")
        if any(k in r for r in rows)
    }
    report: dict[str, Any] = {"persons": len(rows), "missing": missing, "mean": means}
    if parts:
        report["parts_mm"] = {
            a: {
                k: float(np.nanmean([p[a][k] for p in parts if k in p.get(a, {})]))
                for k in parts[0][a]
            }
            for a in parts[0]
        }
    report["per_person"] = rows
    write_json(out / "evaluation.json", report)
    for m in missing:
        log(f"{m}: no result to evaluate")
    return report
