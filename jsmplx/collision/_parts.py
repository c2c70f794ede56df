"""Body-part filtering of collision pairs (REFERENCE §7, supplementary §2 of SMPLify-X).

A face belongs to one body part; a pair of faces is *allowed* (kept) unless both faces are on the
same part, on a parent/child pair of parts, or on one of the ignored part pairs. Parts come from
the skinning weights of the model or from the reference's ``{segm, parents}`` pickle.
"""

from __future__ import annotations

import pathlib
from typing import Any

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._safe_pickle import restricted_load

__all__ = [
    "SMPLX_PARENTS",
    "SMPLX_IGNORED_PART_PAIRS",
    "part_pair_mask",
    "part_pair_bits",
    "filter_pairs",
    "face_parts_from_weights",
    "load_part_segmentation",
]

#: Parents of the 55 SMPL-X joints (REFERENCE §2); -1 for the root.
SMPLX_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
)  # fmt: skip

#: Part pairs ignored by SMPLify-X (REFERENCE §7): spine3/spine2 vs shoulders, hips, neck vs jaw.
SMPLX_IGNORED_PART_PAIRS: tuple[tuple[int, int], ...] = (
    (9, 16), (9, 17), (6, 16), (6, 17), (1, 2), (12, 22),
)  # fmt: skip


def part_pair_mask(
    part_parents: Int[Array, " P"],
    ignored_part_pairs: tuple[tuple[int, int], ...] = SMPLX_IGNORED_PART_PAIRS,
) -> Bool[Array, "P P"]:
    """Symmetric matrix ``allowed[p, q]``: may a face of part p collide with one of part q?

    False on the diagonal (same part), for parent/child parts (``parents[p] == q`` or
    ``parents[q] == p``) and for the ``ignored_part_pairs`` (static; either order), as in the
    face filter of the reference (REFERENCE §7). ``part_parents`` may be traced.
    """
    return _allowed(jnp.asarray(part_parents), ignored_part_pairs, jnp)


def _allowed(parents: Any, ignored_part_pairs: tuple[tuple[int, int], ...], xp: Any) -> Any:
    """:func:`part_pair_mask` with the array module ``xp`` (jax.numpy traced, numpy on the
    host)."""
    n = parents.shape[0]
    ids = xp.arange(n)
    same = ids[:, None] == ids[None, :]
    kin = (parents[:, None] == ids[None, :]) | (parents[None, :] == ids[:, None])
    ign = np.zeros((n, n), bool)
    for a, b in ignored_part_pairs:
        if 0 <= a < n and 0 <= b < n:
            ign[a, b] = ign[b, a] = True
    return ~(same | kin | xp.asarray(ign))


def part_pair_bits(
    part_parents: np.ndarray,
    ignored_part_pairs: tuple[tuple[int, int], ...] = SMPLX_IGNORED_PART_PAIRS,
) -> np.ndarray:
    """The part masks that :func:`jsmplx.collision.find_collisions` prunes its tree with, built
    on the host (numpy): row p is ``[own | partner]``, ``W = ⌈P / 32⌉`` ``uint32`` words each,
    bit q of word ``q // 32`` set in ``own`` for q = p and in ``partner`` where
    ``part_pair_mask(part_parents, ignored_part_pairs)[p, q]``. Shape ``(P, 2W)``.

    Passed as ``part_bits``, it spares the compiled detection from rebuilding these masks
    from a traced ``part_parents``, which XLA:CPU fused into the per-face gather and so
    recomputed for every face."""
    parents = np.asarray(part_parents, np.int64).reshape(-1)
    return _mask_bits(_allowed(parents, ignored_part_pairs, np), np)


def _mask_bits(allowed: Any, xp: Any) -> Any:
    """``[own | partner]`` words per part from the ``(P, P)`` boolean ``allowed`` matrix, with
    the array module ``xp`` (numpy on the host, jax.numpy in a traced program)."""
    n = allowed.shape[0]
    return xp.concatenate([_pack_rows(xp.eye(n, dtype=bool), xp), _pack_rows(allowed, xp)], -1)


def _pack_rows(rows: Any, xp: Any) -> Any:
    """Boolean rows packed into ``uint32`` words: bit q of word ``q // 32`` for column q."""
    p, q = rows.shape
    w = max(1, -(-q // 32))
    padded = xp.concatenate([rows, xp.zeros((p, w * 32 - q), bool)], -1).reshape(p, w, 32)
    shifts = xp.arange(32, dtype=xp.uint32)
    return xp.sum(padded.astype(xp.uint32) << shifts, axis=-1, dtype=xp.uint32)


def filter_pairs(
    pairs: Int[Array, "K 2"],
    face_parts: Int[Array, " F"],
    allowed: Bool[Array, "P P"],
) -> tuple[Int[Array, "K 2"], Int[Array, ""]]:
    """Drop the pairs whose parts are not ``allowed`` (REFERENCE §7); keep the others in order.

    Returns the compacted pairs, padded with -1 like the input, and their number. Padding rows
    (-1) stay padding. Pure, same shapes in and out.
    """
    valid = pairs[:, 0] >= 0
    safe = jnp.where(valid[:, None], pairs, 0)
    parts = face_parts[safe]
    keep = valid & allowed[parts[:, 0], parts[:, 1]]
    slot = jnp.cumsum(keep) - 1
    count = jnp.sum(keep, dtype=jnp.int32)
    out = jnp.full_like(pairs, -1)
    out = out.at[jnp.where(keep, slot, pairs.shape[0])].set(pairs, mode="drop")
    return out, count


def face_parts_from_weights(
    faces: Int[Array, "F 3"],
    lbs_weights: Float[Array, "V J"],
) -> Int[Array, " F"]:
    """Part of each face: the joint with the largest summed skinning weight over its 3 vertices.

    Summing (rather than taking the joint of the single heaviest vertex) makes a face that
    straddles a seam go to the part that dominates it as a whole, and ties resolve to the lowest
    joint index (``argmax``). This replaces the reference's separate segmentation file
    (REFERENCE §7).
    """
    # numpy in, numpy out (host-side set-up needs no compiled program); traceable otherwise
    host = isinstance(faces, np.ndarray) and isinstance(lbs_weights, np.ndarray)
    xp = np if host else jnp
    return xp.argmax(xp.sum(lbs_weights[faces], axis=1), axis=-1).astype(xp.int32)


# --- reading the reference's segmentation pickle -------------------------------------------------


def load_part_segmentation(path: str | pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a part segmentation pickle ``{'segm': (F,) ints, 'parents': ...}`` safely.

    The layout is that of the reference's ``smplx_parts_segm.pkl``: ``segm[f]`` is the part of
    face f and ``parents`` is either the parent part of each *face* (length F, as the reference
    stores it) or the parent of each *part* (length P). Only numpy array globals may appear in the
    pickle; any other global is refused with a one-line error naming the file and the global.
    Not for use under ``jit``. Returns ``(face_parts (F,), part_parents (P,))`` as int32 numpy
    arrays, ``part_parents[p] = -1`` for a root or a part without faces.
    """
    path = pathlib.Path(path)
    data = restricted_load(path.read_bytes(), str(path))
    if not isinstance(data, dict) or "segm" not in data or "parents" not in data:
        raise ValueError(f"{path}: expected a dict with 'segm' and 'parents'")
    segm = np.asarray(data["segm"]).astype(np.int64).reshape(-1)
    parents = np.asarray(data["parents"]).astype(np.int64).reshape(-1)
    if segm.size and segm.min() < 0:
        raise ValueError(f"{path}: negative part index in 'segm'")
    n_parts = int(segm.max()) + 1 if segm.size else 0
    if parents.shape[0] == segm.shape[0]:  # per-face parents (reference layout)
        n_parts = max(n_parts, int(parents.max()) + 1 if parents.size else 0)
        part_parents = np.full(n_parts, -1, np.int64)
        part_parents[segm] = parents
        if np.any(part_parents[segm] != parents):
            raise ValueError(f"{path}: faces of one part disagree on its parent")
    else:  # per-part parents
        part_parents = parents
        if part_parents.shape[0] < n_parts:
            raise ValueError(f"{path}: 'parents' has fewer entries than there are parts")
    return segm.astype(np.int32), part_parents.astype(np.int32)
