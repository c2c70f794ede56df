"""Reading and validating 2D keypoint files (OpenPose, REFERENCE.md §4, and the formats of
:mod:`jsmplx.keypoints`).

One OpenPose ``<stem>_keypoints.json`` holds ``{"people": [...]}``; each person has flat
``[x, y, c]*N`` arrays for the body (BODY_25, or 18 points of the older COCO model), both hands
(21 each) and the face (70). Every JSON version 1.0–1.7 is read: before 1.1 the arrays are
named without ``_2d`` (``pose_keypoints``); 1.3 added ``person_id`` (kept, ``-1`` = untracked)
and optional ``part_candidates`` / ``*_3d`` arrays (ignored). Other detectors' files (MMPose's
per-image JSON, the plain ``{"people": [{"keypoints": [[x, y, s], ...]}]}``) are converted
through the format registry. Every person ends up as the OpenPose arrays, from which the
SMPLify-X target array (118 or 135 rows) is assembled.

Validation policy (every problem is a :class:`KeypointError` whose message names the file and
the problem on one line):

* the whole file fails on unreadable, malformed or truncated JSON, or a top level that is
  none of the accepted layouts;
* one person fails (the others of the file are kept) on: a missing body array, an array whose
  length is not 3·N, non-numeric values, an unknown keypoint count, or confidences that are all
  zero (nothing to fit);
* detector output as it occurs is **repaired, not rejected**: a point with a NaN / infinite /
  null value becomes "not detected" (0, 0, 0) and a negative confidence (OpenPose writes e.g.
  −1.7e-4 for low-score face points) becomes 0, each with a one-line warning and counted in
  :attr:`FrameKeypoints.repairs` (``summary.json`` sums them); scores above 1 (some MMPose
  heads) are capped at 1;
* a missing, ``null`` or empty hand / face array is **not** an error: OpenPose run without
  ``--hand`` / ``--face`` omits them or writes ``[]``. Such parts are zeros (x = y = c = 0),
  i.e. "not detected", and get no weight in the data term.
* zero people is not an error here: :attr:`FrameKeypoints.people` is empty and the caller
  reports the frame.
"""

from __future__ import annotations

import json
import math
import pathlib
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "KeypointError",
    "PersonKeypoints",
    "FrameKeypoints",
    "PART_SIZES",
    "NUM_TARGETS",
    "NUM_TARGETS_CONTOUR",
    "read_keypoints",
    "parse_keypoints",
    "smplifyx_targets",
    "num_targets",
]

PART_SIZES: dict[str, int] = {
    "pose_keypoints_2d": 25,
    "hand_left_keypoints_2d": 21,
    "hand_right_keypoints_2d": 21,
    "face_keypoints_2d": 70,
}
"""Number of keypoints of each OpenPose array (BODY_25, hands, face with pupils)."""

NUM_TARGETS = 25 + 21 + 21 + 51
"""Targets of SMPLify-X without the face contour: body, left hand, right hand, face[17:68]."""

NUM_TARGETS_CONTOUR = NUM_TARGETS + 17
"""Targets with the 17 face-contour points face[0:17] appended."""

_GENDERS = {
    "neutral": "neutral",
    "male": "male",
    "female": "female",
    "m": "male",
    "f": "female",
    "n": "neutral",
    "man": "male",
    "woman": "female",
}


class KeypointError(ValueError):
    """A keypoint file, or one person in it, cannot be used; the message is one line.

    ``path`` is the file, ``person`` the index in ``people`` (``None`` for the whole file) and
    ``kind`` a short machine-readable category (``"json"``, ``"format"``, ``"length"``,
    ``"nonfinite"``, ``"confidence"``, ``"missing"``).
    """

    def __init__(
        self, message: str, *, path: str = "", person: int | None = None, kind: str = "format"
    ) -> None:
        super().__init__(message)
        self.path = path
        self.person = person
        self.kind = kind


@dataclass(frozen=True)
class PersonKeypoints:
    """The checked keypoints of one detected person, in pixels (x right, y down).

    Arrays are float32 ``(N, 3)`` rows ``(x, y, confidence)``; undetected points are zeros.
    ``index`` is the position in the file's ``people`` list, kept even when earlier entries
    were rejected, so output names stay stable. Gender labels are normalised to
    ``"neutral" | "male" | "female"`` or ``None`` when absent / unrecognised. ``person_id`` is
    the detector's track id (``None`` when absent or ``-1``), ``keypoint_format`` the format
    the person was read in (the arrays are always OpenPose's, converted).
    """

    index: int
    body: np.ndarray
    lhand: np.ndarray
    rhand: np.ndarray
    face: np.ndarray
    gender_pd: str | None = None
    gender_pd_conf: float | None = None
    gender_gt: str | None = None
    gender_gt_conf: float | None = None
    missing_parts: tuple[str, ...] = ()
    person_id: int | None = None
    keypoint_format: str = "openpose25"


@dataclass(frozen=True)
class FrameKeypoints:
    """All people of one keypoint file: the usable ones and one error per rejected person.

    ``warnings`` are one-line notes that do not reject anything (e.g. an unrecognised gender
    label that was ignored, a repaired point). ``repairs`` counts the repaired values
    (``negative_confidence``, ``nonfinite``, ``clipped_above_one``); ``keypoint_format`` names
    the format(s) read.
    """

    path: str
    people: tuple[PersonKeypoints, ...]
    errors: tuple[KeypointError, ...] = ()
    warnings: tuple[str, ...] = field(default_factory=tuple)
    num_entries: int = 0
    keypoint_format: str = ""
    repairs: dict[str, int] = field(default_factory=dict)


_OLD_KEYS = {
    "pose_keypoints_2d": "pose_keypoints",
    "hand_left_keypoints_2d": "hand_left_keypoints",
    "hand_right_keypoints_2d": "hand_right_keypoints",
    "face_keypoints_2d": "face_keypoints",
}
"""Names of the arrays in OpenPose JSON before version 1.1 (no ``_2d`` / ``_3d`` split)."""

_BODY_LAYOUTS = {25: "openpose25", 18: "openpose18"}
"""OpenPose body layouts by keypoint count: BODY_25 and the older COCO-18 model."""


def _numbers(value: object, where: str, path: str, idx: int) -> list[float]:
    """A flat ``[x, y, c, ...]`` or nested ``[[x, y, c], ...]`` list as floats (NaN kept)."""
    if not isinstance(value, list):
        raise KeypointError(
            f"{where} is a {type(value).__name__}, expected a list of numbers",
            path=path,
            person=idx,
            kind="format",
        )
    flat: list[object] = []
    for item in value:
        if isinstance(item, list):
            flat.extend(item)
        else:
            flat.append(item)
    for v in flat:
        if v is None:
            continue  # a JSON null is a missing value: handled as non-finite
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise KeypointError(
                f"{where} holds a non-numeric value {v!r:.20}", path=path, person=idx, kind="format"
            )
    return [float("nan") if v is None else float(v) for v in flat]  # type: ignore[arg-type]


def _repair(
    arr: np.ndarray, where: str, repairs: dict[str, int], warnings: list[str]
) -> np.ndarray:
    """Non-finite points → not detected, negative confidences → 0 (:func:`keypoints.sanitize`);
    one warning line per array that needed it, counts added to ``repairs``."""
    from .keypoints import sanitize

    fixed, counts = sanitize(arr)
    notes = []
    if counts["negative_confidence"]:
        notes.append(f"{counts['negative_confidence']} negative confidences set to 0")
    if counts["nonfinite"]:
        notes.append(f"{counts['nonfinite']} points with NaN/infinite values set to undetected")
    if notes:
        warnings.append(f"{where}: {'; '.join(notes)}")
    for k, n in counts.items():
        repairs[k] = repairs.get(k, 0) + n
    return fixed


def _part_array(
    value: object,
    key: str,
    n: int | tuple[int, ...],
    path: str,
    idx: int,
    repairs: dict[str, int],
    warnings: list[str],
) -> tuple[np.ndarray, bool]:
    """One OpenPose array as ``(n, 3)`` float32; returns ``(array, was_missing)``.

    ``n`` may be a tuple of accepted sizes (the body: 25 or 18); the array gets the size found.
    """
    where = f"{path}: people[{idx}].{key}"
    sizes = (n,) if isinstance(n, int) else n
    if value is None or (isinstance(value, list) and len(value) == 0):
        if key == "pose_keypoints_2d":
            raise KeypointError(
                f"{where} is missing or empty", path=path, person=idx, kind="missing"
            )
        return np.zeros((sizes[0], 3), np.float32), True
    flat = _numbers(value, where, path, idx)
    if len(flat) not in [3 * s for s in sizes]:
        expect = " or ".join(str(3 * s) for s in sizes)
        raise KeypointError(
            f"{where} has {len(flat)} values, expected {expect}",
            path=path,
            person=idx,
            kind="length",
        )
    arr = np.asarray(flat, dtype=np.float64).reshape(-1, 3)
    return _repair(arr, where, repairs, warnings).astype(np.float32), False


def _person_id(entry: dict) -> int | None:
    """OpenPose's ``person_id`` (a list ``[id]`` since version 1.3; ``-1`` = not tracked)."""
    raw = entry.get("person_id", entry.get("track_id"))
    if isinstance(raw, list) and len(raw) == 1:
        raw = raw[0]
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw):
        return None
    return int(raw) if int(raw) >= 0 else None


def _gender(person: dict, key: str) -> tuple[str | None, float | None, str | None]:
    """A gender label and optional confidence from ``person[key]``; third item is a warning.

    Accepted forms: ``"male"`` (any case, also ``"m"``/``"f"``), ``{"gender"|"label": ...,
    "confidence"|"score"|"conf": c}``, ``["male", c]``, plus a sibling ``<key>_conf`` /
    ``<key>_confidence`` / ``<key>_score`` number.
    """
    if key not in person or person[key] is None:
        return None, None, None
    raw = person[key]
    label: object = raw
    conf: object = None
    if isinstance(raw, dict):
        label = raw.get("gender", raw.get("label"))
        conf = raw.get("confidence", raw.get("score", raw.get("conf")))
    elif isinstance(raw, list) and len(raw) == 2:
        label, conf = raw
    for suffix in ("_conf", "_confidence", "_score"):
        if conf is None and key + suffix in person:
            conf = person[key + suffix]
    name = _GENDERS.get(label.strip().lower()) if isinstance(label, str) else None
    if name is None:
        return None, None, f"{key} value {raw!r:.30} is not neutral/male/female; ignored"
    c: float | None = None
    if isinstance(conf, (int, float)) and not isinstance(conf, bool) and math.isfinite(conf):
        c = float(conf)
    return name, c, None


def _openpose_person(
    entry: dict,
    idx: int,
    path: str,
    fmt: str | None,
    repairs: dict[str, int],
    warnings: list[str],
) -> tuple[dict[str, np.ndarray], list[str], str]:
    """The four OpenPose arrays of one person (body converted to BODY_25), missing parts and
    the body layout found."""
    from .keypoints import to_openpose137

    sizes: tuple[int, ...] = (25, 18)
    if fmt is not None:
        sizes = (25,) if fmt == "openpose25" else (18,)
    parts: dict[str, np.ndarray] = {}
    missing: list[str] = []
    for key, n in PART_SIZES.items():
        value = entry.get(key, entry.get(_OLD_KEYS[key]))
        arr, was_missing = _part_array(
            value, key, sizes if key == "pose_keypoints_2d" else n, path, idx, repairs, warnings
        )
        parts[key] = arr
        if was_missing:
            missing.append(key)
    body = parts["pose_keypoints_2d"]
    layout = _BODY_LAYOUTS[body.shape[0]]
    if layout != "openpose25":
        parts["pose_keypoints_2d"] = to_openpose137(body, layout)[:25].astype(np.float32)
    return parts, missing, layout


def _generic_person(
    entry: object,
    idx: int,
    path: str,
    fmt: str | None,
    repairs: dict[str, int],
    warnings: list[str],
) -> tuple[dict[str, np.ndarray], list[str], str]:
    """One person of an MMPose / plain keypoint file: ``keypoints`` ``K × [x, y(, score)]``
    (or flat), scores from ``keypoint_scores`` when the points have none; converted to the
    OpenPose arrays through the format registry (:mod:`jsmplx.keypoints`)."""
    from .keypoints import detect_format, get_format, to_openpose137

    where = f"{path}: people[{idx}]"
    if not isinstance(entry, dict):
        raise KeypointError(
            f"{where} is a {type(entry).__name__}, expected an object",
            path=path,
            person=idx,
            kind="format",
        )
    if "keypoints" not in entry:
        raise KeypointError(f"{where}.keypoints is missing", path=path, person=idx, kind="missing")
    raw = entry["keypoints"]
    flat = _numbers(raw, f"{where}.keypoints", path, idx)
    scores = entry.get("keypoint_scores")
    nested = isinstance(raw, list) and bool(raw) and isinstance(raw[0], list)
    width = len(raw[0]) if nested else (2 if scores is not None else 3)
    if width not in (2, 3) or len(flat) % width:
        raise KeypointError(
            f"{where}.keypoints has {len(flat)} values, not a list of [x, y] or [x, y, score]",
            path=path,
            person=idx,
            kind="length",
        )
    pts = np.asarray(flat, np.float64).reshape(-1, width)
    k = pts.shape[0]
    if width == 2:
        if scores is None:
            raise KeypointError(
                f"{where} has [x, y] keypoints but no keypoint_scores",
                path=path,
                person=idx,
                kind="missing",
            )
        s = _numbers(scores, f"{where}.keypoint_scores", path, idx)
        if len(s) != k:
            raise KeypointError(
                f"{where}.keypoint_scores has {len(s)} values for {k} keypoints",
                path=path,
                person=idx,
                kind="length",
            )
        pts = np.concatenate([pts, np.asarray(s, np.float64)[:, None]], 1)
    try:
        f = get_format(fmt) if fmt is not None else detect_format(k)
    except ValueError as err:
        raise KeypointError(f"{where}: {err}", path=path, person=idx, kind="format") from None
    if f.num_keypoints != k:
        raise KeypointError(
            f"{where}.keypoints has {k} points, {f.name} has {f.num_keypoints}",
            path=path,
            person=idx,
            kind="length",
        )
    pts = _repair(pts, f"{where}.keypoints", repairs, warnings)
    over = pts[:, 2] > 1.0
    if over.any():  # model scores, not probabilities (some heads exceed 1): cap at OpenPose's 1
        pts[:, 2] = np.minimum(pts[:, 2], 1.0)
        repairs["clipped_above_one"] = repairs.get("clipped_above_one", 0) + int(over.sum())
    o = to_openpose137(pts, f).astype(np.float32)
    parts = {
        "pose_keypoints_2d": o[0:25],
        "hand_left_keypoints_2d": o[25:46],
        "hand_right_keypoints_2d": o[46:67],
        "face_keypoints_2d": o[67:137],
    }
    missing = [key for key, a in parts.items() if key != "pose_keypoints_2d" and not a.any()]
    return parts, missing, f.name


def _instances(data: object, path: str) -> tuple[list[object], str]:
    """The list of persons of a decoded keypoint file and its kind (``openpose`` or ``generic``).

    Accepted: OpenPose ``{"people": [{"pose_keypoints_2d": ...}]}`` (all versions), plain
    ``{"people": [{"keypoints": [[x, y, s], ...]}]}``, the MMPose inferencer's per-image file (a
    list of instances ``{"keypoints", "keypoint_scores", "bbox"}``), its return value
    ``{"predictions": [[instances]]}`` and the MMPose demo's ``{"instance_info": [{"instances":
    [...]}]}`` (one frame).
    """
    if isinstance(data, list):
        if not all(isinstance(p, dict) for p in data):
            raise KeypointError(
                f"{path}: top level is a list, but not of keypoint instances (objects with "
                "'keypoints'); expected an object with a 'people' list or MMPose instances",
                path=path,
                kind="format",
            )
        return data, "generic"
    if not isinstance(data, dict):
        raise KeypointError(
            f"{path}: top level is a {type(data).__name__}, expected an object "
            "with a 'people' list",
            path=path,
            kind="format",
        )
    if "people" not in data:
        for key in ("predictions", "instance_info"):
            if key in data:
                v = data[key]
                if isinstance(v, list) and len(v) == 1 and isinstance(v[0], list):
                    v = v[0]  # predictions of one image
                if key == "instance_info" and isinstance(v, list) and len(v) == 1:
                    v = v[0].get("instances") if isinstance(v[0], dict) else v
                if not isinstance(v, list):
                    raise KeypointError(
                        f"{path}: '{key}' is not a list of instances (one image)",
                        path=path,
                        kind="format",
                    )
                return v, "generic"
        raise KeypointError(f"{path}: no 'people' key", path=path, kind="format")
    people = data["people"]
    if not isinstance(people, list):
        raise KeypointError(
            f"{path}: 'people' is a {type(people).__name__}, expected a list",
            path=path,
            kind="format",
        )
    generic = any(
        isinstance(p, dict)
        and "keypoints" in p
        and not any(k in p for k in PART_SIZES)
        and not any(k in p for k in _OLD_KEYS.values())
        for p in people
    )
    return people, "generic" if generic else "openpose"


def parse_keypoints(
    data: object, path: str = "<keypoints>", keypoint_format: str | None = None
) -> FrameKeypoints:
    """Validate already-decoded keypoint JSON ``data`` (see the module policy).

    ``keypoint_format`` forces a format of :data:`jsmplx.keypoints.FORMATS`; ``None`` detects
    it from the file (OpenPose arrays, else the number of keypoints per person). Raises
    :class:`KeypointError` for problems of the whole file; problems of one person are
    returned in :attr:`FrameKeypoints.errors`.
    """
    people_raw, kind = _instances(data, path)
    if kind == "openpose" and keypoint_format not in (None, *_BODY_LAYOUTS.values()):
        raise KeypointError(
            f"{path}: an OpenPose file, but the keypoint format is {keypoint_format} (expected "
            "openpose25 or openpose18)",
            path=path,
            kind="format",
        )
    people: list[PersonKeypoints] = []
    errors: list[KeypointError] = []
    warnings: list[str] = []
    repairs: dict[str, int] = {}
    formats: set[str] = set()
    for idx, entry in enumerate(people_raw):
        try:
            if not isinstance(entry, dict):
                raise KeypointError(
                    f"{path}: people[{idx}] is a {type(entry).__name__}, expected an object",
                    path=path,
                    person=idx,
                    kind="format",
                )
            reader = _openpose_person if kind == "openpose" else _generic_person
            parts, missing, fmt = reader(entry, idx, path, keypoint_format, repairs, warnings)
            if not any(float(a[:, 2].max()) > 0 for a in parts.values()):
                raise KeypointError(
                    f"{path}: people[{idx}] has all keypoint confidences zero (nothing to fit)",
                    path=path,
                    person=idx,
                    kind="confidence",
                )
            formats.add(fmt)
            gpd, gpd_c, w1 = _gender(entry, "gender_pd")
            ggt, ggt_c, w2 = _gender(entry, "gender_gt")
            warnings.extend(f"{path}: people[{idx}].{w}" for w in (w1, w2) if w)
            people.append(
                PersonKeypoints(
                    index=idx,
                    body=parts["pose_keypoints_2d"],
                    lhand=parts["hand_left_keypoints_2d"],
                    rhand=parts["hand_right_keypoints_2d"],
                    face=parts["face_keypoints_2d"],
                    gender_pd=gpd,
                    gender_pd_conf=gpd_c,
                    gender_gt=ggt,
                    gender_gt_conf=ggt_c,
                    missing_parts=tuple(missing),
                    person_id=_person_id(entry),
                    keypoint_format=fmt,
                )
            )
        except KeypointError as err:
            errors.append(err)
    return FrameKeypoints(
        path=path,
        people=tuple(people),
        errors=tuple(errors),
        warnings=tuple(warnings),
        num_entries=len(people_raw),
        keypoint_format=",".join(sorted(formats)),
        repairs=repairs,
    )


def read_keypoints(
    path: str | pathlib.Path, keypoint_format: str | None = None
) -> FrameKeypoints:
    """Read and validate one keypoint file (OpenPose ``<stem>_keypoints.json``, an MMPose
    ``<stem>.json`` or the plain layout; ``keypoint_format`` as in :func:`parse_keypoints`).

    Raises :class:`KeypointError` (one line, naming ``path``) when the file cannot be read or
    is not valid JSON of the OpenPose layout; per-person problems are collected instead.
    """
    p = str(path)
    try:
        text = pathlib.Path(path).read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise KeypointError(f"{p}: file not found", path=p, kind="missing") from None
    except UnicodeDecodeError as err:
        raise KeypointError(
            f"{p}: not UTF-8 text ({err.reason} at byte {err.start})", path=p, kind="json"
        ) from None
    except OSError as err:
        raise KeypointError(
            f"{p}: cannot read ({err.strerror or err})", path=p, kind="missing"
        ) from None
    if not text.strip():
        raise KeypointError(f"{p}: empty file", path=p, kind="json")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        what = "truncated JSON" if _unclosed(text) else "malformed JSON"
        raise KeypointError(
            f"{p}: {what} ({err.msg} at line {err.lineno} column {err.colno})", path=p, kind="json"
        ) from None
    except RecursionError:
        raise KeypointError(
            f"{p}: malformed JSON (nested too deeply)", path=p, kind="json"
        ) from None
    return parse_keypoints(data, p, keypoint_format)


def _unclosed(text: str) -> bool:
    """Whether ``text`` ends inside a string or with brackets still open (a cut-off file)."""
    depth = 0
    in_string = escape = False
    for ch in text:
        if in_string:
            if escape:
                escape = False
            elif ch == "\\":
                escape = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
    return in_string or depth > 0


def num_targets(use_face_contour: bool) -> int:
    """Number of SMPLify-X targets: 118, or 135 with the face contour."""
    return NUM_TARGETS_CONTOUR if use_face_contour else NUM_TARGETS


def smplifyx_targets(person: PersonKeypoints, use_face_contour: bool = False) -> np.ndarray:
    """The SMPLify-X target array ``(118, 3)`` or ``(135, 3)`` float32 of one person.

    Row order (REFERENCE.md §4): BODY_25 (0–24), left hand (25–45), right hand (46–66),
    face[17:68] (67–117: brows, nose, eyes, mouth — the 51 static landmarks), then with
    ``use_face_contour`` face[0:17] (118–134: the jaw line). The two pupils face[68:70] are not
    used. Columns are ``(x, y, confidence)`` in pixels.
    """
    from .openpose import keypoints_to_targets

    t = keypoints_to_targets(person.body, person.lhand, person.rhand, person.face, use_face_contour)
    return t.astype(np.float32)
