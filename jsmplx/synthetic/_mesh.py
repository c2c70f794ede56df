"""Mesh the implicit body: sparse sampling, marching cubes, clean-up and simplification.

The signed distance is sampled on a regular grid, but only in blocks of 16³ cells that can hold
the surface (decided from a coarse pass at the block centres with a Lipschitz margin); the other
blocks get their centre value, which has the right sign. scikit-image's Lewiner marching cubes
extracts the zero set, trimesh removes degenerate pieces and keeps the largest component, and
fast-simplification's quadric decimation reduces it to the official SMPL-X face count (retrying
with other settings until the result is a closed, single-component 2-manifold).
"""

from __future__ import annotations

import numpy as np
import trimesh

from ._sdf import CLAMP, Node, evaluate, primitives

__all__ = ["mesh_sdf"]

_BLOCK = 16
_SUB = 4
_LIPSCHITZ = 1.5


def _grid(n: int) -> np.ndarray:
    return np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)


def _eval_grouped(
    node: Node, pts: np.ndarray, group: np.ndarray, gnear: np.ndarray, chunk: int = 200_000
) -> np.ndarray:
    """Tree values at ``pts``; point i may only be near the primitives ``gnear[group[i]]``."""
    out = np.empty(len(pts), pts.dtype)
    for c0 in range(0, len(pts), chunk):
        p, g = pts[c0 : c0 + chunk], group[c0 : c0 + chunk]
        cache: dict[int, np.ndarray | None] = {}

        def near(uid: int, g=g, cache=cache) -> np.ndarray | None:
            if uid not in cache:
                m = gnear[g, uid]
                cache[uid] = None if m.all() else m
            return cache[uid]

        out[c0 : c0 + chunk] = evaluate(node, p, near)
    return out


def _sample(
    node: Node, lo: np.ndarray, h: float, shape: tuple[int, int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Grid samples of the tree (float32 volume) and the mask of evaluated samples.

    Two levels of culling: blocks of ``_BLOCK``³ cells, then sub-blocks of ``_SUB``³ cells, each
    kept only when its centre value is within a Lipschitz margin of zero; the samples of kept
    sub-blocks are evaluated with the primitives near their sub-block. Skipped regions get the
    value at their centre, whose sign is right.
    """
    prims = primitives(node)
    assert [q.uid for q in prims] == list(range(len(prims)))
    shp = np.asarray(shape)
    nb = [int(np.ceil((n - 1) / _BLOCK)) for n in shape]
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), -1).reshape(-1, 3)
    half_diag = np.sqrt(3) * _BLOCK * h / 2
    sub_diag = np.sqrt(3) * _SUB * h / 2
    centres = lo + (idx * _BLOCK + _BLOCK / 2) * h
    bnear = np.stack([q.distance(centres) for q in prims], 1) - _LIPSCHITZ * half_diag < CLAMP
    bval = _eval_grouped(node, centres, np.arange(len(idx)), bnear)
    vol = np.full(shape, CLAMP, np.float32)
    for b in np.nonzero(bval < 0)[0]:
        i, j, k = idx[b] * _BLOCK
        vol[i : i + _BLOCK, j : j + _BLOCK, k : k + _BLOCK] = bval[b]
    act = np.nonzero(np.abs(bval) < _LIPSCHITZ * half_diag)[0]
    sub = _grid(_BLOCK // _SUB) * _SUB
    sbase = (idx[act][:, None, :] * _BLOCK + sub[None]).reshape(-1, 3)  # sub-block origins
    sgroup = np.repeat(act, len(sub))
    scentre = lo + (sbase + _SUB / 2) * h
    sval = _eval_grouped(node, scentre, sgroup, bnear)
    n = _BLOCK // _SUB
    for a, b in enumerate(act):  # constant fill of the sub-blocks
        i, j, k = idx[b] * _BLOCK
        c = sval[a * n**3 : (a + 1) * n**3].reshape(n, n, n)
        c = c.repeat(_SUB, 0).repeat(_SUB, 1).repeat(_SUB, 2)
        tgt = vol[i : i + _BLOCK, j : j + _BLOCK, k : k + _BLOCK]
        tgt[...] = c[: tgt.shape[0], : tgt.shape[1], : tgt.shape[2]]
    keep = np.nonzero(np.abs(sval) < _LIPSCHITZ * sub_diag)[0]
    # primitives near each kept sub-block
    kc = scentre[keep]
    knear = np.zeros((len(keep), len(prims)), bool)
    for q in prims:
        m = bnear[sgroup[keep], q.uid]
        if m.any():
            knear[m, q.uid] = q.distance(kc[m]) - _LIPSCHITZ * sub_diag < CLAMP
    # Each kept sub-block evaluates its own samples; a sample on its far faces belongs to a
    # neighbour that is either kept too or, being at least (L - 1)·(sub-block half diagonal)
    # from the surface, holds a constant of the right sign that no cell edge crosses.
    g = (sbase[keep][:, None, :] + _grid(_SUB)[None]).reshape(-1, 3)
    grp = np.repeat(np.arange(len(keep)), _SUB**3)
    ok = np.all(g < shp, axis=1)
    g, grp = g[ok], grp[ok]
    pts = (lo + g * h).astype(np.float32)
    vol[tuple(g.T)] = _eval_grouped(node, pts, grp, knear).astype(np.float32)
    mask = np.zeros(shape, bool)
    mask[tuple(g.T)] = True
    mask[:-1] |= mask[1:]  # cells whose origin is just before a kept sub-block
    mask[:, :-1] |= mask[:, 1:]
    mask[:, :, :-1] |= mask[:, :, 1:]
    return vol, mask


def mesh_sdf(
    node: Node, lo: np.ndarray, hi: np.ndarray, h: float, target_faces: int
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Closed triangle mesh of the zero set of ``node`` inside the box [lo, hi].

    Sampled at spacing ``h`` (metres), decimated to about ``target_faces`` faces. Returns
    vertices (V, 3) float64, faces (F, 3) int64 with outward (counter-clockwise) winding, and
    counts of the intermediate stages. Quadric decimation can pinch a thin part into a
    non-manifold edge; the aggressiveness and target are then varied and the decimation redone,
    so the result is deterministic and always a closed 2-manifold of one component.
    """
    import fast_simplification
    from skimage.measure import marching_cubes

    lo = np.asarray(lo, float)
    shape = tuple(int(np.ceil((hi[a] - lo[a]) / h)) + 1 for a in range(3))
    vol, mask = _sample(node, lo, h, shape)
    verts, faces, _, _ = marching_cubes(
        vol, 0.0, spacing=(h, h, h), mask=mask, allow_degenerate=False
    )
    del vol, mask
    verts = verts.astype(np.float64) + lo
    faces = faces.astype(np.int64)
    stats = {"mc_vertices": float(len(verts)), "mc_faces": float(len(faces))}
    dense = trimesh.Trimesh(verts, faces, process=False)
    if not (dense.is_watertight and len(dense.split(only_watertight=False)) == 1):
        dense = _largest(dense)
    tries = [(agg, dt) for dt in (0, 4, 8) for agg in (7.0, 6.0, 5.0, 8.0, 4.0, 9.0)]
    attempt = 0
    for attempt, (agg, dt) in enumerate(tries):  # noqa: B007 - reported in the stats
        v, f = fast_simplification.simplify(
            dense.vertices, dense.faces, target_count=target_faces + dt, agg=agg
        )
        mesh = trimesh.Trimesh(v, f, process=False)
        mesh.remove_unreferenced_vertices()
        if len(mesh.split(only_watertight=False)) == 1 and _is_clean(mesh):
            break
    else:
        raise RuntimeError("decimation of the procedural body did not give a closed manifold")
    stats["decimation_attempts"] = float(attempt + 1)
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), stats


def _largest(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.faces))
    mesh.remove_unreferenced_vertices()
    return mesh


def _is_clean(mesh: trimesh.Trimesh) -> bool:
    """Closed, consistently wound 2-manifold without degenerate or repeated faces."""
    f = np.asarray(mesh.faces)
    if len(np.unique(np.sort(f, axis=1), axis=0)) != len(f):
        return False
    if np.any(mesh.area_faces < 1e-12):
        return False
    edges = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if np.any(counts != 2):
        return False
    return bool(mesh.is_watertight and mesh.is_winding_consistent)
