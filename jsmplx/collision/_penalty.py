"""Conical distance-field penetration penalty of SMPLify-X (supplementary §2, eq. (1)–(4)).

Every triangle of a colliding pair carries a cone of height σ below its circumcircle; vertices of
the other triangle inside that cone are pushed out. Differentiable in the vertices through the
circumcentres, circumradii, normals and the cone field; zero-area triangles carry no cone.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

__all__ = ["penetration_penalty", "cone_field"]


def _dot(a: Array, b: Array) -> Array:
    return jnp.sum(a * b, -1)


def _safe_sqrt(x: Array) -> Array:
    """``sqrt(x)`` with value and gradient 0 at ``x <= 0``."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1)), 0)


def _circumcircle(tri: Float[Array, "*b 3 3"]):
    """Circumcentre o, circumradius r, unit normal n of each triangle, and a mask of the valid ones.

    With ``α = a − c`` and ``β = b − c``: ``o = c + ((|α|²β − |β|²α) × (α × β)) / (2|α × β|²)`` and
    ``r = |α| |β| |α − β| / (2|α × β|)``, ``n = (α × β) / |α × β|`` (the orientation of
    ``(b − a) × (c − a)``). A triangle is degenerate when ``|α × β| ≤ ε |α| |β|`` (ε the machine
    epsilon): its outputs are finite placeholders with zero gradient and ``valid`` is false.

    Evaluated scale-free, on ``α/s`` and ``β/s`` with ``s² = |α|² + |β|²``, and with the
    ``|α × β|²`` of ``o`` split as ``(α × β)/|α × β|`` times ``1/|α × β|``: the reverse pass then
    divides by ``|α × β|²`` of a unit-size triangle, not by ``|α × β|⁴`` of a millimetre one,
    which overflows float32 for slivers of millimetre triangles (``sin ∠ ≲ 10⁻³``) and turned
    finite penalties into non-finite gradients.
    """
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    al = a - c
    be = b - c
    s2 = _dot(al, al) + _dot(be, be)
    sized = s2 > 0
    s = jnp.sqrt(jnp.where(sized, s2, 1))
    al = al / s[..., None]
    be = be / s[..., None]
    cr = jnp.cross(al, be)
    sq = _dot(cr, cr)
    aa, bb = _dot(al, al), _dot(be, be)
    d = al - be
    cc = _dot(d, d)
    eps = jnp.finfo(tri.dtype).eps
    valid = sized & (sq > (eps * eps) * aa * bb)
    area2 = jnp.sqrt(jnp.where(valid, sq, 1))  # |α × β| of the unit-size triangle
    n = cr / area2[..., None]
    o = c + s[..., None] * jnp.cross(aa[..., None] * be - bb[..., None] * al, n) / (
        2 * area2[..., None]
    )
    r = s * jnp.sqrt(jnp.where(valid, aa * bb * cc, 1)) / (2 * area2)
    return o, r, n, valid


def _upsilon(x: Array, sigma: float, penalize_outside: bool) -> Array:
    """Eq. (3): linear for ``x ≤ −σ``, quadratic (C¹ at ±σ) on ``(−σ, σ)``, 0 for ``x ≥ σ``.

    With ``penalize_outside=False`` the quadratic branch is cut at 0 (as the reference's
    ``repulsion_intensity``): points on the outer side of the receiver (``x ≥ 0``) are not pushed.
    """
    quad = -(1 - 2 * sigma) / (4 * sigma**2) * x**2 - x / (2 * sigma) + (3 - 2 * sigma) / 4
    upper = sigma if penalize_outside else 0.0
    return jnp.where(x <= -sigma, -x + 1 - sigma, jnp.where(x < upper, quad, 0))


def cone_field(
    receivers: Float[Array, "*b 3 3"],
    points: Float[Array, "*b N 3"],
    sigma: float = 1e-4,
    penalize_outside: bool = True,
) -> Float[Array, "*b N"]:
    """Ψ of eq. (4): ``((1 − Φ(v)) Υ(x))²`` where ``Φ(v) < 1``, else 0, for points v.

    For receiver ``f_s`` (circumcentre o, circumradius r, unit normal n): ``x = n·(v − o)`` and
    eq. (2) ``Φ(v) = |(v − o) − x n| / (r − (r/σ) x)``, the distance to the cone axis relative to
    the cone radius at height x; Υ is eq. (3) (:func:`_upsilon`). Where the cone radius is not
    positive (``x ≥ σ``) Ψ is 0, as is Ψ of a degenerate receiver. Safe to differentiate.
    """
    o, r, n, valid = _circumcircle(receivers)
    rel = points - o[..., None, :]
    x = _dot(rel, n[..., None, :])
    d = rel - x[..., None] * n[..., None, :]
    radial = _safe_sqrt(_dot(d, d))
    den = r[..., None] * (1 - x / sigma)
    open_ = den > 0
    phi = radial / jnp.where(open_, den, 1)
    inside = valid[..., None] & open_ & (phi < 1)
    core = (1 - phi) * _upsilon(x, sigma, penalize_outside)
    return jnp.where(inside, core**2, 0)


def penetration_penalty(
    triangles: Float[Array, "F 3 3"],
    pairs: Int[Array, "K 2"],
    sigma: float = 1e-4,
    penalize_outside: bool = True,
) -> Float[Array, ""]:
    """Collision energy E_C of eq. (1), summed over the pairs of one mesh.

    ``E_C = Σ_(s,t) [Σ_(v ∈ f_t) Ψ_(f_s)(v)² + Σ_(v ∈ f_s) Ψ_(f_t)(v)²]`` with Ψ of eq. (4)
    (:func:`cone_field`); each triangle of a pair acts once as receiver and once as intruder.
    Rows of ``pairs`` with a negative index (padding) contribute 0 and get zero gradient.
    ``penalize_outside`` has the meaning of torch-mesh-isect's ``DistanceFieldPenetrationLoss``:
    when False, Υ is cut to 0 for ``x ≥ 0``, so points on the outer side of a receiver are not
    pushed. Unlike that code, the cone geometry of both triangles is differentiated (not detached),
    and Υ has no ``linear_max`` cut-off. ``sigma`` and ``penalize_outside`` are static.
    Differentiable in ``triangles``; vmappable.
    """
    live = jnp.all(pairs >= 0, -1)
    idx = jnp.where(live[:, None], pairs, 0)
    ts = triangles[idx[:, 0]]
    tt = triangles[idx[:, 1]]
    psi_st = cone_field(ts, tt, sigma, penalize_outside)  # vertices of f_t in the cone of f_s
    psi_ts = cone_field(tt, ts, sigma, penalize_outside)
    per_pair = jnp.sum(psi_st**2 + psi_ts**2, -1)
    return jnp.sum(jnp.where(live, per_pair, 0))
