"""Plausible random SMPL-X body poses (joints 1–21), aware of anatomical joint limits.

Poses are drawn around a handful of everyday archetypes (standing, walking, sitting, squatting,
reaching, arms raised, …), mirrored left/right at random, perturbed per joint axis and clipped to
per-axis limits given as intrinsic ZYX Euler angles in each joint's SMPL-X frame (y up, body
facing +z, the body's left at +x). Knees and elbows bend one way only, consistent with the
SMPLify-X angle prior (knee flexion is +x, left-elbow flexion −y, right-elbow flexion +y).
Pure numpy with a seed; used for synthetic data and for training the demo VPoser.
"""

from __future__ import annotations

import numpy as np

from ._rotations import host_euler_zyx

__all__ = [
    "JOINT_NAMES",
    "JOINT_LIMITS_DEG",
    "sample_body_poses",
    "sample_body_euler",
    "euler_to_axis_angle",
    "clip_to_limits",
]

JOINT_NAMES = (
    "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar",
    "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
    "right_wrist",
)  # fmt: skip

# (lo, hi) per axis (x, y, z) in degrees, for the left side and the spine; the right side is the
# mirror image (x kept, y and z negated and swapped in sign).
_LEFT_LIMITS: dict[str, tuple[tuple[float, float], ...]] = {
    # hip: flexion is −x (thigh forward), abduction +z, rotation about y
    "hip": ((-125.0, 30.0), (-40.0, 45.0), (-25.0, 50.0)),
    # knee: flexion +x only, a little twist
    "knee": ((0.0, 145.0), (-8.0, 8.0), (-4.0, 4.0)),
    # ankle: plantar flexion +x, dorsiflexion −x; inversion/eversion and twist
    "ankle": ((-25.0, 50.0), (-15.0, 15.0), (-20.0, 25.0)),
    "foot": ((-30.0, 40.0), (-5.0, 5.0), (-5.0, 5.0)),
    # spine segments: forward flexion +x, twist y, side bend z
    "spine1": ((-15.0, 35.0), (-15.0, 15.0), (-15.0, 15.0)),
    "spine2": ((-10.0, 25.0), (-12.0, 12.0), (-10.0, 10.0)),
    "spine3": ((-10.0, 20.0), (-12.0, 12.0), (-10.0, 10.0)),
    "neck": ((-30.0, 40.0), (-40.0, 40.0), (-25.0, 25.0)),
    "head": ((-25.0, 30.0), (-30.0, 30.0), (-20.0, 20.0)),
    # left collar (bone along +x): elevation +z, protraction −y
    "collar": ((-10.0, 10.0), (-20.0, 15.0), (-10.0, 30.0)),
    # left shoulder: lowering the arm −z (arm at the side ≈ −80), forward flexion −y
    "shoulder": ((-70.0, 70.0), (-110.0, 45.0), (-90.0, 75.0)),
    # left elbow: flexion −y only; forearm twist about x
    "elbow": ((-40.0, 40.0), (-150.0, 0.0), (-5.0, 5.0)),
    # left wrist: twist x, deviation y, flexion −z / extension +z
    "wrist": ((-60.0, 60.0), (-30.0, 25.0), (-75.0, 70.0)),
}

_KIND = (
    "hip", "hip", "spine1", "knee", "knee", "spine2", "ankle", "ankle", "spine3", "foot", "foot",
    "neck", "collar", "collar", "head", "shoulder", "shoulder", "elbow", "elbow", "wrist", "wrist",
)  # fmt: skip
_RIGHT = {n for n in JOINT_NAMES if n.startswith("right_")}


def _limits_table() -> np.ndarray:
    lim = np.zeros((21, 3, 2))
    for j, name in enumerate(JOINT_NAMES):
        lo_hi = np.array(_LEFT_LIMITS[_KIND[j]])
        if name in _RIGHT:
            # mirror through the x = 0 plane: rotation (x, y, z) → (x, −y, −z)
            lo_hi = lo_hi.copy()
            lo_hi[1:] = -lo_hi[1:, ::-1]
        lim[j] = lo_hi
    return lim


JOINT_LIMITS_DEG: np.ndarray = _limits_table()
"""(21, 3, 2) per-joint (x, y, z) Euler limits in degrees, intrinsic ZYX composition."""

_J = {n: i for i, n in enumerate(JOINT_NAMES)}

# Archetypes: {joint: (x, y, z)} in degrees for the *left* side convention; unspecified = 0.
# Right-side entries are written in their own frame.
_ARCHETYPES: tuple[dict[str, tuple[float, float, float]], ...] = (
    # standing, arms at the side
    {"left_shoulder": (0, 0, -75), "right_shoulder": (0, 0, 75),
     "left_elbow": (0, -10, 0), "right_elbow": (0, 10, 0)},
    # walking mid-stride
    {"left_hip": (-25, 0, 3), "right_hip": (15, 0, -3), "right_knee": (35, 0, 0),
     "left_knee": (10, 0, 0), "left_shoulder": (0, 20, -75), "right_shoulder": (0, 20, 75),
     "left_elbow": (0, -25, 0), "right_elbow": (0, 30, 0)},
    # running
    {"left_hip": (-60, 0, 5), "right_hip": (20, 0, -5), "left_knee": (70, 0, 0),
     "right_knee": (100, 0, 0), "left_ankle": (15, 0, 0), "spine1": (10, 0, 0),
     "left_shoulder": (0, 40, -70), "right_shoulder": (0, -45, 70),
     "left_elbow": (0, -90, 0), "right_elbow": (0, 90, 0)},
    # sitting on a chair
    {"left_hip": (-90, 0, 5), "right_hip": (-90, 0, -5), "left_knee": (90, 0, 0),
     "right_knee": (90, 0, 0), "left_shoulder": (0, -20, -70), "right_shoulder": (0, 20, 70),
     "left_elbow": (0, -60, 0), "right_elbow": (0, 60, 0), "spine1": (5, 0, 0)},
    # deep squat
    {"left_hip": (-115, -5, 15), "right_hip": (-115, 5, -15), "left_knee": (135, 0, 0),
     "right_knee": (135, 0, 0), "left_ankle": (-20, 0, 0), "right_ankle": (-20, 0, 0),
     "spine1": (25, 0, 0), "spine2": (10, 0, 0), "left_shoulder": (0, -60, -50),
     "right_shoulder": (0, 60, 50), "left_elbow": (0, -30, 0), "right_elbow": (0, 30, 0)},
    # T-pose / arms out
    {"left_shoulder": (0, 0, 0), "right_shoulder": (0, 0, 0)},
    # arms raised overhead
    {"left_shoulder": (0, 0, 60), "right_shoulder": (0, 0, -60), "left_collar": (0, 0, 15),
     "right_collar": (0, 0, -15), "neck": (-10, 0, 0)},
    # reaching forward with both arms, bending
    {"left_shoulder": (0, -85, -10), "right_shoulder": (0, 85, 10), "spine1": (25, 0, 0),
     "spine2": (15, 0, 0), "left_hip": (-30, 0, 0), "right_hip": (-30, 0, 0),
     "left_elbow": (0, -15, 0), "right_elbow": (0, 15, 0)},
    # standing on one leg, knee raised
    {"left_hip": (-85, 0, 5), "left_knee": (100, 0, 0), "left_shoulder": (0, 0, -40),
     "right_shoulder": (0, 0, 40), "left_ankle": (20, 0, 0)},
    # hands on hips
    {"left_shoulder": (0, 20, -55), "right_shoulder": (0, -20, 55), "left_elbow": (0, -100, 0),
     "right_elbow": (0, 100, 0), "left_wrist": (0, 0, 20), "right_wrist": (0, 0, -20)},
    # kneeling on one knee
    {"left_hip": (-90, 0, 5), "left_knee": (90, 0, 0), "right_hip": (0, 0, -5),
     "right_knee": (95, 0, 0), "right_ankle": (40, 0, 0), "right_foot": (-30, 0, 0),
     "left_shoulder": (0, -10, -70), "right_shoulder": (0, 10, 70)},
    # looking around, arms crossed
    {"neck": (0, 30, 0), "head": (0, 20, 0), "left_shoulder": (0, -45, -60),
     "right_shoulder": (0, 45, 60), "left_elbow": (0, -120, 0), "right_elbow": (0, 120, 0)},
)  # fmt: skip


def _archetype_table() -> np.ndarray:
    table = np.zeros((len(_ARCHETYPES), 21, 3))
    for a, arche in enumerate(_ARCHETYPES):
        for name, xyz in arche.items():
            table[a, _J[name]] = xyz
    return table


_ARCHE_DEG = _archetype_table()
_MIRROR = np.array([_J[n.replace("left_", "§").replace("right_", "left_").replace("§", "right_")]
                    for n in JOINT_NAMES])  # fmt: skip


def clip_to_limits(euler_deg: np.ndarray) -> np.ndarray:
    """Clip (…, 21, 3) Euler angles (degrees, x y z) to :data:`JOINT_LIMITS_DEG`."""
    return np.clip(euler_deg, JOINT_LIMITS_DEG[..., 0], JOINT_LIMITS_DEG[..., 1])


def euler_to_axis_angle(euler_deg: np.ndarray) -> np.ndarray:
    """(…, 3) Euler angles in degrees (x, y, z; intrinsic ZYX, ``R = Rz·Ry·Rx``) → axis-angle."""
    # intrinsic ZYX: R = Rz(z) · Ry(y) · Rx(x), in numpy (scipy.spatial costs 0.2–0.4 s to
    # import; the same values bit for bit, tests/test_rotations.py)
    return host_euler_zyx(np.asarray(euler_deg).reshape(-1, 3)).reshape(np.shape(euler_deg))


def sample_body_poses(
    n: int, seed: int | np.random.Generator = 0, *, plausibility: float = 0.7
) -> np.ndarray:
    """``n`` random body poses as (n, 63) axis-angle (float64), joints 1–21 of SMPL-X.

    The axis-angle form of :func:`sample_body_euler` (same arguments, same draws).
    """
    return euler_to_axis_angle(sample_body_euler(n, seed, plausibility=plausibility)).reshape(n, 63)


def sample_body_euler(
    n: int, seed: int | np.random.Generator = 0, *, plausibility: float = 0.7
) -> np.ndarray:
    """``n`` random body poses as (n, 21, 3) per-joint Euler angles in degrees (x, y, z of an
    intrinsic ZYX rotation ``Rz·Ry·Rx``), each within :data:`JOINT_LIMITS_DEG`.

    ``plausibility`` ∈ [0, 1] sets how typical the poses are: at 1 they stay close to the
    everyday archetypes (small per-axis noise, 8 % of each joint's range); at 0 every axis is
    uniform within its anatomical limit (each axis independently, so combinations can be
    odd, but never beyond a limit). In between, the noise grows and a growing fraction of
    samples is drawn uniformly. Every sample lies within :data:`JOINT_LIMITS_DEG`.
    """
    if not 0.0 <= plausibility <= 1.0:
        raise ValueError(f"plausibility must be in [0, 1], got {plausibility}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    lo, hi = JOINT_LIMITS_DEG[..., 0], JOINT_LIMITS_DEG[..., 1]
    span = hi - lo

    base = _ARCHE_DEG[rng.integers(0, len(_ARCHE_DEG), size=n)]
    # mirror half of the archetypes: swap left/right joints and negate their y and z
    flip = rng.random(n) < 0.5
    mirrored = base[:, _MIRROR] * np.array([1.0, -1.0, -1.0])
    base = np.where(flip[:, None, None], mirrored, base)
    # a random whole-pose blend toward a second archetype adds variety between the modes
    other = _ARCHE_DEG[rng.integers(0, len(_ARCHE_DEG), size=n)]
    w = rng.random((n, 1, 1)) * 0.4 * rng.integers(0, 2, size=(n, 1, 1))
    base = (1 - w) * base + w * other

    noise_frac = 0.08 + 0.30 * (1.0 - plausibility)
    euler = base + rng.normal(size=base.shape) * noise_frac * span
    euler = clip_to_limits(euler)
    # a fraction of fully uniform samples within the limits
    uniform = rng.random(n) < (1.0 - plausibility) ** 2
    euler_u = lo + rng.random(base.shape) * span
    return np.where(uniform[:, None, None], euler_u, euler)
