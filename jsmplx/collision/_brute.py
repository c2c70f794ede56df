"""All-pairs self-collision detection: the oracle and the baseline of the BVH.

Every pair ``i < j`` is tested with the same exact separating-axis test as the BVH path, block of
rows by block of rows in a ``lax.scan`` (O(F²) work, O(block·F) memory).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._parts import SMPLX_IGNORED_PART_PAIRS, part_pair_mask
from ._tritri import triangles_intersect

__all__ = ["find_collisions_brute_force"]


@functools.partial(
    jax.jit,
    static_argnames=(
        "max_collisions",
        "ignored_part_pairs",
        "margin",
        "block",
        "box_prefilter",
        "block_capacity",
    ),
)
def find_collisions_brute_force(
    triangles: Float[Array, "F 3 3"],
    max_collisions: int,
    *,
    faces: Int[Array, "F 3"] | None = None,
    face_parts: Int[Array, " F"] | None = None,
    part_parents: Int[Array, " P"] | None = None,
    ignored_part_pairs: tuple[tuple[int, int], ...] = SMPLX_IGNORED_PART_PAIRS,
    margin: float = 0.0,
    block: int | None = None,
    box_prefilter: bool = True,
    block_capacity: int | None = None,
) -> tuple[Int[Array, "max_collisions 2"], Int[Array, ""], Bool[Array, ""]]:
    """Same contract as :func:`find_collisions`, by testing all ``F(F−1)/2`` pairs.

    Skips pairs sharing a vertex (indices of ``faces``, else identical corners) and pairs of
    forbidden parts, then applies the exact test (:func:`triangles_intersect`) to every remaining
    pair. With ``box_prefilter`` (static, default) the exact test runs only on the pairs of each
    row block whose boxes overlap, compacted to ``block_capacity`` slots (overflow reported):
    still O(F²) and the same predicate as the BVH path (box overlap, then the exact test), about
    30x faster than testing every pair exactly. Pair order differs from :func:`find_collisions`.
    """
    n_faces = triangles.shape[0]
    tri = jax.lax.stop_gradient(triangles)
    dtype = tri.dtype
    if block is None:
        budget = 1 << (20 if box_prefilter else 17)  # pairs per block
        block = max(1, min(n_faces, budget // max(n_faces, 1)))
    n_blocks = -(-n_faces // block)
    rows = n_blocks * block
    pad = rows - n_faces
    tri_rows = jnp.concatenate([tri, jnp.zeros((pad, 3, 3), dtype)])
    half = margin / 2
    lo, hi = tri.min(1) - half, tri.max(1) + half
    lo_rows = jnp.concatenate([lo, jnp.zeros((pad, 3), dtype)])
    hi_rows = jnp.concatenate([hi, jnp.zeros((pad, 3), dtype)])
    cols = jnp.arange(n_faces, dtype=jnp.int32)
    if faces is not None:
        fc = jnp.asarray(faces, jnp.int32)
        f_rows = jnp.concatenate([fc, jnp.full((pad, 3), -1, jnp.int32)])
    if face_parts is not None:
        if part_parents is None:
            raise ValueError("face_parts needs part_parents")
        allowed = part_pair_mask(part_parents, ignored_part_pairs)
        fp = jnp.asarray(face_parts, jnp.int32)
        fp_rows = jnp.concatenate([fp, jnp.zeros((pad,), jnp.int32)])
    if block_capacity is None:
        block_capacity = 64 * block

    def body(carry, k):
        out, count, overflow = carry
        i = k * block + jnp.arange(block, dtype=jnp.int32)
        ti = jax.lax.dynamic_slice_in_dim(tri_rows, k * block, block)
        keep = (cols[None, :] > i[:, None]) & (i[:, None] < n_faces)
        if faces is not None:
            fi = jax.lax.dynamic_slice_in_dim(f_rows, k * block, block)
            shared = jnp.any(fi[:, None, :, None] == fc[None, :, None, :], (-1, -2))
        else:
            same = jnp.all(ti[:, None, :, None, :] == tri[None, :, None, :, :], -1)
            shared = jnp.any(same, (-1, -2))
        keep &= ~shared
        if face_parts is not None:
            pi = jax.lax.dynamic_slice_in_dim(fp_rows, k * block, block)
            keep &= allowed[pi[:, None], fp[None, :]]
        ii = jnp.broadcast_to(i[:, None], keep.shape).reshape(-1)
        jj = jnp.broadcast_to(cols[None, :], keep.shape).reshape(-1)
        if box_prefilter:
            li = jax.lax.dynamic_slice_in_dim(lo_rows, k * block, block)
            hi_i = jax.lax.dynamic_slice_in_dim(hi_rows, k * block, block)
            box = jnp.all((li[:, None] <= hi[None]) & (lo[None] <= hi_i[:, None]), -1)
            cand = (keep & box).reshape(-1)
            slot = jnp.cumsum(cand, dtype=jnp.int32) - 1
            n_cand = jnp.sum(cand, dtype=jnp.int32)
            where = jnp.where(cand, slot, block_capacity)
            ci = jnp.zeros((block_capacity,), jnp.int32).at[where].set(ii, mode="drop")
            cj = jnp.zeros((block_capacity,), jnp.int32).at[where].set(jj, mode="drop")
            live = jnp.arange(block_capacity) < n_cand
            hit = live & triangles_intersect(tri[ci], tri[cj], margin)
            overflow |= n_cand > block_capacity
            ii, jj = ci, cj
        else:
            hit = keep & triangles_intersect(ti[:, None], tri[None, :], margin)
            hit = hit.reshape(-1)
        slot = count + jnp.cumsum(hit, dtype=jnp.int32) - 1
        where = jnp.where(hit, slot, max_collisions)
        out = out.at[where].set(jnp.stack([ii, jj], -1), mode="drop")
        return (out, count + jnp.sum(hit, dtype=jnp.int32), overflow), None

    init = (jnp.full((max_collisions, 2), -1, jnp.int32), jnp.int32(0), jnp.bool_(False))
    (out, count, overflow), _ = jax.lax.scan(body, init, jnp.arange(n_blocks, dtype=jnp.int32))
    return out, count, overflow | (count > max_collisions)
