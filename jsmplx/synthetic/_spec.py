"""Named anthropometric parameters of the procedural body and the skeleton they define.

A :class:`BodySpec` holds a handful of lengths (metres) and girth factors of an adult of about
1.70 m. :func:`build_design` turns it into a :class:`Design`: the 55 SMPL-X joints in the rest
pose and axes (y up, facing +z, the body's left on +x, arms out), the named surface points the
rest of the generator needs (finger tips, toes, heels, face points) and, for every joint, the
"bone" frame used to carry a shape change to the surface.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BodySpec", "Design", "build_design", "JOINT_NAMES", "PARENTS", "SHAPE_TRAITS", "GENDER_SPECS",
]  # fmt: skip

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye", "right_eye",
    *[f"left_{f}{i}" for f in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)],
    *[f"right_{f}{i}" for f in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)],
)  # fmt: skip

PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
)  # fmt: skip

FINGERS: tuple[str, ...] = ("index", "middle", "pinky", "ring", "thumb")

#: Floor height of the rest body: the default pelvis joint then sits at y ≈ -0.35 m, where the
#: official SMPL-X template has it.
FLOOR_Y = -1.28


@dataclass(frozen=True)
class BodySpec:
    """Named anthropometric parameters of the procedural body (metres, or unitless factors).

    Lengths are those of the 1.70 m reference adult; ``stature`` then scales the whole body
    isometrically about the floor point under the pelvis, so the other entries keep their
    meaning as proportions. The girth factors scale cross-sections about the bones.
    """

    stature: float = 1.70  #: standing height, floor to vertex of the head
    leg_length: float = 0.86  #: hip joint height above the floor
    torso_length: float = 0.515  #: pelvis joint to neck joint (vertical)
    shoulder_width: float = 0.35  #: distance between the two shoulder joints
    hip_width: float = 0.17  #: distance between the two hip joints
    arm_length: float = 0.505  #: shoulder joint to wrist joint
    girth: float = 1.0  #: cross-section factor of trunk and limbs (body mass)
    chest_depth: float = 1.0  #: front-back factor of the chest and upper-arm bulk
    belly: float = 1.0  #: front-back factor of the abdomen
    head_size: float = 1.0  #: isotropic factor of the head about the head joint


#: Shape traits of the population model: (field of BodySpec, one standard deviation).
#: A trait coefficient of 1 moves the field by this much (see ``_shape.shape_directions``).
SHAPE_TRAITS: tuple[tuple[str, float], ...] = (
    ("stature", 0.07),
    ("girth", 0.10),
    ("leg_length", 0.025),
    ("torso_length", 0.02),
    ("arm_length", 0.02),
    ("shoulder_width", 0.02),
    ("hip_width", 0.015),
    ("chest_depth", 0.08),
    ("head_size", 0.04),
    ("belly", 0.15),
)


@dataclass(frozen=True)
class Design:
    """Skeleton and landmarks of one :class:`BodySpec`, in model coordinates (metres).

    ``joints`` are the 55 SMPL-X joints; ``points`` named surface or construction points;
    ``bones`` maps a joint index to ``(start, end, radial)``: the segment whose similarity
    carries the joint's skin region under a shape change and the radial scale (x, y, z) of the
    cross-section about it; ``radius`` holds the girth-scaled radii the implicit surface uses.
    """

    spec: BodySpec
    joints: np.ndarray
    points: dict[str, np.ndarray]
    bones: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]
    scale: float
    g_trunk: float
    g_limb: float

    def joint(self, name: str) -> np.ndarray:
        """Rest position of the joint called ``name``."""
        return self.joints[JOINT_NAMES.index(name)]


def _v(*xs: float) -> np.ndarray:
    return np.array(xs, dtype=np.float64)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# Finger layout of the left hand relative to the wrist (palm down, fingers along +x, thumb to +z):
# knuckle offset, spread angle towards +z (degrees), segment lengths, radius at knuckle and tip.
_FINGER_LAYOUT: dict[str, tuple[tuple[float, float, float], float, tuple[float, ...], float, float]]
_FINGER_LAYOUT = {
    "index": ((0.093, -0.002, 0.033), 7.0, (0.042, 0.025, 0.021), 0.0085, 0.0072),
    "middle": ((0.097, -0.002, 0.011), 2.0, (0.046, 0.028, 0.022), 0.0088, 0.0074),
    "ring": ((0.093, -0.002, -0.011), -3.5, (0.043, 0.027, 0.021), 0.0083, 0.0070),
    "pinky": ((0.085, -0.002, -0.032), -9.0, (0.034, 0.021, 0.019), 0.0073, 0.0062),
}
_THUMB_BASE = (0.020, -0.010, 0.025)
_THUMB_DIRS = ((0.75, -0.25, 0.62), (0.85, -0.20, 0.45))
_THUMB_LENGTHS = (0.042, 0.032, 0.026)

# Toes of the left foot: lateral offset from the ankle (x), root z, tip z, radius.
_TOES = (
    (-0.027, 0.100, 0.160, 0.0135),
    (-0.005, 0.100, 0.154, 0.0095),
    (0.011, 0.098, 0.146, 0.0088),
    (0.025, 0.094, 0.136, 0.0082),
    (0.038, 0.088, 0.123, 0.0078),
)


def build_design(spec: BodySpec | None = None) -> Design:
    """Skeleton, named points and bone frames of ``spec`` (see :class:`Design`).

    Everything is first laid out for a 1.70 m adult in floor coordinates (the floor at y = 0),
    then scaled by ``stature / 1.70`` about the floor point and moved to the model frame, where
    the floor is at ``FLOOR_Y``.
    """
    ref = BodySpec()
    spec = ref if spec is None else spec
    s = spec.stature / ref.stature
    gt, gl = spec.girth, spec.girth**0.8  # limbs thicken a little less than the trunk
    P: dict[str, np.ndarray] = {}
    J = np.zeros((55, 3))

    def setj(name: str, p: np.ndarray) -> None:
        J[JOINT_NAMES.index(name)] = p

    leg = spec.leg_length
    hip_y = leg
    pelvis_y = hip_y + 0.07 * leg / ref.leg_length
    torso = spec.torso_length / ref.torso_length
    head_dy = 0.0  # vertical shift of everything above the neck relative to the reference
    setj("pelvis", _v(0, pelvis_y, 0.0))
    setj("spine1", _v(0, pelvis_y + 0.11 * torso, -0.01))
    setj("spine2", _v(0, pelvis_y + 0.245 * torso, -0.005))
    setj("spine3", _v(0, pelvis_y + 0.30 * torso, 0.0))
    neck_y = pelvis_y + spec.torso_length
    setj("neck", _v(0, neck_y, -0.02))
    head_dy = neck_y - 1.445
    hs = spec.head_size
    head = _v(0, 1.51 + head_dy, -0.01)
    setj("head", head)

    def hd(x: float, y: float, z: float) -> np.ndarray:
        """A head point given in reference floor coordinates, scaled about the head joint."""
        return head + hs * (_v(x, y + head_dy, z) - _v(0, 1.51 + head_dy, -0.01))

    setj("jaw", hd(0, 1.545, 0.012))
    setj("left_eye", hd(0.032, 1.59, 0.064))
    setj("right_eye", hd(-0.032, 1.59, 0.064))
    P["head_top"] = hd(0, 1.70, -0.01)

    sw = spec.shoulder_width / 2
    sh_y = neck_y - 0.07
    arm = spec.arm_length / ref.arm_length
    hw = spec.hip_width / 2
    for side, sx in (("left", 1.0), ("right", -1.0)):
        setj(f"{side}_hip", _v(sx * hw, hip_y, 0.0))
        setj(f"{side}_knee", _v(sx * (hw + 0.015), 0.49 * leg / ref.leg_length, 0.005))
        ankle = _v(sx * (hw + 0.02), 0.08, -0.015)
        setj(f"{side}_ankle", ankle)
        setj(f"{side}_foot", _v(sx * (hw + 0.025), 0.025, 0.10))
        P[f"{side}_heel"] = _v(sx * (hw + 0.02), 0.035, -0.055)
        P[f"{side}_sole"] = _v(sx * (hw + 0.025), 0.03, 0.04)
        for t, (dx, z0, z1, r) in enumerate(_TOES):
            x = sx * (hw + 0.02 + dx)
            P[f"{side}_toe{t}_root"] = _v(x, 0.022, z0)
            P[f"{side}_toe{t}_tip"] = _v(x, 0.012 + 0.6 * r, z1)
            P[f"{side}_toe{t}_r"] = _v(r, 0, 0)
        setj(f"{side}_collar", _v(sx * 0.075, sh_y - 0.005, -0.01))
        shoulder = _v(sx * sw, sh_y, -0.015)
        setj(f"{side}_shoulder", shoulder)
        elbow = shoulder + _v(sx * 0.26 * arm, -0.005, -0.01)
        setj(f"{side}_elbow", elbow)
        wrist = elbow + _v(sx * 0.245 * arm, 0.0, 0.01)
        setj(f"{side}_wrist", wrist)
        mirror = _v(sx, 1.0, 1.0)
        for f, (off, spread, lens, r0, r1) in _FINGER_LAYOUT.items():
            d = mirror * (_rot_y(-spread) @ _v(1.0, 0.0, 0.0))
            p = wrist + mirror * _v(*off)
            P[f"{side}_{f}_r"] = _v(r0, r1, 0)
            for i, ln in enumerate(lens):
                if i < 3:
                    setj(f"{side}_{f}{i + 1}", p)
                p = p + ln * d
            P[f"{side}_{f}_tip"] = p
            P[f"{side}_{f}_dir"] = d
        p = wrist + mirror * _v(*_THUMB_BASE)
        setj(f"{side}_thumb1", p)
        d0, d1 = mirror * _unit(_v(*_THUMB_DIRS[0])), mirror * _unit(_v(*_THUMB_DIRS[1]))
        p = p + _THUMB_LENGTHS[0] * d0
        setj(f"{side}_thumb2", p)
        p = p + _THUMB_LENGTHS[1] * d1
        setj(f"{side}_thumb3", p)
        P[f"{side}_thumb_tip"] = p + _THUMB_LENGTHS[2] * d1
        P[f"{side}_thumb_dir"] = d1
        P[f"{side}_thumb_r"] = _v(0.0105, 0.0082, 0)
        P[f"{side}_hand_center"] = wrist + mirror * _v(0.05, -0.002, 0.0)
        P[f"{side}_hand"] = wrist + mirror * _v(0.085, -0.002, 0.0)  # SMPL's hand joint
        big, small = P[f"{side}_toe0_tip"], P[f"{side}_toe4_tip"]
        P[f"{side}_toe_end"] = 0.5 * (big + small)

    # Isotropic stature scaling about the floor point under the pelvis, then to model frame.
    def place(p: np.ndarray) -> np.ndarray:
        q = p * s
        return q + _v(0.0, FLOOR_Y, 0.0)

    J = np.stack([place(j) for j in J])
    P = {k: (v * s if k.endswith("_r") else place(v)) if not k.endswith("_dir") else v
         for k, v in P.items()}  # fmt: skip

    bones: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    idx = JOINT_NAMES.index

    def bone(j: str, end: np.ndarray, radial: tuple[float, float, float]) -> None:
        bones[idx(j)] = (J[idx(j)], end, s * np.asarray(radial, dtype=np.float64))

    hwr = spec.hip_width / ref.hip_width
    bone("pelvis", J[idx("spine1")], (gt * hwr**0.5, 1.0, gt))
    bone("spine1", J[idx("spine2")], (gt, 1.0, gt * spec.belly))
    bone("spine2", J[idx("spine3")], (gt, 1.0, gt * spec.belly**0.5 * spec.chest_depth**0.5))
    bone("spine3", J[idx("neck")], (gt, 1.0, gt * spec.chest_depth))
    bone("neck", J[idx("head")], (gt**0.5, 1.0, gt**0.5))
    for j in ("head", "jaw", "left_eye", "right_eye"):
        bones[idx(j)] = (J[idx("head")], P["head_top"], s * np.full(3, hs))
    for side in ("left", "right"):
        bone(f"{side}_hip", J[idx(f"{side}_knee")], (gl, gl, gl))
        bone(f"{side}_knee", J[idx(f"{side}_ankle")], (gl, gl, gl))
        bone(f"{side}_ankle", J[idx(f"{side}_foot")], (1.0, 1.0, 1.0))
        bone(f"{side}_foot", P[f"{side}_toe_end"], (1.0, 1.0, 1.0))
        bone(f"{side}_collar", J[idx(f"{side}_shoulder")], (gt, gt, gt * spec.chest_depth))
        cd = spec.chest_depth**0.5
        bone(f"{side}_shoulder", J[idx(f"{side}_elbow")], (gl * cd, gl * cd, gl * cd))
        bone(f"{side}_elbow", J[idx(f"{side}_wrist")], (gl, gl, gl))
        bone(f"{side}_wrist", J[idx(f"{side}_middle1")], (1.0, 1.0, 1.0))
        for f in FINGERS:
            for i in (1, 2, 3):
                end = J[idx(f"{side}_{f}{i + 1}")] if i < 3 else P[f"{side}_{f}_tip"]
                bone(f"{side}_{f}{i}", end, (1.0, 1.0, 1.0))
    return Design(spec=spec, joints=J, points=P, bones=bones, scale=s, g_trunk=gt, g_limb=gl)


def perturbed(spec: BodySpec, field: str, delta: float) -> BodySpec:
    """``spec`` with one named field moved by ``delta``."""
    return dataclasses.replace(spec, **{field: getattr(spec, field) + delta})


#: Mean bodies of the gendered procedural models (SMPLX_MALE / SMPLX_FEMALE). The differences
#: are the usual sex differences of adult anthropometry, as proportions of the 1.70 m frame
#: (``stature`` then scales the whole body): the male body is taller, with broader shoulders,
#: narrower hips, a deeper chest, longer arms and a larger girth; the female body is shorter,
#: with narrow shoulders, wide hips, a fuller chest front and slightly longer legs relative to
#: the trunk. Values are designed, not estimated from a population.
GENDER_SPECS: dict[str, BodySpec] = {
    "neutral": BodySpec(),
    "male": BodySpec(
        stature=1.78, leg_length=0.85, torso_length=0.535, shoulder_width=0.42,
        hip_width=0.148, arm_length=0.535, girth=1.15, chest_depth=1.06, belly=0.95,
        head_size=1.01,
    ),
    "female": BodySpec(
        stature=1.63, leg_length=0.875, torso_length=0.495, shoulder_width=0.30,
        hip_width=0.22, arm_length=0.48, girth=0.88, chest_depth=1.30, belly=1.0,
        head_size=0.98,
    ),
}  # fmt: skip
