"""Keypoint formats of 2D detectors and how each maps onto the SMPL-X body.

Every format is converted to the **OpenPose-137 layout** (BODY_25, left hand 21, right hand 21,
face 70), from which :func:`jsmplx.openpose.keypoints_to_targets` takes the 118 / 135
SMPLify-X targets; each of those target rows stands for one SMPL-X point (a skeleton joint, a
surface vertex or a surface landmark, :func:`jsmplx.openpose.model_joint_map`; a format's
surface keypoints, e.g. COCO hips, are fitted to surface points instead:
:func:`format_problem`, which the command line applies per person). A format is a
table: for each of its keypoints the OpenPose-137 slot it fills (or none) and a weight that
multiplies its confidence (the data term weighs a point by ``(w·c)²``, REFERENCE §6, so a
weight folded into the confidence is exactly a per-joint weight); plus points derived as the
midpoint of two keypoints. Facts used, with sources:

* **BODY_25** (OpenPose, ``doc/02_output.md`` of CMU-Perceptual-Computing-Lab/openpose): the
  order of REFERENCE §4. SMPLify-X fits MidHip to the SMPL-X pelvis and gives Neck and both
  hips zero weight, because OpenPose's hips and neck are not the SMPL-X joints.
* **OpenPose COCO-18** (the older ``COCO`` model of OpenPose, same document and
  ``POSE_COCO_BODY_PARTS`` of ``poseParameters.hpp``): Nose, Neck, RShoulder, RElbow, RWrist,
  LShoulder, LElbow, LWrist, RHip, RKnee, RAnkle, LHip, LKnee, LAnkle, REye, LEye, REar, LEar;
  no MidHip and no feet. The model was trained on the COCO keypoint annotations (OpenPose's
  ``doc/02_output.md``; Cao et al., "OpenPose", TPAMI 2019, §5), so its hips are COCO hips
  (surface points, below) and are fitted as such. OpenPose's neck is the midpoint of the COCO
  shoulders (maintainer's answer in openpose issue #1537); BODY_25's MidHip is the same
  construction on the hips (also the common convention, e.g. Pose2Mesh issues #16 / #28), so
  a COCO-layout MidHip is derived as the midpoint of the two hips — drawn, but not fitted
  (:data:`MIDHIP_WEIGHT`).
* **COCO-17** (MMPose ``configs/_base_/datasets/coco.py``; REFERENCE §10): nose, left/right
  eye, left/right ear, shoulders, elbows, wrists, hips, knees, ankles, each pair left first.
  COCO hips are annotated on the body's surface, lower and more lateral than the SMPL-X hip
  joints (REFERENCE §10): they are **fitted to surface points**, not to the hip joints — the
  vertices of :func:`lateral_hip_vertices` (:func:`format_problem`,
  :func:`jsmplx._objective.with_surface_targets`; weight :data:`SURFACE_HIP_WEIGHT`), which
  also enter the camera initialisation through the torso edge lengths. Their midpoint,
  unlike OpenPose's MidHip, does not stand for the SMPL-X pelvis (weight
  :data:`MIDHIP_WEIGHT`). Where exactly an annotator puts a hip on the surface is not
  published as a vertex: the vertex rule is this package's modelling choice.
* **COCO-WholeBody-133** (Jin et al., ECCV 2020; MMPose
  ``configs/_base_/datasets/coco_wholebody.py``; written by RTMPose / DWPose / ViTPose
  whole-body models): 0–16 COCO-17; 17–22 left big toe, left small toe, left heel, right big
  toe, right small toe, right heel (the OpenPose foot points: SMPL-X's foot vertex joints);
  23–90 the 68 iBUG-300W face points, the same order as the first 68 of OpenPose's 70 (the two
  pupils are missing) — points 17–67 are SMPL-X's 51 static landmarks, 0–16 its 17-point
  contour, fitted only with ``use_face_contour``; 91–111 and 112–132 the left and right hand in
  the OpenPose hand order (root, then thumb, index, middle, ring, pinky, base to tip).

Left and right are the person's own sides in all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "KeypointFormat",
    "FORMATS",
    "MIDHIP_WEIGHT",
    "OPENPOSE137_SLOTS",
    "get_format",
    "detect_format",
    "to_openpose137",
    "to_targets",
    "sanitize",
    "lateral_hip_vertices",
    "detector_points",
    "SURFACE_HIP_WEIGHT",
    "surface_targets",
    "format_problem",
]

MIDHIP_WEIGHT = 0.0
"""Weight of the MidHip point derived as the midpoint of two hips, relative to OpenPose's own
MidHip (weight 1 in SMPLify-X, fitted to the SMPL-X pelvis). Zero: the midpoint of two hips is
not the SMPL-X pelvis (COCO's surface hips are lower and wider; even the SMPL-X hip joints'
midpoint lies below the pelvis joint), and fitting it pulled the pelvis down. Measured in
``benchmarks/formats.py`` (RESULTS.md, 48 frames): body PA-MPJPE with weight 1 / weight 0 was
138.9 / 123.8 mm for coco17, 107.0 / 98.7 mm for coco_wholebody133 and 138.0 / 120.7 mm for
openpose18. The point is still written (it is drawn on overlays) but carries no weight."""

SURFACE_HIP_WEIGHT = 1.0
"""Data weight of a surface hip (COCO-17, COCO-WholeBody, OpenPose COCO-18) fitted to its
surface vertex, as a multiple of a body keypoint's weight (1 in SMPLify-X). Measured in
``benchmarks/formats.py`` (RESULTS.md, "Keypoint formats: surface hips", 48 frames): coco17
body PA-MPJPE 71.9 / 76.0 / 69.6 / 70.3 mm at weights 0.5 / 1 / 2 / 4 (87.0 mm without the
hips), differences within the spread of single-view fits, so the SMPLify-X body weight is
kept."""

OPENPOSE137_SLOTS = {"body": slice(0, 25), "left_hand": slice(25, 46),
                     "right_hand": slice(46, 67), "face": slice(67, 137)}  # fmt: skip
"""Where the parts sit in the OpenPose-137 layout every format is converted to."""

_BODY25 = {
    "nose": 0, "neck": 1, "right_shoulder": 2, "right_elbow": 3, "right_wrist": 4,
    "left_shoulder": 5, "left_elbow": 6, "left_wrist": 7, "mid_hip": 8, "right_hip": 9,
    "right_knee": 10, "right_ankle": 11, "left_hip": 12, "left_knee": 13, "left_ankle": 14,
    "right_eye": 15, "left_eye": 16, "right_ear": 17, "left_ear": 18, "left_big_toe": 19,
    "left_small_toe": 20, "left_heel": 21, "right_big_toe": 22, "right_small_toe": 23,
    "right_heel": 24,
}  # fmt: skip

_COCO17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip

_OPENPOSE18 = (
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder",
    "left_elbow", "left_wrist", "right_hip", "right_knee", "right_ankle", "left_hip",
    "left_knee", "left_ankle", "right_eye", "left_eye", "right_ear", "left_ear",
)  # fmt: skip

_FEET = ("left_big_toe", "left_small_toe", "left_heel", "right_big_toe", "right_small_toe",
         "right_heel")  # fmt: skip

_HAND = ("root", "thumb1", "thumb2", "thumb3", "thumb4", "index1", "index2", "index3", "index4",
         "middle1", "middle2", "middle3", "middle4", "ring1", "ring2", "ring3", "ring4",
         "pinky1", "pinky2", "pinky3", "pinky4")  # fmt: skip


@dataclass(frozen=True)
class KeypointFormat:
    """One detector layout: ``K`` named keypoints and their place in the OpenPose-137 layout.

    ``slots[k]`` is the OpenPose-137 row keypoint ``k`` fills (``-1``: not used), ``weights[k]``
    multiplies its confidence, ``derived`` lists ``(slot, i, j, weight)``: row ``slot`` is the
    midpoint of keypoints ``i`` and ``j`` (confidence the smaller of the two, times ``weight``)
    when that row is not filled otherwise. ``surface_hips`` are the keypoints (left, right)
    annotated on the surface of the hips rather than at the joint: fitted to the vertices of
    :func:`lateral_hip_vertices` (:func:`format_problem`) and placed there by
    :func:`detector_points`.
    """

    name: str
    names: tuple[str, ...]
    slots: tuple[int, ...]
    weights: tuple[float, ...]
    derived: tuple[tuple[int, int, int, float], ...] = ()
    surface_hips: tuple[int, int] | None = None
    description: str = ""

    @property
    def num_keypoints(self) -> int:
        """``K``."""
        return len(self.names)


def _coco_body() -> tuple[list[int], list[float]]:
    slots = [_BODY25[n] for n in _COCO17]
    return slots, [SURFACE_HIP_WEIGHT if "hip" in n else 1.0 for n in _COCO17]


def _openpose25() -> KeypointFormat:
    names = tuple(sorted(_BODY25, key=_BODY25.__getitem__))
    return KeypointFormat(
        "openpose25", names, tuple(range(25)), (1.0,) * 25,
        description="OpenPose BODY_25 (body only; OpenPose files add hands and face)",
    )  # fmt: skip


def _openpose18() -> KeypointFormat:
    slots = [_BODY25[n] for n in _OPENPOSE18]
    rh, lh = _OPENPOSE18.index("right_hip"), _OPENPOSE18.index("left_hip")
    weights = [SURFACE_HIP_WEIGHT if "hip" in n else 1.0 for n in _OPENPOSE18]
    return KeypointFormat(
        "openpose18", _OPENPOSE18, tuple(slots), tuple(weights),
        derived=((_BODY25["mid_hip"], rh, lh, MIDHIP_WEIGHT),), surface_hips=(lh, rh),
        description="OpenPose COCO-18 body (the older OpenPose COCO model): no MidHip, no feet",
    )  # fmt: skip


def _coco17() -> KeypointFormat:
    slots, weights = _coco_body()
    return KeypointFormat(
        "coco17", _COCO17, tuple(slots), tuple(weights),
        derived=((_BODY25["neck"], 5, 6, 1.0), (_BODY25["mid_hip"], 11, 12, MIDHIP_WEIGHT)),
        surface_hips=(11, 12),
        description="COCO-17 body keypoints (MMPose 'coco'): no neck, mid-hip, feet, hands, face",
    )  # fmt: skip


def _coco_wholebody133() -> KeypointFormat:
    slots, weights = _coco_body()
    names = list(_COCO17)
    for n in _FEET:
        names.append(n)
        slots.append(_BODY25[n])
    for k in range(68):  # face-0..67 -> OpenPose face[0:68] (rows 67..134)
        names.append(f"face_{k}")
        slots.append(67 + k)
    for side, start in (("left", 25), ("right", 46)):
        for k, n in enumerate(_HAND):
            names.append(f"{side}_hand_{n}")
            slots.append(start + k)
    weights += [1.0] * (len(slots) - len(weights))
    return KeypointFormat(
        "coco_wholebody133", tuple(names), tuple(slots), tuple(weights),
        derived=((_BODY25["neck"], 5, 6, 1.0), (_BODY25["mid_hip"], 11, 12, MIDHIP_WEIGHT)),
        surface_hips=(11, 12),
        description="COCO-WholeBody 133 (RTMPose, DWPose, ViTPose whole-body): body 17, feet "
        "6, face 68, hands 2 x 21",
    )  # fmt: skip


FORMATS: dict[str, KeypointFormat] = {
    f.name: f for f in (_openpose25(), _openpose18(), _coco17(), _coco_wholebody133())
}
"""The registry: format name → :class:`KeypointFormat`."""


def get_format(name: str | KeypointFormat) -> KeypointFormat:
    """The registered format ``name`` (a :class:`KeypointFormat` is returned as is)."""
    if isinstance(name, KeypointFormat):
        return name
    try:
        return FORMATS[name]
    except KeyError:
        raise ValueError(
            f"unknown keypoint format {name!r}; known: {', '.join(FORMATS)}"
        ) from None


def detect_format(num_keypoints: int) -> KeypointFormat:
    """The format with ``num_keypoints`` keypoints per person (17, 18, 25 or 133)."""
    for f in FORMATS.values():
        if f.num_keypoints == num_keypoints:
            return f
    known = ", ".join(f"{f.name} ({f.num_keypoints})" for f in FORMATS.values())
    raise ValueError(f"{num_keypoints} keypoints per person match no known format ({known})")


def sanitize(points: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """Detector output made usable: ``(…, 3)`` rows ``(x, y, c)`` → a float64 copy and counts.

    A point with a non-finite coordinate or confidence becomes ``(0, 0, 0)`` (not detected); a
    negative confidence (OpenPose writes tiny negative values, e.g. −1e-4, for low-score face
    points) becomes 0. Returns the counts ``{"nonfinite": n, "negative_confidence": m}``.
    """
    a = np.array(points, np.float64, copy=True)
    bad = ~np.isfinite(a).all(-1)
    a[bad] = 0.0
    neg = a[..., 2] < 0
    a[..., 2] = np.where(neg, 0.0, a[..., 2])
    return a, {"nonfinite": int(bad.sum()), "negative_confidence": int(neg.sum())}


def to_openpose137(points: np.ndarray, fmt: str | KeypointFormat) -> np.ndarray:
    """Keypoints ``(…, K, 3)`` of format ``fmt`` → ``(…, 137, 3)`` OpenPose rows (BODY_25, left
    hand, right hand, face 70), weights folded into the confidence, unfilled rows zero."""
    f = get_format(fmt)
    p = np.asarray(points, np.float64)
    if p.shape[-2] != f.num_keypoints:
        raise ValueError(f"{f.name} has {f.num_keypoints} keypoints, got {p.shape[-2]}")
    out = np.zeros(p.shape[:-2] + (137, 3))
    slots = np.asarray(f.slots)
    use = slots >= 0
    out[..., slots[use], :] = p[..., use, :]
    out[..., slots[use], 2] *= np.asarray(f.weights)[use]
    for slot, i, j, w in f.derived:
        if slot in f.slots:
            continue
        ci, cj = p[..., i, 2], p[..., j, 2]
        both = (ci > 0) & (cj > 0)
        mid = 0.5 * (p[..., i, :2] + p[..., j, :2])
        out[..., slot, :2] = np.where(both[..., None], mid, 0.0)
        out[..., slot, 2] = np.where(both, np.minimum(ci, cj) * w, 0.0)
    return out


def to_targets(
    points: np.ndarray, fmt: str | KeypointFormat, use_face_contour: bool = False
) -> np.ndarray:
    """Keypoints ``(…, K, 3)`` of ``fmt`` → the ``(…, 118|135, 3)`` SMPLify-X targets."""
    from .openpose import keypoints_to_targets

    o = to_openpose137(points, fmt)
    return keypoints_to_targets(
        o[..., 0:25, :], o[..., 25:46, :], o[..., 46:67, :], o[..., 67:137, :], use_face_contour
    )


def lateral_hip_vertices(
    v_template: np.ndarray, joints: np.ndarray, drop: float = 0.04
) -> tuple[int, int]:
    """The vertex ids (left, right) where a COCO annotator would put the hips of this body.

    In the rest pose (``v_template`` ``(V, 3)``, skeleton ``joints`` with SMPL-X order: 0
    pelvis, 1 left hip, 2 right hip, 3 spine1): on each side, the most lateral vertex within
    1.5 cm of the height ``drop`` metres below the hip joint and within 5 cm of its frontal
    plane (COCO hips are surface points, lower and more lateral than the hip joints,
    REFERENCE §10). A modelling choice for synthetic detections, not a published definition.
    """
    v = np.asarray(v_template, np.float64)
    j = np.asarray(joints, np.float64)
    lat = j[1] - j[2]
    lat /= np.linalg.norm(lat)
    down = j[0] - j[3]
    down -= lat * (down @ lat)
    down /= np.linalg.norm(down)
    fwd = np.cross(lat, down)
    ids = []
    for hip, sign in ((j[1], 1.0), (j[2], -1.0)):
        p0 = hip + drop * down
        d = v - p0
        ok = (np.abs(d @ down) < 0.015) & (np.abs(d @ fwd) < 0.05) & (sign * (d @ lat) < 0.14)
        ok &= sign * (d @ lat) > 0
        if not ok.any():
            raise ValueError(
                "no vertex of this body model lies where a COCO hip is annotated (within 1.5 cm "
                f"of {drop} m below the hip joint, 5 cm of its frontal plane, outside it): "
                "a mesh this coarse cannot carry surface hips"
            )
        score = np.where(ok, sign * (d @ lat), -np.inf)
        ids.append(int(np.argmax(score)))
    return ids[0], ids[1]


def surface_targets(
    fmt: str | KeypointFormat, model: object
) -> tuple[tuple[int, ...], np.ndarray, np.ndarray, tuple[float, ...]]:
    """The SMPLify-X target rows of ``fmt`` that are fitted to surface points of ``model``
    (a :class:`jsmplx.SMPLXModel`) rather than joints: ``(rows, vertex_ids (S, 3), bary (S, 3),
    weights)`` for :func:`jsmplx._objective.with_surface_targets`. Today the surface hips
    (left, right): each the single vertex of :func:`lateral_hip_vertices` of the model's rest
    pose, weight 1 (the format's weight, :data:`SURFACE_HIP_WEIGHT`, is in the confidence).
    Empty for a format without surface points."""
    f = get_format(fmt)
    if f.surface_hips is None:
        return (), np.zeros((0, 3), np.int64), np.zeros((0, 3)), ()
    v = np.asarray(model.v_template, np.float64)
    joints = np.asarray(model.j_regressor, np.float64) @ v
    ids = lateral_hip_vertices(v, joints)
    rows = tuple(int(f.slots[k]) for k in f.surface_hips)  # body slots are target rows
    vid = np.repeat(np.asarray(ids, np.int64)[:, None], 3, axis=1)
    bary = np.tile([1.0, 0.0, 0.0], (len(rows), 1))
    return rows, vid, bary, (1.0,) * len(rows)


def format_problem(problem: object, fmt: str | KeypointFormat) -> object:
    """The :class:`jsmplx.FitProblem` for detections of ``fmt``: ``problem`` with the format's
    surface keypoints (:func:`surface_targets`) fitted to their surface points by the data
    term (the SMPLify-X GMoF reprojection term, REFERENCE §6, projecting the posed surface
    point instead of a joint). ``problem`` itself for formats without surface points (the
    OpenPose BODY_25 path, and a body mesh too coarse for :func:`lateral_hip_vertices`, with
    a warning)."""
    import warnings

    from ._objective import with_surface_targets

    try:
        rows, vid, bary, w = surface_targets(fmt, problem.model)
    except ValueError as err:  # a coarse test mesh: the hips stay unfitted, as in SMPLify-X
        warnings.warn(f"{get_format(fmt).name}: surface hips not fitted: {err}", stacklevel=2)
        return problem
    if not rows:
        return problem
    return with_surface_targets(problem, rows, vid, bary, w)


def detector_points(
    fmt: str | KeypointFormat,
    joints: np.ndarray,
    vertices: np.ndarray | None = None,
    hip_vertices: tuple[int, int] | None = None,
) -> np.ndarray:
    """3D points ``(…, K, 3)`` where a detector of ``fmt`` puts its keypoints on a body.

    ``joints`` ``(…, 144, 3)`` are the SMPL-X output joints with the face contour (REFERENCE
    §2); a keypoint that fills an OpenPose-137 row is placed at the SMPL-X point that row is
    fitted to (the inverse of the fitting map, so OpenPose synthetic frames are reproduced
    exactly). Surface hips (COCO, OpenPose COCO-18) are placed at
    ``vertices[..., hip_vertices, :]``, the points :func:`format_problem` fits them to (see
    :func:`lateral_hip_vertices`); without ``vertices`` at the SMPL-X hip joints. Points with
    no SMPL-X counterpart (OpenPose's pupils) are NaN.
    """
    from .openpose import model_joint_map

    f = get_format(fmt)
    j = np.asarray(joints, np.float64)
    jm = model_joint_map("smplx", use_face_contour=True)  # body, hands, face[17:68], face[0:17]
    row137 = np.full(137, -1)
    row137[:67] = jm[:67]
    row137[67 + 17 : 67 + 68] = jm[67:118]
    row137[67 : 67 + 17] = jm[118:135]
    out = np.full(j.shape[:-2] + (f.num_keypoints, 3), np.nan)
    for k, s in enumerate(f.slots):
        if s >= 0 and row137[s] >= 0:
            out[..., k, :] = j[..., row137[s], :]
    if f.surface_hips is not None and vertices is not None and hip_vertices is not None:
        v = np.asarray(vertices, np.float64)
        for k, vid in zip(f.surface_hips, hip_vertices, strict=True):
            out[..., k, :] = v[..., vid, :]
    return out
