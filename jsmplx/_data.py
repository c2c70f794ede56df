"""The data folder: frames, people to fit, failures, and fixed-size batches.

Layout (the reference's): ``<data>/keypoints/<stem>_keypoints.json`` pairs with
``<data>/images/<stem>.png|.jpg|.jpeg`` (case-insensitive); ``<stem>.json`` (what MMPose's
inferencer writes) is read too when no ``<stem>_keypoints.json`` exists.
:func:`scan_data_folder` turns the folder into :class:`PersonRow` records (one per person to
fit) and :class:`Failure` records (one per unusable file, frame or person) and never raises for
bad input. :func:`make_batches` groups
rows of one gender into batches of exactly ``batch_size`` slots, padding the last one, so that a
single compiled program serves the whole run.
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ._openpose_io import (
    FrameKeypoints,
    KeypointError,
    PersonKeypoints,
    read_keypoints,
    smplifyx_targets,
)

__all__ = [
    "IMAGE_SUFFIXES",
    "KEYPOINT_SUFFIX",
    "OTHER_SUFFIX",
    "Failure",
    "PersonRow",
    "ScanResult",
    "Batch",
    "image_size",
    "scan_data_folder",
    "select_gender",
    "make_batches",
    "process_share",
    "summary_name",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
"""Image extensions looked for, in this order of preference (any case)."""

KEYPOINT_SUFFIX = "_keypoints.json"
"""OpenPose's file-name suffix: ``<stem>_keypoints.json``."""

OTHER_SUFFIX = ".json"
"""Other detectors' files (MMPose's ``pred_out_dir``): ``<stem>.json``."""


@dataclass(frozen=True)
class Failure:
    """One thing that could not be fitted, and why.

    ``file`` names the offending file (or folder), ``frame`` / ``person`` locate it when known,
    ``kind`` is a short category (``json``, ``length``, ``nonfinite``, ``confidence``,
    ``no_people``, ``image``, ``missing_image``, ``missing_keypoints``, ``missing_folder``,
    ``model``, ``engine``, ``fit``, ``write``) and ``reason`` is a human sentence.
    """

    file: str
    reason: str
    kind: str
    frame: str | None = None
    person: int | None = None

    def message(self) -> str:
        """The one-line message printed for this failure: ``"<file>: <reason>"``."""
        where = self.file
        if self.person is not None and f"people[{self.person}]" not in self.reason:
            where = f"{where} (person {self.person})"
        return f"{where}: {self.reason}"

    def to_json(self) -> dict[str, object]:
        """A JSON-serialisable dict for ``summary.json``."""
        return {
            "file": self.file,
            "frame": self.frame,
            "person": self.person,
            "kind": self.kind,
            "reason": self.reason,
            "message": self.message(),
        }


@dataclass(frozen=True)
class PersonRow:
    """One person to fit.

    ``frame`` is the image stem (output folder name), ``person`` the index in the keypoint
    file's ``people`` list (output ``<person:03d>``), ``keypoints`` the SMPLify-X target array
    ``(K, 3)`` float32 (K = 118 or 135, see :func:`jsmplx._openpose_io.smplifyx_targets`),
    ``image_size`` ``(W, H)`` in pixels, ``gender`` the body model to use, ``image_path``
    ``None`` when no readable image exists (then overlays use a grey background).
    """

    frame: str
    person: int
    keypoints: np.ndarray
    image_size: tuple[int, int]
    gender: str
    keypoint_path: pathlib.Path
    image_path: pathlib.Path | None
    raw: PersonKeypoints


@dataclass
class ScanResult:
    """What :func:`scan_data_folder` found.

    ``frames`` lists every frame stem seen (sorted), ``rows`` the persons to fit,
    ``failures`` every unusable input, ``skipped`` persons left out on purpose (e.g. beyond
    ``max_persons``), ``warnings`` one-line notes that rejected nothing, ``repairs`` the
    repaired keypoint values summed over all files (:class:`~jsmplx._openpose_io.FrameKeypoints`)
    and ``formats`` how many files were read in each keypoint format.
    """

    frames: list[str] = field(default_factory=list)
    rows: list[PersonRow] = field(default_factory=list)
    failures: list[Failure] = field(default_factory=list)
    skipped: list[dict[str, object]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    repairs: dict[str, int] = field(default_factory=dict)
    formats: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class Batch:
    """A fixed-size batch of persons of one gender, as handed to the fitting engine.

    Arrays have ``batch_size`` leading slots; the first ``n_valid`` are real, the rest are
    padding that repeats the last real slot (finite, well-posed data, so padding cannot create
    NaNs; its results are discarded).

    * ``keypoints``: ``(B, K, 3)`` float32 targets (x, y in pixels; confidence).
    * ``image_size``: ``(B, 2)`` int32 ``(W, H)``.
    * ``valid``: ``(B,)`` bool, ``True`` for the real slots.
    * ``rows``: the ``n_valid`` real :class:`PersonRow` in slot order.
    """

    gender: str
    keypoints: np.ndarray
    image_size: np.ndarray
    valid: np.ndarray
    rows: tuple[PersonRow, ...]

    @property
    def batch_size(self) -> int:
        """Number of slots ``B`` (constant over a run)."""
        return int(self.valid.shape[0])

    @property
    def n_valid(self) -> int:
        """Number of real slots (the first ``n_valid``)."""
        return len(self.rows)


def image_size(path: str | pathlib.Path) -> tuple[int, int]:
    """``(W, H)`` of an image as OpenPose saw it, from the header, with the file verified.

    The EXIF orientation is honoured (OpenCV, which OpenPose uses, applies it when reading), so a
    portrait photo stored landscape gives the portrait size. Raises ``OSError`` / ``ValueError``
    with the reason when the file is not a readable image.
    """
    from PIL import Image, UnidentifiedImageError

    p = pathlib.Path(path)
    try:
        with Image.open(p) as img:
            w, h = img.size
            img.verify()  # checks the file's structure (PNG CRCs) without decoding pixels
        with Image.open(p) as img:  # verify() leaves the image unusable: open again
            try:
                orientation = int(img.getexif().get(0x0112, 1))
            except Exception:  # a broken EXIF block does not make the image unreadable
                orientation = 1
    except UnidentifiedImageError:
        raise ValueError("not a readable image (unknown or corrupt format)") from None
    except (OSError, SyntaxError) as err:  # PIL raises SyntaxError for some broken PNGs
        raise ValueError(f"not a readable image ({err})") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"image has size {w}x{h}")
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def select_gender(person: PersonKeypoints, default: str, label: str = "none") -> str:
    """The body-model gender for one person.

    ``label`` is the reference's ``gender_lbl_type``: ``"none"`` always uses ``default``;
    ``"gt"`` / ``"pd"`` use the file's ``gender_gt`` / ``gender_pd`` when present, else
    ``default``.
    """
    if label == "gt" and person.gender_gt:
        return person.gender_gt
    if label == "pd" and person.gender_pd:
        return person.gender_pd
    return default


def _find_images(folder: pathlib.Path) -> dict[str, pathlib.Path]:
    """Map stem → image path in ``folder``; with several extensions the first of
    :data:`IMAGE_SUFFIXES` wins."""
    found: dict[str, pathlib.Path] = {}
    if not folder.is_dir():
        return found
    rank = {s: i for i, s in enumerate(IMAGE_SUFFIXES)}
    for p in sorted(folder.iterdir()):
        suf = p.suffix.lower()
        if suf in rank and p.is_file():
            old = found.get(p.stem)
            if old is None or rank[suf] < rank[old.suffix.lower()]:
                found[p.stem] = p
    return found


def scan_data_folder(
    data_folder: str | pathlib.Path,
    *,
    image_size_fallback: tuple[int, int] | None = None,
    use_face_contour: bool = False,
    gender: str = "neutral",
    gender_label: str = "none",
    max_persons: int | None = None,
    img_folder: str = "images",
    keyp_folder: str = "keypoints",
    keypoint_format: str | None = None,
) -> ScanResult:
    """Find every frame of ``data_folder`` and turn it into persons to fit and failures.

    Never raises for bad input: each problem becomes a :class:`Failure` naming the file.

    * A frame is a keypoint file ``<keyp_folder>/<stem>_keypoints.json``; an image without one
      is reported (``missing_keypoints``) — nothing to fit.
    * The image size comes from ``<img_folder>/<stem>.png|jpg|jpeg``'s header. Without an image,
      ``image_size_fallback`` ``(W, H)`` is used, or the frame fails (``missing_image``). An
      unreadable image fails the frame (``image``) unless the fallback size is given, in which
      case it is fitted on a grey background and a warning is kept.
    * ``max_persons`` keeps the first K usable persons of each frame (the rest are listed in
      :attr:`ScanResult.skipped`); ``None`` keeps all.
    """
    data = pathlib.Path(data_folder)
    res = ScanResult()
    if not data.is_dir():
        res.failures.append(Failure(str(data), "data folder does not exist", "missing_folder"))
        return res
    kdir = data / keyp_folder
    idir = data / img_folder
    images = _find_images(idir)
    if not kdir.is_dir():
        res.failures.append(
            Failure(
                str(kdir),
                f"keypoints folder does not exist (expected {keyp_folder}/<stem>{KEYPOINT_SUFFIX})",
                "missing_folder",
            )
        )
        return res
    kfiles: dict[str, pathlib.Path] = {}
    for p in sorted(kdir.iterdir()):
        if p.name.endswith(KEYPOINT_SUFFIX):
            kfiles[p.name[: -len(KEYPOINT_SUFFIX)]] = p
    for p in sorted(kdir.iterdir()):
        if p.suffix.lower() == OTHER_SUFFIX and not p.name.endswith(KEYPOINT_SUFFIX):
            kfiles.setdefault(p.stem, p)
    if not kfiles:
        res.failures.append(
            Failure(
                str(kdir), f"no *{KEYPOINT_SUFFIX} (or *{OTHER_SUFFIX}) files", "missing_folder"
            )
        )
    res.frames = sorted(set(kfiles) | set(images))
    for stem in res.frames:
        kpath = kfiles.get(stem)
        ipath = images.get(stem)
        if kpath is None:
            assert ipath is not None
            res.failures.append(
                Failure(
                    str(ipath),
                    f"no keypoint file {keyp_folder}/{stem}{KEYPOINT_SUFFIX}",
                    "missing_keypoints",
                    frame=stem,
                )
            )
            continue
        size: tuple[int, int] | None = None
        if ipath is not None:
            try:
                size = image_size(ipath)
            except (OSError, ValueError) as err:
                if image_size_fallback is None:
                    res.failures.append(Failure(str(ipath), str(err), "image", frame=stem))
                    continue
                res.warnings.append(
                    f"{ipath}: {err}; using --image-size "
                    f"{image_size_fallback[0]}x{image_size_fallback[1]} and a "
                    "grey background"
                )
                ipath = None
        if size is None:
            if image_size_fallback is None:
                res.failures.append(
                    Failure(
                        str(kpath),
                        f"no image {img_folder}/{stem}.png|.jpg|.jpeg for the image size "
                        "(give --image-size W H)",
                        "missing_image",
                        frame=stem,
                    )
                )
                continue
            size = (int(image_size_fallback[0]), int(image_size_fallback[1]))
        try:
            fk: FrameKeypoints = read_keypoints(kpath, keypoint_format)
        except KeypointError as err:
            res.failures.append(
                Failure(str(kpath), _strip_path(str(err), str(kpath)), err.kind, frame=stem)
            )
            continue
        res.warnings.extend(fk.warnings)
        for key, n in fk.repairs.items():
            res.repairs[key] = res.repairs.get(key, 0) + n
        if fk.keypoint_format:
            res.formats[fk.keypoint_format] = res.formats.get(fk.keypoint_format, 0) + 1
        for err in fk.errors:
            res.failures.append(
                Failure(
                    str(kpath),
                    _strip_path(str(err), str(kpath)),
                    err.kind,
                    frame=stem,
                    person=err.person,
                )
            )
        if fk.num_entries == 0:
            res.failures.append(
                Failure(
                    str(kpath), "no people in the file (zero detections)", "no_people", frame=stem
                )
            )
            continue
        for k, person in enumerate(fk.people):
            if max_persons is not None and k >= max_persons:
                res.skipped.append(
                    {
                        "file": str(kpath),
                        "frame": stem,
                        "person": person.index,
                        "reason": f"beyond --max-persons {max_persons}",
                    }
                )
                continue
            res.rows.append(
                PersonRow(
                    frame=stem,
                    person=person.index,
                    keypoints=smplifyx_targets(person, use_face_contour),
                    image_size=size,
                    gender=select_gender(person, gender, gender_label),
                    keypoint_path=kpath,
                    image_path=ipath,
                    raw=person,
                )
            )
    return res


def _strip_path(message: str, path: str) -> str:
    """``"<path>: reason"`` → ``"reason"`` (the failure record keeps the path separately)."""
    prefix = f"{path}: "
    return message[len(prefix) :] if message.startswith(prefix) else message


def make_batches(rows: Sequence[PersonRow], batch_size: int) -> list[Batch]:
    """Group ``rows`` by gender into batches of exactly ``batch_size`` slots.

    Genders appear in the order of their first row; within a gender the row order is kept, so
    a frame's persons stay together. The last batch of each gender is padded (see
    :class:`Batch`). All rows must have the same number of targets ``K``.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    ks = {r.keypoints.shape for r in rows}
    if len(ks) > 1:
        raise ValueError(f"rows have different target shapes {sorted(ks)}")
    by_gender: dict[str, list[PersonRow]] = {}
    for r in rows:
        by_gender.setdefault(r.gender, []).append(r)
    batches: list[Batch] = []
    for g, grows in by_gender.items():
        for start in range(0, len(grows), batch_size):
            chunk = grows[start : start + batch_size]
            pad = [chunk[-1]] * (batch_size - len(chunk))
            slots = chunk + pad
            batches.append(
                Batch(
                    gender=g,
                    keypoints=np.stack([r.keypoints for r in slots]).astype(np.float32),
                    image_size=np.asarray([r.image_size for r in slots], np.int32),
                    valid=np.asarray([True] * len(chunk) + [False] * len(pad)),
                    rows=tuple(chunk),
                )
            )
    return batches


def process_share(scan: ScanResult, index: int, count: int) -> ScanResult:
    """The part of ``scan`` that process ``index`` of ``count`` fits.

    Frame ``k`` of the sorted frame names belongs to process ``k mod count``: deterministic by
    name (every process of a run computes the same split from the same folder), balanced, and
    each frame — so each output file — belongs to exactly one process. Failures and skipped
    persons follow their frame; those of no frame (a missing folder) and the warnings stay with
    process 0. ``count == 1`` returns ``scan`` unchanged.
    """
    if not 0 <= index < count:
        raise ValueError(f"process index {index} outside 0..{count - 1}")
    if count == 1:
        return scan
    mine = {f for k, f in enumerate(scan.frames) if k % count == index}

    def keep(frame: object) -> bool:
        return frame in mine if frame is not None else index == 0

    return ScanResult(
        frames=[f for f in scan.frames if f in mine],
        rows=[r for r in scan.rows if r.frame in mine],
        failures=[f for f in scan.failures if keep(f.frame)],
        skipped=[s for s in scan.skipped if keep(s.get("frame"))],
        warnings=list(scan.warnings) if index == 0 else [],
    )


def summary_name(index: int, count: int) -> str:
    """File name of a process's summary: ``summary.json`` for a single process, else
    ``summary.<index>-of-<count>.json`` (one per process, none written twice)."""
    return "summary.json" if count <= 1 else f"summary.{index:03d}-of-{count:03d}.json"
