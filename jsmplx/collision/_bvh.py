"""Self-collision detection of one triangle mesh by a linear BVH, built and traversed in ``jit``.

Triangles are ordered by the 30-bit Morton code of their centroids (Karras 2012, Sec. 3); an
*implicit complete* binary tree sits on the sorted order (node i of level l covers leaves
``[i·2^(D-l), (i+1)·2^(D-l))``, depth ``D = ⌈log2 F⌉``), so its boxes are reshape-and-reduce of the
level below. A level-synchronous dual-tree self-traversal keeps the overlapping node pairs
``(a ≤ b)`` of each level in a fixed-capacity buffer, compacted by a cumulative sum. Surviving leaf
pairs go through the exact separating-axis test (:mod:`._tritri`). For a mesh that deforms with
a skeleton, a :class:`LeafTree` (:func:`leaf_tree`) fixes the leaf order once, from the rest pose
and the body parts, and a detection only refits the boxes.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._fold import fold
from ._parts import SMPLX_IGNORED_PART_PAIRS, _mask_bits, part_pair_bits, part_pair_mask
from ._tritri import triangles_intersect

__all__ = [
    "morton_codes",
    "morton_order",
    "find_collisions",
    "level_capacities",
    "LeafTree",
    "leaf_tree",
]

_MORTON_BITS = 10  # per axis: 30-bit codes
_LOOP_CAPACITY = 1024  # levels with buffers up to this size share one loop body


def _expand_bits(v: Array, xp: Any = jnp) -> Array:
    """Spread the low 10 bits of ``v`` so that two zero bits follow each (Karras 2012, Sec. 3)."""
    v = (v * xp.uint32(0x00010001)) & xp.uint32(0xFF0000FF)
    v = (v * xp.uint32(0x00000101)) & xp.uint32(0x0F00F00F)
    v = (v * xp.uint32(0x00000011)) & xp.uint32(0xC30C30C3)
    v = (v * xp.uint32(0x00000005)) & xp.uint32(0x49249249)
    return v


def morton_codes(points: Float[Array, "N 3"]) -> Int[Array, " N"]:
    """30-bit Morton codes of ``points`` quantised to a 1024³ grid over their bounding box.

    Karras 2012, Sec. 3 ("Morton codes"): each coordinate is normalised into the box of all
    points, scaled to ``[0, 1023]``, and the bits interleaved (bit k of x, y, z goes to bit
    3k+2, 3k+1, 3k). A flat box axis maps to 0. Returns ``uint32``.
    """
    return _morton_codes(points, jnp)


def _morton_codes(points: Any, xp: Any) -> Any:
    """:func:`morton_codes` with the array module ``xp`` (jax.numpy traced, numpy on the host)."""
    lo = points.min(0)
    hi = points.max(0)
    ext = hi - lo
    scale = xp.where(ext > 0, 1.0 / xp.where(ext > 0, ext, 1.0), 0.0).astype(points.dtype)
    grid = (1 << _MORTON_BITS) - 1
    q = xp.clip(xp.floor((points - lo) * scale * (grid + 1)), 0, grid).astype(xp.uint32)
    bits = [_expand_bits(q[:, k], xp) for k in range(3)]
    return (bits[0] << xp.uint32(2)) | (bits[1] << xp.uint32(1)) | bits[2]


def _mask_levels(leaf_masks: Any, depth: int) -> list:
    """Part masks of the implicit tree's levels ``0 … depth`` (root first) from the leaves'
    masks: a node's are its two children's, or-ed (numpy or jax.numpy arrays)."""
    levels = [leaf_masks]
    for lvl in range(depth - 1, -1, -1):
        kids = levels[-1].reshape(1 << lvl, 2, -1)
        levels.append(kids[:, 0] | kids[:, 1])
    return levels[::-1]


def _padded(rows: Any, pad: int, fill: Any, xp: Any) -> Any:
    """``rows`` followed by ``pad`` rows of ``fill`` (the empty leaves of the implicit tree)."""
    return xp.concatenate([rows, xp.full((pad, *rows.shape[1:]), fill, rows.dtype)])


def morton_order(codes: Int[Array, " N"]) -> Int[Array, " N"]:
    """Stable sorting permutation of 30-bit ``codes`` (ties in index order).

    LSD radix passes of single-operand ``uint32`` sorts: each key packs a chunk of the code above
    the element's current position (``⌈log2 N⌉`` bits), so one pass is a stable sort by that
    chunk. On XLA:CPU a one-operand integer sort is ~5x faster than a key–value sort; two passes
    cover 30 bits for N ≤ 2^17.
    """
    n = codes.shape[0]
    k = max(1, math.ceil(math.log2(max(n, 2))))
    if k > 28:
        raise ValueError(f"too many triangles for 32-bit sort keys: {n}")
    field = 32 - k
    pos_mask = jnp.uint32((1 << k) - 1)
    iota = jnp.arange(n, dtype=jnp.uint32)
    perm = iota
    for p in range(-(-30 // field)):
        chunk = (codes[perm] >> jnp.uint32(p * field)) & jnp.uint32((1 << field) - 1)
        key = jax.lax.sort((chunk << jnp.uint32(k)) | iota)
        perm = perm[key & pos_mask]
    return perm.astype(jnp.int32)


class LeafTree(NamedTuple):
    """A fixed leaf order for the implicit tree of :func:`find_collisions`, with what depends
    only on it: the refit form of the BVH for a mesh that deforms (van den Bergen 1997, "Efficient
    collision detection of complex deformable models using AABB trees", Sec. 4: keep the tree,
    recompute its boxes). Built once on the host by :func:`leaf_tree`.

    ``order``: face ``order[i]`` is leaf i. ``corners``: the vertex indices of the leaves,
    padded to ``2^D`` rows with -1. ``masks``: per level ``0 … D`` the part masks
    ``[own | partner]`` of its nodes, shape ``(2^l, 2W)`` ``uint32`` (:func:`part_pair_bits` of
    the leaves, or-ed up the tree); empty without part filtering.
    """

    order: Int[Array, " F"]
    corners: Int[Array, "L 3"]
    masks: tuple[Array, ...]


def _kinematic_rank(parents: np.ndarray) -> np.ndarray:
    """Rank of each part in a depth-first walk of its kinematic tree (children in index
    order): a limb's parts are consecutive, pelvis–thigh–shin–foot, shoulder–arm–hand–fingers."""
    n = len(parents)
    kids: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for j, p in enumerate(parents):
        (kids[int(p)] if 0 <= p < n else roots).append(j)
    walk: list[int] = []
    stack = roots[::-1]
    while stack:
        j = stack.pop()
        walk.append(j)
        stack.extend(kids[j][::-1])
    rank = np.full(n, n, np.int64)
    rank[np.asarray(walk, np.int64)] = np.arange(len(walk))
    return rank


def leaf_tree(
    faces: np.ndarray,
    rest_vertices: np.ndarray,
    face_parts: np.ndarray | None = None,
    part_parents: np.ndarray | None = None,
    ignored_part_pairs: tuple[tuple[int, int], ...] = SMPLX_IGNORED_PART_PAIRS,
) -> LeafTree:
    """The :class:`LeafTree` of a mesh whose triangles move with a skeleton (host-side, outside
    ``jit``; once per mesh topology).

    Leaves are ordered by body part, the parts in depth-first order of the kinematic tree of
    ``part_parents``, and within a part by the Morton code of the face centroids in
    ``rest_vertices`` (then by index). A part moves nearly rigidly, so the subtrees over its
    faces stay compact in every pose, and kinematic neighbours share the subtrees above them.
    On the official-size procedural body in 32 random poses this tree kept 3,763 node pairs on
    the mean at level 13 where a Morton tree rebuilt for each pose kept 7,654, and found the
    same pairs (``benchmarks/RESULTS.md``, "A fixed leaf order for the collision tree").
    Without parts the order is the rest pose's Morton order and no masks are kept.
    """
    faces = np.asarray(faces, np.int64)
    v = np.asarray(rest_vertices, np.float64)
    n_faces = faces.shape[0]
    depth = max(0, math.ceil(math.log2(max(n_faces, 1))))
    pad = (1 << depth) - n_faces
    # in numpy: eager JAX operations would each compile a program at start-up (1.3 s)
    codes = _morton_codes(v[faces].mean(1).astype(np.float32), np)
    keys: tuple[np.ndarray, ...] = (np.arange(n_faces), codes)
    masks: tuple[np.ndarray, ...] = ()
    if face_parts is not None:
        if part_parents is None:
            raise ValueError("face_parts needs part_parents")
        parts = np.asarray(face_parts, np.int64)
        keys += (_kinematic_rank(np.asarray(part_parents, np.int64))[parts],)
    order = np.lexsort(keys)
    if face_parts is not None:
        bits = part_pair_bits(np.asarray(part_parents), ignored_part_pairs)
        masks = tuple(_mask_levels(_padded(bits[parts[order]], pad, 0, np), depth))
    corners = _padded(faces[order].astype(np.int32), pad, -1, np)
    return jax.device_put(LeafTree(order.astype(np.int32), corners, masks))


def level_capacities(
    n_faces: int, node_capacity: int, max_pairs: int | None, max_candidates: int
) -> tuple[int, ...]:
    """Static capacities of the pair buffers of levels ``0 … D`` of the implicit tree.

    Level ``l < D`` holds ``min(node_capacity · 2^l, max_pairs)`` node pairs: the overlapping
    pairs of a surface grow like the number of nodes, not its square, and with part filtering
    they stop growing near the leaves, where the ceiling ``max_pairs`` saves most of the work.
    Never more than the ``2^l (2^l + 1) / 2`` pairs that exist. The leaf level holds
    ``max_candidates`` triangle pairs (those that reach the exact test).
    """
    depth = max(0, math.ceil(math.log2(max(n_faces, 1))))
    ceiling = max_pairs if max_pairs is not None else 1 << 62
    caps = [
        min(node_capacity << lvl, ceiling, (1 << lvl) * ((1 << lvl) + 1) // 2)
        for lvl in range(depth)
    ]
    return (*caps, max_candidates)


def _prefix_sum(x: Int[Array, " N"], block: int = 64) -> Int[Array, " N"]:
    """Inclusive prefix sum of small non-negative integers (flags, counts) by blocked matmuls.

    About 25% faster on CPU than ``jnp.cumsum`` (an associative scan there) at the traversal's
    sizes: blocks of 64 times an upper-triangular ones matrix give the in-block sums and the block
    totals are prefixed the same way, recursively. Exact while sums stay below 2^24
    (float32 integers); they are bounded by the buffer sizes, far below that.
    """
    n = x.shape[0]
    if n <= block:
        return (x.astype(jnp.float32) @ jnp.triu(jnp.ones((n, n), jnp.float32))).astype(jnp.int32)
    rows = -(-n // block)
    y = jnp.zeros((rows * block,), jnp.float32).at[:n].set(x.astype(jnp.float32))
    inner = (y.reshape(rows, block) @ jnp.triu(jnp.ones((block, block), jnp.float32))).astype(
        jnp.int32
    )
    totals = inner[:, -1]
    before = _prefix_sum(totals, block) - totals
    return (inner + before[:, None]).reshape(-1)[:n]


def _compact(keep: Bool[Array, " N"], capacity: int, *values: Array) -> tuple[Array, ...]:
    """Stream compaction by cumulative sum: the kept entries first, in order; returns the total."""
    slot = _prefix_sum(keep.astype(jnp.int32)) - 1
    total = jnp.sum(keep, dtype=jnp.int32)
    where = jnp.where(keep, slot, capacity)
    out = tuple(
        jnp.zeros((capacity,) + v.shape[1:], v.dtype).at[where].set(v, mode="drop") for v in values
    )
    return (*out, total)


def _detect(
    triangles: Float[Array, "F 3 3"],
    max_collisions: int,
    faces: Int[Array, "F 3"] | None,
    face_parts: Int[Array, " F"] | None,
    part_parents: Int[Array, " P"] | None,
    ignored_part_pairs: tuple[tuple[int, int], ...],
    margin: float,
    node_capacity: int,
    max_pairs: int | None,
    max_candidates: int | None,
    part_bits: Int[Array, "P W2"] | None = None,
    tree: LeafTree | None = None,
):
    """Body of :func:`find_collisions`; also returns the per-level pair counts (for benchmarks)."""
    n_faces = triangles.shape[0]
    depth = max(0, math.ceil(math.log2(max(n_faces, 1))))
    n_leaves = 1 << depth
    if max_candidates is None:
        max_candidates = 2 * n_leaves
    caps = level_capacities(n_faces, node_capacity, max_pairs, max_candidates)
    empty_pairs = jnp.full((max_collisions, 2), -1, jnp.int32)
    if n_faces < 2:
        return empty_pairs, jnp.int32(0), jnp.bool_(False), jnp.zeros((depth + 1,), jnp.int32)

    dtype = triangles.dtype
    tri = jax.lax.stop_gradient(triangles)
    if tree is not None:
        if any(a is not None for a in (faces, face_parts, part_parents, part_bits)):
            raise ValueError("tree replaces faces, face_parts, part_parents and part_bits")
        if tree.order.shape != (n_faces,) or tree.corners.shape != (n_leaves, 3):
            raise ValueError(f"tree is for {tree.order.shape[0]} faces, not {n_faces}")
        if len(tree.masks) not in (0, depth + 1):
            raise ValueError(f"tree has {len(tree.masks)} mask levels, not {depth + 1}")
        order = tree.order  # Step 1 done once, on the host (leaf_tree)
    else:
        # Step 1 (Karras 2012, Sec. 3): Morton codes of the centroids, sorted.
        order = morton_order(morton_codes(fold(jnp.add, tri, 1) / 3))
    tri_s = tri[order]
    # Step 2: leaf boxes [lo, hi] (inflated by margin/2, so boxes within `margin` overlap),
    # padded to 2^D with empty boxes (+inf, -inf) that overlap nothing; the boxes of level l are
    # the reshape-and-reduce of level l + 1.
    half = jnp.asarray(margin / 2, dtype)
    pad = n_leaves - n_faces
    lo = _padded(fold(jnp.minimum, tri_s, 1) - half, pad, jnp.inf, jnp)
    hi = _padded(fold(jnp.maximum, tri_s, 1) + half, pad, -jnp.inf, jnp)
    boxes = [jnp.concatenate([lo, hi], -1)]
    for lvl in range(depth - 1, -1, -1):
        kids = boxes[-1].reshape(1 << lvl, 2, 6)
        boxes.append(jnp.concatenate(
            [fold(jnp.minimum, kids[:, :, :3], 1), fold(jnp.maximum, kids[:, :, 3:], 1)], -1
        ))
    boxes = boxes[::-1]

    # Part masks [own | partner]: bits of the parts under a node, and of the parts that any of
    # them may collide with; a node pair can hold an allowed face pair iff partner_a & own_b.
    use_parts = face_parts is not None or (tree is not None and len(tree.masks) > 0)
    if part_bits is not None and face_parts is None:
        raise ValueError("part_bits needs face_parts")
    if tree is not None and use_parts:
        masks = list(tree.masks)
        n_words = masks[0].shape[1] // 2
    elif use_parts:
        if part_bits is not None:  # built on the host (part_pair_bits)
            bits = jnp.asarray(part_bits, jnp.uint32)
            if bits.ndim != 2 or bits.shape[1] % 2:
                raise ValueError(f"part_bits must have shape (P, 2W), got {bits.shape}")
        elif part_parents is None:
            raise ValueError("face_parts needs part_parents")
        else:
            bits = _mask_bits(part_pair_mask(part_parents, ignored_part_pairs), jnp)
        n_words = bits.shape[1] // 2
        fp = jnp.asarray(face_parts, jnp.int32)[order]
        masks = _mask_levels(_padded(bits[fp], pad, 0, jnp), depth)

    if tree is not None:
        corners = tree.corners
    elif faces is not None:
        corners = _padded(jnp.asarray(faces, jnp.int32)[order], pad, -1, jnp)
    else:  # identical corner positions stand for shared vertices
        corners = _padded(tri_s, pad, jnp.nan, jnp)

    # Step 3: level-synchronous dual-tree self-traversal over node pairs (a <= b). A pair of
    # level l expands into the 2 x 2 pairs of its children, gathered once per parent.
    first = jnp.array([[True, True], [True, True]])
    self_inner = jnp.array([[True, True], [False, True]])  # (a, a) -> 3 child pairs
    self_leaf = jnp.array([[False, True], [False, False]])  # a triangle is not its own pair
    di = jnp.array([[0, 0], [1, 1]], jnp.int32)
    dj = jnp.array([[0, 1], [0, 1]], jnp.int32)

    def expand(ab, n, kid_boxes, kid_masks, base, capacity, leaf):
        """Children pairs of the live pairs ``ab[:n]`` that may hold a collision, compacted."""
        a, b = ab[:, 0], ab[:, 1]
        live = jnp.arange(ab.shape[0]) < n
        same = self_leaf if leaf else self_inner
        keep = live[:, None, None] & jnp.where((a == b)[:, None, None], same, first)
        ka, kb = kid_boxes[a][:, :, None], kid_boxes[b][:, None, :]
        keep &= jnp.all((ka[..., :3] <= kb[..., 3:]) & (kb[..., :3] <= ka[..., 3:]), -1)
        if use_parts:
            ma, mb = kid_masks[a][:, :, None, n_words:], kid_masks[b][:, None, :, :n_words]
            keep &= jnp.any((ma & mb) != 0, -1)
        if leaf:  # pairs sharing a vertex are skipped
            kid_corners = corners.reshape((n_leaves // 2, 2) + corners.shape[1:])
            va, vb = kid_corners[a], kid_corners[b]
            if faces is not None or tree is not None:
                eq = va[:, :, None, :, None] == vb[:, None, :, None, :]
            else:
                eq = jnp.all(va[:, :, None, :, None] == vb[:, None, :, None, :], -1)
            keep &= ~jnp.any(eq, (-1, -2))
        cand = jnp.stack(
            [
                jnp.broadcast_to(2 * a[:, None, None] + base + di, keep.shape),
                jnp.broadcast_to(2 * b[:, None, None] + base + dj, keep.shape),
            ],
            -1,
        )
        ab, total = _compact(keep.reshape(-1), capacity, cand.reshape(-1, 2))
        return ab, total

    # The first levels, whose buffers are small, run as one `fori_loop` at the largest of their
    # capacities over heap-numbered nodes (children of h are 2h+1, 2h+2): one compiled body
    # instead of one per level, for a negligible amount of extra work.
    top = max([lvl for lvl in range(depth) if caps[lvl] <= _LOOP_CAPACITY] or [0])
    top_cap = caps[top]
    heap_boxes = jnp.concatenate(boxes[: top + 1])
    heap_masks = jnp.concatenate(masks[: top + 1]) if use_parts else None

    def top_level(step, carry):
        ab, n, overflow, counts = carry
        kid_masks = heap_masks[1:].reshape(-1, 2, heap_masks.shape[1]) if use_parts else None
        ab, total = expand(ab, n, heap_boxes[1:].reshape(-1, 2, 6), kid_masks, 1, top_cap, False)
        return (
            ab,
            jnp.minimum(total, top_cap),
            overflow | (total > top_cap),
            counts.at[step].set(total),
        )

    counts = jnp.zeros((depth + 1,), jnp.int32).at[0].set(1)
    ab = jnp.zeros((top_cap, 2), jnp.int32)
    carry = (ab, jnp.int32(1), jnp.bool_(False), counts)
    carry = jax.lax.fori_loop(1, top + 1, top_level, carry)
    ab, n, overflow, counts = carry
    ab = ab - ((1 << top) - 1)  # heap numbers -> numbers within level `top`
    for lvl in range(top, depth):
        child = lvl + 1
        kid_boxes = boxes[child].reshape(1 << lvl, 2, 6)
        kid_masks = masks[child].reshape(1 << lvl, 2, -1) if use_parts else None
        ab, total = expand(ab, n, kid_boxes, kid_masks, 0, caps[child], child == depth)
        overflow |= total > caps[child]
        n = jnp.minimum(total, caps[child])
        counts = counts.at[child].set(total)
    a, b = ab[:, 0], ab[:, 1]

    # Step 4: exact triangle–triangle test of the candidate leaf pairs, compacted to the output.
    live = jnp.arange(a.shape[0]) < n
    hit = live & triangles_intersect(tri_s[a], tri_s[b], margin)
    ia, ib = order[a], order[b]
    pairs = jnp.stack([jnp.minimum(ia, ib), jnp.maximum(ia, ib)], -1)
    (pairs, count) = _compact(hit, max_collisions, pairs)
    pairs = jnp.where(jnp.arange(max_collisions)[:, None] < count, pairs, -1)
    overflow |= count > max_collisions
    return pairs, count, overflow, counts


@functools.partial(
    jax.jit,
    static_argnames=(
        "max_collisions",
        "ignored_part_pairs",
        "margin",
        "node_capacity",
        "max_pairs",
        "max_candidates",
    ),
)
def find_collisions(
    triangles: Float[Array, "F 3 3"],
    max_collisions: int,
    *,
    faces: Int[Array, "F 3"] | None = None,
    face_parts: Int[Array, " F"] | None = None,
    part_parents: Int[Array, " P"] | None = None,
    ignored_part_pairs: tuple[tuple[int, int], ...] = SMPLX_IGNORED_PART_PAIRS,
    margin: float = 0.0,
    node_capacity: int = 8,
    max_pairs: int | None = None,
    max_candidates: int | None = None,
    part_bits: Int[Array, "P W2"] | None = None,
    tree: LeafTree | None = None,
) -> tuple[Int[Array, "max_collisions 2"], Int[Array, ""], Bool[Array, ""]]:
    """Intersecting triangle pairs of one mesh (no gradient): ``pairs, count, overflow``.

    Steps (REFERENCE §7, Karras 2012 Sec. 3–4 with an implicit tree in place of the radix tree):
    (1) Morton codes of the centroids, sorted; (2) boxes of an implicit complete binary tree of
    static depth ``⌈log2 F⌉`` over the sorted triangles; (3) level-synchronous dual-tree
    self-traversal keeping the overlapping node pairs, with pairs that share a vertex and pairs of
    forbidden body parts dropped before compaction; (4) exact separating-axis test.

    Args:
        triangles: corner coordinates of the posed mesh (traced).
        max_collisions: static size of ``pairs``.
        faces: vertex indices; pairs sharing an index are skipped. Without it, pairs sharing an
            identical corner position are skipped.
        face_parts, part_parents: body part of each face and parent of each part (traced); with
            them, pairs on the same part, on parent/child parts or on ``ignored_part_pairs``
            (static) are never reported (:func:`part_pair_mask`), and are pruned inside the tree.
        margin: static; boxes are inflated so that triangles closer than ``margin`` become
            candidates, and the exact test accepts gaps up to ``margin`` (pairs to reuse while the
            mesh moves a little, e.g. inside a line search).
        node_capacity, max_pairs: static; level l keeps at most
            ``min(node_capacity·2^l, max_pairs)`` node pairs (:func:`level_capacities`;
            no ceiling by default).
        max_candidates: static; leaf pairs passed to the exact test (default ``2^(D+1)``).
        part_bits: the packed part masks of ``part_parents`` and ``ignored_part_pairs``
            (:func:`jsmplx.collision.part_pair_bits`, built once on the host); when given,
            ``part_parents`` is not read. The same pairs; the detection does not rebuild them.
        tree: a fixed leaf order with its part masks and corner indices (:func:`leaf_tree`,
            built once on the host from the rest pose) in place of ``faces``, ``face_parts``,
            ``part_parents`` and ``part_bits``: step (1) is skipped and step (2) only refits the
            boxes. The same pairs as the Morton tree (any leaf order bounds the same
            triangles), in another order unless a buffer overflows.

    Returns:
        ``pairs`` (max_collisions, 2) int32 with ``pairs[k, 0] < pairs[k, 1]``, each pair once,
        padded with -1; ``count`` the number of intersecting pairs found; ``overflow`` true when
        any buffer was too small (then ``count`` is a lower bound): retry with larger capacities.
        Vmappable over a batch of meshes.
    """
    pairs, count, overflow, _ = _detect(
        triangles,
        max_collisions,
        faces,
        face_parts,
        part_parents,
        ignored_part_pairs,
        margin,
        node_capacity,
        max_pairs,
        max_candidates,
        part_bits,
        tree,
    )
    return pairs, count, overflow
