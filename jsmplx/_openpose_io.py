"""Reading and validating OpenPose keypoint files (REFERENCE.md §4).

One ``<stem>_keypoints.json`` holds ``{"people": [...]}``; each person has flat ``[x, y, c]*N``
arrays for BODY_25 (25), both hands (21 each) and the face (70). This module turns one file into
checked per-person arrays and assembles the SMPLify-X target array (118 or 135 rows).

Validation policy (every problem is a :class:`KeypointError` whose message names the file and
the problem on one line):

* the whole file fails on unreadable, malformed or truncated JSON, a top level that is not an
  object, or a missing / non-list ``people``;
* one person fails (the others of the file are kept) on: a missing ``pose_keypoints_2d``, an
  array whose length is not 3·N, non-numeric values, NaN or infinite values, negative
  confidences, or confidences that are all zero (nothing to fit);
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
    ``"neutral" | "male" | "female"`` or ``None`` when absent / unrecognised.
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


@dataclass(frozen=True)
class FrameKeypoints:
    """All people of one keypoint file: the usable ones and one error per rejected person.

    ``warnings`` are one-line notes that do not reject anything (e.g. an unrecognised gender
    label that was ignored).
    """

    path: str
    people: tuple[PersonKeypoints, ...]
    errors: tuple[KeypointError, ...] = ()
    warnings: tuple[str, ...] = field(default_factory=tuple)
    num_entries: int = 0


def _part_array(value: object, key: str, n: int, path: str, idx: int) -> tuple[np.ndarray, bool]:
    """One OpenPose array as ``(n, 3)`` float32; returns ``(array, was_missing)``."""
    where = f"{path}: people[{idx}].{key}"
    if value is None or (isinstance(value, list) and len(value) == 0):
        if key == "pose_keypoints_2d":
            raise KeypointError(
                f"{where} is missing or empty", path=path, person=idx, kind="missing"
            )
        return np.zeros((n, 3), np.float32), True
    if not isinstance(value, list):
        raise KeypointError(
            f"{where} is a {type(value).__name__}, expected a list of numbers",
            path=path,
            person=idx,
            kind="format",
        )
    flat: list[object] = []
    for item in value:  # accept flat [x, y, c, ...] and nested [[x, y, c], ...]
        if isinstance(item, list):
            flat.extend(item)
        else:
            flat.append(item)
    for v in flat:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise KeypointError(
                f"{where} holds a non-numeric value {v!r:.20}", path=path, person=idx, kind="format"
            )
    if len(flat) != 3 * n:
        raise KeypointError(
            f"{where} has {len(flat)} values, expected {3 * n}",
            path=path,
            person=idx,
            kind="length",
        )
    arr = np.asarray(flat, dtype=np.float64).reshape(n, 3)
    bad = ~np.isfinite(arr)
    if bad.any():
        k = int(np.argwhere(bad)[0, 0])
        what = "NaN" if np.isnan(arr[k]).any() else "infinite"
        raise KeypointError(
            f"{where} has a {what} value at keypoint {k}", path=path, person=idx, kind="nonfinite"
        )
    if (arr[:, 2] < 0).any():
        k = int(np.argmax(arr[:, 2] < 0))
        raise KeypointError(
            f"{where} has a negative confidence at keypoint {k}",
            path=path,
            person=idx,
            kind="confidence",
        )
    return arr.astype(np.float32), False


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


def parse_keypoints(data: object, path: str = "<keypoints>") -> FrameKeypoints:
    """Validate already-decoded OpenPose JSON ``data`` (see the module policy).

    Raises :class:`KeypointError` for problems of the whole file; problems of one person are
    returned in :attr:`FrameKeypoints.errors`.
    """
    if not isinstance(data, dict):
        raise KeypointError(
            f"{path}: top level is a {type(data).__name__}, expected an object "
            "with a 'people' list",
            path=path,
            kind="format",
        )
    if "people" not in data:
        raise KeypointError(f"{path}: no 'people' key", path=path, kind="format")
    people_raw = data["people"]
    if not isinstance(people_raw, list):
        raise KeypointError(
            f"{path}: 'people' is a {type(people_raw).__name__}, expected a list",
            path=path,
            kind="format",
        )
    people: list[PersonKeypoints] = []
    errors: list[KeypointError] = []
    warnings: list[str] = []
    for idx, entry in enumerate(people_raw):
        try:
            if not isinstance(entry, dict):
                raise KeypointError(
                    f"{path}: people[{idx}] is a {type(entry).__name__}, expected an object",
                    path=path,
                    person=idx,
                    kind="format",
                )
            parts: dict[str, np.ndarray] = {}
            missing: list[str] = []
            for key, n in PART_SIZES.items():
                arr, was_missing = _part_array(entry.get(key), key, n, path, idx)
                parts[key] = arr
                if was_missing:
                    missing.append(key)
            if not any(float(a[:, 2].max()) > 0 for a in parts.values()):
                raise KeypointError(
                    f"{path}: people[{idx}] has all keypoint confidences zero (nothing to fit)",
                    path=path,
                    person=idx,
                    kind="confidence",
                )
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
    )


def read_keypoints(path: str | pathlib.Path) -> FrameKeypoints:
    """Read and validate one OpenPose ``<stem>_keypoints.json`` file.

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
    return parse_keypoints(data, p)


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
