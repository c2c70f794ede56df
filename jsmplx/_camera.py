"""The pinhole camera of SMPLify-X and the initial guess of its translation.

Points in the body frame are moved into the camera frame by ``X_c = R X + t`` (``R`` = I in
SMPLify-X) and projected by ``x = f · X_c / Z_c + c`` with one focal length ``f`` for both axes
(default 5000 px) and the principal point ``c`` at the image centre; image ``y`` points down.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["project", "estimate_depth", "TORSO_EDGES", "CAMERA_INIT_TARGETS"]

#: OpenPose BODY_25 edges used to guess the depth: (LShoulder, LHip), (RShoulder, RHip).
TORSO_EDGES: tuple[tuple[int, int], ...] = ((5, 12), (2, 9))
#: OpenPose targets of the camera stage: RHip, LHip, RShoulder, LShoulder.
CAMERA_INIT_TARGETS: tuple[int, ...] = (9, 12, 2, 5)


def project(
    points: Float[Array, "N 3"],
    focal_length: Float[Array, ""] | float,
    center: Float[Array, " 2"],
    translation: Float[Array, " 3"],
    rotation: Float[Array, "3 3"] | None = None,
) -> Float[Array, "N 2"]:
    """Perspective projection ``x = f · (R X + t)_{xy} / (R X + t)_z + c``.

    The depth is clamped at 1e-6 so points that cross the image plane give large but finite
    values (and gradients) instead of infinities.
    """
    pc = points if rotation is None else points @ rotation.T
    pc = pc + translation
    z = pc[:, 2:3]
    z = jnp.where(jnp.abs(z) < 1e-6, jnp.where(z < 0, -1e-6, 1e-6), z)
    return focal_length * pc[:, :2] / z + center


def estimate_depth(
    joints_3d: Float[Array, "25 3"],
    keypoints_2d: Float[Array, "25 2"],
    confidence: Float[Array, " 25"],
    focal_length: Float[Array, ""] | float,
    default: float = 10.0,
) -> Float[Array, ""]:
    """Depth guess ``t_z = f · mean |ΔX_3D| / mean |Δx_2D|`` over the torso edges.

    ``joints_3d`` are the model's BODY_25 joints in the mean pose, ``keypoints_2d`` the
    detections (SMPLify-X §3, camera initialisation). Edges whose end points were not detected
    are left out; without any edge (or with a degenerate 2D length) the ``default`` is returned.
    """
    l3, l2, w = [], [], []
    for a, b in TORSO_EDGES:
        l3.append(jnp.linalg.norm(joints_3d[a] - joints_3d[b]))
        d2 = keypoints_2d[a] - keypoints_2d[b]
        l2.append(jnp.sqrt(jnp.sum(d2 * d2) + 1e-12))
        w.append(((confidence[a] > 0) & (confidence[b] > 0)).astype(joints_3d.dtype))
    l3, l2, w = jnp.stack(l3), jnp.stack(l2), jnp.stack(w)
    n = jnp.sum(w)
    h3 = jnp.sum(w * l3) / jnp.maximum(n, 1.0)
    h2 = jnp.sum(w * l2) / jnp.maximum(n, 1.0)
    ok = (n > 0) & (h2 > 1e-3)
    return jnp.where(ok, focal_length * h3 / jnp.where(ok, h2, 1.0), default)
