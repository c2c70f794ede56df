"""Rotation conversions used by the body model, VPoser and the fitting code.

Axis-angle <-> matrix (Rodrigues' formula), the 6D representation of Zhou et al. (2019) as
VPoser reads it, and matrix -> axis-angle through a quaternion (the four-case method of
torchgeometry, which VPoser's published decoder uses). Every function is pure, works on any
leading batch shape and is safe to differentiate at its singular points.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "rodrigues",
    "matrix_to_axis_angle",
    "sixd_to_matrix",
    "matrix_to_quaternion",
    "quaternion_to_axis_angle",
    "skew",
]

_SMALL = 1e-12


def skew(v: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Cross-product matrix ``[v]_x`` with ``[v]_x u = v × u``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def rodrigues(axis_angle: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rotation matrix of an axis-angle vector by Rodrigues' formula.

    ``R = I + (sin θ / θ) K + ((1 − cos θ) / θ²) K²`` with ``K = [r]_x`` and ``θ = |r|``
    (step 4 of the SMPL-X forward pass). The two coefficients are evaluated by their Taylor
    series for small ``θ``, on a *safe* ``θ²`` (the jaxlie pattern), so values and gradients are
    finite and exact at ``θ = 0``.
    """
    theta2 = jnp.sum(axis_angle * axis_angle, axis=-1)
    small = theta2 < 1e-8
    safe2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    k = skew(axis_angle)
    eye = jnp.eye(3, dtype=axis_angle.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def sixd_to_matrix(x: Float[Array, "... 6"]) -> Float[Array, "... 3 3"]:
    """6D rotation representation -> matrix, in VPoser's convention.

    The six numbers are read as a 3×2 matrix in row-major order, so the two columns are
    ``a = x[0, 2, 4]`` and ``b = x[1, 3, 5]``; Gram–Schmidt gives ``b1 = a/|a|``,
    ``b2 = normalise(b − (b1·b) b1)``, ``b3 = b1 × b2``, and ``R = [b1 b2 b3]`` (columns).
    Norms are clamped at 1e-12 like ``torch.nn.functional.normalize``.
    """
    a = x[..., 0::2]
    b = x[..., 1::2]
    b1 = a / jnp.maximum(_safe_norm(a), 1e-12)[..., None]
    c = b - jnp.sum(b1 * b, axis=-1, keepdims=True) * b1
    b2 = c / jnp.maximum(_safe_norm(c), 1e-12)[..., None]
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def _safe_norm(v: Float[Array, "*batch 3"]) -> Float[Array, "*batch"]:
    sq = jnp.sum(v * v, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def matrix_to_quaternion(
    rotation: Float[Array, "... 3 3"], eps: float = 1e-6
) -> Float[Array, "... 4"]:
    """Rotation matrix -> unit quaternion ``(w, x, y, z)`` by the four-case method.

    The case is chosen, as torchgeometry does, from the diagonal of ``Rᵀ``: the largest of
    ``1 + t00 − t11 − t22``, ``1 − t00 + t11 − t22``, ``1 − t00 − t11 + t22`` and
    ``1 + t00 + t11 + t22`` is (approximately) the one whose square root is taken, so the
    division is always by a quantity bounded away from zero for a proper rotation.
    """
    t = jnp.swapaxes(rotation, -1, -2)
    t00, t01, t02 = t[..., 0, 0], t[..., 0, 1], t[..., 0, 2]
    t10, t11, t12 = t[..., 1, 0], t[..., 1, 1], t[..., 1, 2]
    t20, t21, t22 = t[..., 2, 0], t[..., 2, 1], t[..., 2, 2]

    m0 = 1 + t00 - t11 - t22
    q0 = jnp.stack([t12 - t21, m0, t01 + t10, t20 + t02], -1)
    m1 = 1 - t00 + t11 - t22
    q1 = jnp.stack([t20 - t02, t01 + t10, m1, t12 + t21], -1)
    m2 = 1 - t00 - t11 + t22
    q2 = jnp.stack([t01 - t10, t20 + t02, t12 + t21, m2], -1)
    m3 = 1 + t00 + t11 + t22
    q3 = jnp.stack([m3, t12 - t21, t20 - t02, t01 - t10], -1)

    d2 = t22 < eps
    d0_d1 = t00 > t11
    d0_nd1 = t00 < -t11
    c0 = d2 & d0_d1
    c1 = d2 & ~d0_d1
    c2 = ~d2 & d0_nd1
    q = jnp.where(c0[..., None], q0, jnp.where(c1[..., None], q1, jnp.where(c2[..., None], q2, q3)))
    m = jnp.where(c0, m0, jnp.where(c1, m1, jnp.where(c2, m2, m3)))
    m = jnp.maximum(m, 1e-20)
    return 0.5 * q / jnp.sqrt(m)[..., None]


def quaternion_to_axis_angle(q: Float[Array, "... 4"]) -> Float[Array, "... 3"]:
    """Unit quaternion ``(w, x, y, z)`` -> axis-angle, angle in ``[0, π]``.

    ``θ = 2 atan2(|v|, w)`` taken on the hemisphere ``w ≥ 0``; the vector part is scaled by
    ``θ / sin(θ/2)``, replaced by its limit 2 where ``|v|`` vanishes (safe gradient).
    """
    v = q[..., 1:]
    w = q[..., 0]
    s2 = jnp.sum(v * v, axis=-1)
    pos = s2 > 0
    s = jnp.sqrt(jnp.where(pos, s2, 1.0))
    two_theta = 2.0 * jnp.where(w < 0.0, jnp.arctan2(-s, -w), jnp.arctan2(s, w))
    k = jnp.where(pos, two_theta / s, 2.0)
    return v * k[..., None]


def matrix_to_axis_angle(rotation: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    """Rotation matrix -> axis-angle through :func:`matrix_to_quaternion` (robust near π)."""
    return quaternion_to_axis_angle(matrix_to_quaternion(rotation))


def axis_rotation(axis: int, angle: float) -> np.ndarray:
    """Host-side (numpy) 3×3 rotation by ``angle`` (rad) about coordinate axis ``axis``
    (0: x, 1: y, 2: z), right-handed; used to pose synthetic bodies and motions."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


# Host-side (numpy, float64) quaternion helpers for set-up code: the starting orientations of
# the search and the archetype poses. They follow ``scipy.spatial.transform.Rotation``'s
# conventions and arithmetic step for step (``tests/test_rotations.py`` checks equality bit for
# bit), so that the fits do not import scipy.spatial (0.2–0.4 s per process).


def host_quaternion(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` of axis-angle ``rotvec`` (…, 3):
    ``(sin(θ/2)/θ · rotvec, cos(θ/2))``, θ = ‖rotvec‖, with the Taylor series
    ``1/2 − θ²/48 + θ⁴/3840`` of ``sin(θ/2)/θ`` at θ ≤ 1e-3."""
    v = np.asarray(rotvec, np.float64)
    angle = np.linalg.norm(v, axis=-1)
    small = angle <= 1e-3
    a2 = angle * angle
    safe = np.where(small, 1.0, angle)
    scale = np.where(small, 0.5 - a2 / 48 + a2 * a2 / 3840, np.sin(angle / 2) / safe)
    return np.concatenate([scale[..., None] * v, np.cos(angle / 2)[..., None]], axis=-1)


def host_quaternion_product(p: np.ndarray, q: np.ndarray, normalise: bool = True) -> np.ndarray:
    """Hamilton product ``p ∘ q`` of ``(x, y, z, w)`` quaternions: the rotation ``q`` followed
    by ``p`` (matrix ``R(p) · R(q)``), divided by its norm unless ``normalise`` is False."""
    cross = np.cross(p[..., :3], q[..., :3])
    vec = [p[..., 3] * q[..., i] + q[..., 3] * p[..., i] + cross[..., i] for i in range(3)]
    w = p[..., 3] * q[..., 3]
    for i in range(3):  # subtracted in this order, as scipy does
        w = w - p[..., i] * q[..., i]
    out = np.stack([*vec, w], axis=-1)
    return out / np.sqrt(np.sum(out * out, axis=-1))[..., None] if normalise else out


def host_axis_angle(quaternion: np.ndarray) -> np.ndarray:
    """Axis-angle (…, 3) of a unit quaternion ``(x, y, z, w)``, angle in ``[0, π]``: the sign
    with ``w > 0`` (at ``w = 0`` the first non-zero of x, y, z positive), θ = 2 atan2(‖v‖, w),
    ``v · θ/sin(θ/2)`` with the Taylor series ``2 + θ²/12 + 7θ⁴/2880`` at θ ≤ 1e-3."""
    q = np.asarray(quaternion, np.float64)
    x, y, z, w = (q[..., i] for i in range(4))
    flip = (w < 0) | ((w == 0) & ((x < 0) | ((x == 0) & ((y < 0) | ((y == 0) & (z < 0))))))
    q = np.where(flip[..., None], -q, q)
    angle = 2 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), q[..., 3])
    small = angle <= 1e-3
    a2 = angle * angle
    scale = np.where(small, 2 + a2 / 12 + 7 * a2 * a2 / 2880, angle / (np.sin(angle / 2) + small))
    return scale[..., None] * q[..., :3]


def host_euler_zyx(euler_deg: np.ndarray) -> np.ndarray:
    """Axis-angle (…, 3) of intrinsic ZYX Euler angles in degrees, given as (x, y, z):
    ``R = Rz(z) · Ry(y) · Rx(x)``, the elementary quaternions composed in that order."""
    rad = np.asarray(euler_deg, np.float64) * (np.pi / 180.0)

    def elementary(axis: int) -> np.ndarray:
        q = np.zeros((*rad.shape[:-1], 4))
        q[..., 3] = np.cos(rad[..., axis] / 2.0)
        q[..., axis] = np.sin(rad[..., axis] / 2.0)
        return q

    q = elementary(2)
    for axis in (1, 0):
        q = host_quaternion_product(q, elementary(axis), normalise=False)
    return host_axis_angle(q)
