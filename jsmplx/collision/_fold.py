"""Reductions over a short static axis written as elementwise operations."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
from jaxtyping import Array

__all__ = ["fold"]


def fold(op: Callable[[Array, Array], Array], x: Array, axis: int) -> Array:
    """``op`` folded over the entries of a short static ``axis`` of ``x`` (a triangle's 3
    corners, a node's 2 children, a triangle's 3 projections), in index order.

    The same values as the reduction for ``min``, ``max``, ``&`` and ``|``; for ``+`` the sum
    in index order. Written as elementwise operations, XLA:CPU fuses them into their
    neighbours' loops, where a reduction over an axis of 2 or 3 runs as a kernel of its own at
    several times the cost (``benchmarks/RESULTS.md``, "A fixed leaf order for the collision
    tree": about 10 % of a detection).
    """
    axis = axis % x.ndim
    parts = [jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
    return functools.reduce(op, parts)
