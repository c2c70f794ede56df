"""Exact triangle–triangle overlap test by separating axes.

Two closed triangles are disjoint iff some direction separates their projections. For triangles
the candidate directions are the two face normals, the nine edge–edge cross products (facets of
the Minkowski difference when it is three-dimensional) and the twelve normal–edge cross products
``n_i × e`` (its edge normals when both triangles lie in one plane, or one of them is a segment).
All 23 are tested at once; a zero axis projects everything to 0 and never separates, so degenerate
axes (parallel edges, zero-area faces) are harmless.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ._fold import fold

__all__ = ["triangles_intersect"]


def _cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis, broadcasting (cheaper to fuse than ``jnp.cross``)."""
    return jnp.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        -1,
    )


def _dot(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def triangles_intersect(
    t1: Float[Array, "*batch 3 3"],
    t2: Float[Array, "*batch 3 3"],
    margin: float | ArrayLike = 0.0,
) -> Bool[Array, "*batch"]:
    """Whether the closed triangles ``t1`` and ``t2`` intersect (touching counts).

    Separating-axis theorem (Gottschalk, Lin & Manocha 1996, Sec. 4, extended with the in-plane
    axes ``n × e`` for coplanar and degenerate triangles). Coordinates are first taken relative to
    a vertex of ``t1`` to limit rounding. With ``margin > 0`` an axis ``a`` separates only when
    the gap exceeds ``margin·|a|``: the result is then a superset of the pairs closer than
    ``margin``. Pure and elementwise over the leading batch axes.
    """
    shape = jnp.broadcast_shapes(t1.shape, t2.shape)
    t1, t2 = jnp.broadcast_to(t1, shape), jnp.broadcast_to(t2, shape)
    origin = t1[..., :1, :]
    p = t1 - origin
    q = t2 - origin
    ep = p[..., (1, 2, 0), :] - p  # (..., 3, 3) edges of t1
    eq = q[..., (1, 2, 0), :] - q
    n1 = _cross(ep[..., 0, :], ep[..., 1, :])
    n2 = _cross(eq[..., 0, :], eq[..., 1, :])
    ee = _cross(ep[..., :, None, :], eq[..., None, :, :])  # (..., 3, 3, 3)
    ee = ee.reshape(ee.shape[:-3] + (9, 3))
    edges = jnp.concatenate([ep, eq], -2)  # (..., 6, 3)
    ne = _cross(jnp.stack([n1, n2], -2)[..., :, None, :], edges[..., None, :, :])
    ne = ne.reshape(ne.shape[:-3] + (12, 3))
    axes = jnp.concatenate([n1[..., None, :], n2[..., None, :], ee, ne], -2)  # (..., 23, 3)
    pp = _dot(axes[..., :, None, :], p[..., None, :, :])  # (..., 23, 3)
    qq = _dot(axes[..., :, None, :], q[..., None, :, :])
    pmin, pmax = fold(jnp.minimum, pp, -1), fold(jnp.maximum, pp, -1)
    qmin, qmax = fold(jnp.minimum, qq, -1), fold(jnp.maximum, qq, -1)
    if isinstance(margin, int | float) and margin == 0:
        sep = (pmax < qmin) | (qmax < pmin)
    else:
        slack = jnp.asarray(margin, pp.dtype) * jnp.sqrt(_dot(axes, axes))
        sep = (pmax + slack < qmin) | (qmax + slack < pmin)
    return ~jnp.any(sep, -1)
