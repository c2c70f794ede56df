"""OpenPose keypoint layout and its map onto the output joints of each body model.

SMPLify-X fits BODY_25 + 21 left-hand + 21 right-hand + the 51 inner face points (face[17:68])
and, with the face contour, face[0:17] appended last: 118 or 135 targets (REFERENCE §4).
The maps are numpy index arrays (static), usable inside ``jit`` for gathering.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BODY25_NAMES",
    "NUM_TARGETS",
    "model_joint_map",
    "target_slices",
    "zero_weight_targets",
    "keypoints_to_targets",
    "person_targets",
]

#: BODY_25 keypoint names in OpenPose order.
BODY25_NAMES: tuple[str, ...] = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "MidHip",
    "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
    "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
)  # fmt: skip

_SMPLX_BODY = [55, 12, 17, 19, 21, 16, 18, 20, 0, 2, 5, 8, 1, 4, 7, 56, 57, 58, 59, 60, 61, 62,
               63, 64, 65]  # fmt: skip
_SMPLX_LHAND = [20, 37, 38, 39, 66, 25, 26, 27, 67, 28, 29, 30, 68, 34, 35, 36, 69, 31, 32, 33,
                70]  # fmt: skip
_SMPLX_RHAND = [21, 52, 53, 54, 71, 40, 41, 42, 72, 43, 44, 45, 73, 49, 50, 51, 74, 46, 47, 48,
                75]  # fmt: skip

#: Number of fitting targets: body 25 + hands 42 + face 51 (+ contour 17).
NUM_TARGETS = {False: 118, True: 135}


def _shift(idx: list[int], num_joints: int) -> list[int]:
    """Re-index an SMPL-X map for a model with ``num_joints`` skeleton joints.

    SMPL+H lacks jaw and eyes (3 joints before the hands), SMPL lacks the fingers; the vertex
    joints always follow the skeleton joints in the same order.
    """
    out = []
    for j in idx:
        if j >= 55:  # vertex joints
            out.append(j - 55 + num_joints)
        elif num_joints == 52 and j >= 25:  # SMPL+H hand joints start at 22
            out.append(j - 3)
        else:
            out.append(j)
    return out


def model_joint_map(kind: str = "smplx", use_face_contour: bool = False) -> np.ndarray:
    """Index into ``forward(...).joints`` for each of the 118 / 135 targets (REFERENCE §4).

    ``kind`` is ``"smplx"``, ``"smplh"`` or ``"smpl"``. Targets a model cannot produce (hands
    of SMPL, face of SMPL / SMPL+H) get index -1; give them zero weight.
    """
    if kind == "smplx":
        face = list(range(76, 127)) + (list(range(127, 144)) if use_face_contour else [])
        idx = _SMPLX_BODY + _SMPLX_LHAND + _SMPLX_RHAND + face
    elif kind in ("smplh", "smpl"):
        nj = 52 if kind == "smplh" else 24
        body = _shift(_SMPLX_BODY, nj)
        if kind == "smplh":
            hands = _shift(_SMPLX_LHAND, nj) + _shift(_SMPLX_RHAND, nj)
        else:
            hands = [-1] * 42  # SMPL has no finger joints: hand targets are not fitted
        idx = body + hands + [-1] * (68 if use_face_contour else 51)
    else:
        raise ValueError(f"unknown model kind {kind!r}; expected smplx, smplh or smpl")
    return np.asarray(idx, dtype=np.int32)


def target_slices(use_face_contour: bool = False) -> dict[str, slice]:
    """Where body, hands and face sit in the target array."""
    s = {
        "body": slice(0, 25),
        "left_hand": slice(25, 46),
        "right_hand": slice(46, 67),
        "face": slice(67, 118),
    }
    if use_face_contour:
        s["contour"] = slice(118, 135)
    return s


def zero_weight_targets() -> np.ndarray:
    """Targets SMPLify-X never fits: Neck (1), RHip (9), LHip (12) — hip/neck definitions
    differ between OpenPose and the body model."""
    return np.array([1, 9, 12], dtype=np.int32)


def keypoints_to_targets(
    body: np.ndarray,
    left_hand: np.ndarray,
    right_hand: np.ndarray,
    face: np.ndarray,
    use_face_contour: bool = False,
) -> np.ndarray:
    """Stack OpenPose arrays ``(…, 25, 3), (…, 21, 3), (…, 21, 3), (…, 70, 3)`` of ``x, y, c``
    (or their flat JSON lists) into the ``(…, 118|135, 3)`` targets: body, hands,
    face[17:68] (+ face[0:17], the contour, last)."""
    arrays = []
    for a in (body, left_hand, right_hand, face):
        a = np.asarray(a, dtype=np.float64)
        arrays.append(a.reshape(-1, 3) if a.ndim == 1 else a)
    b, lh, rh, f = arrays
    parts = [b, lh, rh, f[..., 17:68, :]]
    if use_face_contour:
        parts.append(f[..., 0:17, :])
    return np.concatenate(parts, axis=-2)


_JSON_KEYS = (
    ("pose_keypoints_2d", 25),
    ("hand_left_keypoints_2d", 21),
    ("hand_right_keypoints_2d", 21),
    ("face_keypoints_2d", 70),
)


def person_targets(person: dict, use_face_contour: bool = False) -> np.ndarray:
    """Targets of one ``people[i]`` entry of an OpenPose JSON file (missing parts → zeros).

    No validation: the command line reads files through :mod:`jsmplx._openpose_io`, which
    reports malformed entries.
    """
    parts = [np.asarray(person.get(k) or np.zeros(3 * n), np.float64).reshape(n, 3)
             for k, n in _JSON_KEYS]  # fmt: skip
    return keypoints_to_targets(*parts, use_face_contour=use_face_contour)
