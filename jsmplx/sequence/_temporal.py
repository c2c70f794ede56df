"""Temporal terms of the sequence objective: smoothness of joints, poses and translation.

For a window of ``W`` frames, with ``Δx_t = x_{t+1} − x_t`` and ``Δ²x_t = x_{t+1} − 2x_t +
x_{t−1}`` (first and second finite differences along time):

``E_T = λ_v² Σ_t ‖ΔJ̃_t‖² + λ_a² Σ_t ‖Δ²J_t‖² + λ_p² Σ_t ‖Δθ_t‖² + λ_τ² Σ_t ‖Δ²τ_t‖²``

with ``J`` the 3D skeleton joints in the camera frame (metres), ``J̃ = J − J_root`` the
root-relative joints (so walking at constant speed costs nothing in the velocity term), ``θ``
the articulated pose (63-D body axis-angle, hand PCA, jaw, eyes, expression) and ``τ`` the
translation. The acceleration terms vanish for motion at constant velocity. Every λ is a leaf
of :class:`TemporalWeights`.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["TemporalWeights", "default_temporal_weights", "difference", "temporal_terms"]


class TemporalWeights(eqx.Module):
    """The λ of the temporal terms (each enters squared, like the SMPLify-X L2 priors).

    ``joint_velocity`` (root-relative joints, m/frame), ``joint_acceleration`` (camera-frame
    joints, m/frame²), ``pose_velocity`` (rad/frame), ``transl_acceleration`` (m/frame²).
    """

    joint_velocity: Float[Array, ""]
    joint_acceleration: Float[Array, ""]
    pose_velocity: Float[Array, ""]
    transl_acceleration: Float[Array, ""]


def default_temporal_weights(
    joint_velocity: float = 0.0,
    joint_acceleration: float = 300.0,
    pose_velocity: float = 10.0,
    transl_acceleration: float = 300.0,
    dtype: Any = jnp.float32,
) -> TemporalWeights:
    """Temporal weights; the defaults are the values chosen by ``benchmarks/sequence.py
    --sweep`` (benchmarks/RESULTS.md, "Video"): the best PA-MPJPE of the grid, 0.2 mm from the
    per-frame fit, with a 12× lower acceleration error; larger weights lower the acceleration
    error a little more and cost PA-MPJPE."""
    return TemporalWeights(
        joint_velocity=jnp.asarray(joint_velocity, dtype),
        joint_acceleration=jnp.asarray(joint_acceleration, dtype),
        pose_velocity=jnp.asarray(pose_velocity, dtype),
        transl_acceleration=jnp.asarray(transl_acceleration, dtype),
    )


def difference(x: Float[Array, "T ..."], order: int) -> Float[Array, "Tn ..."]:
    """Finite difference of ``order`` 1 (``x_{t+1} − x_t``) or 2 (``x_{t+1} − 2x_t + x_{t−1}``)
    along the leading (time) axis; ``T − order`` rows."""
    if order == 1:
        return x[1:] - x[:-1]
    if order == 2:
        return x[2:] - 2.0 * x[1:-1] + x[:-2]
    raise ValueError(f"order must be 1 or 2, got {order}")


def temporal_terms(
    joints: Float[Array, "T N 3"],
    pose: Float[Array, "T P"],
    transl: Float[Array, "T 3"],
    w: TemporalWeights,
) -> dict[str, Float[Array, ""]]:
    """The weighted temporal terms ``E_T`` of the module docstring, one entry per term.

    ``joints[:, 0]`` is the root (pelvis). Pure and differentiable; ``T ≥ 3``.
    """
    rel = joints - joints[:, :1]
    return {
        "joint_velocity": jnp.square(w.joint_velocity) * jnp.sum(jnp.square(difference(rel, 1))),
        "joint_acceleration": jnp.square(w.joint_acceleration)
        * jnp.sum(jnp.square(difference(joints, 2))),
        "pose_velocity": jnp.square(w.pose_velocity) * jnp.sum(jnp.square(difference(pose, 1))),
        "transl_acceleration": jnp.square(w.transl_acceleration)
        * jnp.sum(jnp.square(difference(transl, 2))),
    }
