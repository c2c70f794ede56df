"""Rigging of the procedural mesh: skinning weights, joint regressor, parts, vertex joints.

* Each vertex first gets one joint: the part of the implicit primitive nearest to it, refined by
  plane rules where one primitive spans several joints (the trunk is cut at the spine joint
  heights, the knee blob at the knee, the lower face below the mouth–ear line goes to the jaw).
* Those one-hot weights are diffused over the mesh graph, cut to the 4 largest and normalised,
  so they vary smoothly across every joint and each row sums to 1.
* Each ``J_regressor`` row is a convex combination of vertices around its joint (non-negative
  least squares with a sum-to-one row and a small pull towards uniform weights), so the rest
  joints are reproduced to well under a millimetre and follow any shape change of the surface.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
import scipy.sparse
from scipy.spatial import cKDTree

from ._sdf import Node, primitives
from ._spec import FINGERS, JOINT_NAMES, Design

__all__ = [
    "hard_labels", "skinning_weights", "joint_regressor", "face_parts", "vertex_joint_ids",
    "adjacency", "top_k", "regressor_row",
]  # fmt: skip

_IDX = {n: i for i, n in enumerate(JOINT_NAMES)}


def _head_local(d: Design, v: np.ndarray) -> np.ndarray:
    """Points in the reference head frame (the frame the head was designed in)."""
    hs = d.spec.head_size * d.scale
    return (v - d.joint("head")) / hs + np.array([0.0, 1.51, -0.01])


def hard_labels(d: Design, node: Node, v: np.ndarray) -> np.ndarray:
    """One joint per vertex, from the nearest primitive's part and the plane rules."""
    prims = [q for q in primitives(node) if q.part]
    cutters = {id(q) for n in _cut_nodes(node) for q in _cutters(n)}
    prims = [q for q in prims if id(q) not in cutters]
    dist = np.stack([q.distance(v) for q in prims], 1)
    part = np.array([q.part for q in prims])[np.argmin(dist, axis=1)]
    lab = np.full(len(v), -1, np.int64)
    y = v[:, 1]
    for name, j in _IDX.items():
        lab[part == name] = j
    # trunk: cut at the spine joint heights; the top outer corners are the collars
    t = part == "torso"
    sp1, sp2, sp3, nk = (d.joint(n)[1] for n in ("spine1", "spine2", "spine3", "neck"))
    lab[t] = np.select(
        [y[t] < sp1, y[t] < sp2, y[t] < sp3],
        [_IDX["pelvis"], _IDX["spine1"], _IDX["spine2"]],
        _IDX["spine3"],
    )
    collar = t & (y > sp3 + 0.55 * (nk - sp3)) & (np.abs(v[:, 0]) > 0.06 * d.scale)
    lab[collar & (v[:, 0] > 0)] = _IDX["left_collar"]
    lab[collar & (v[:, 0] < 0)] = _IDX["right_collar"]
    for side in ("left", "right"):
        m = part == f"{side}_leg"  # the knee blob, split by the plane through the knee joint
        knee, hip = d.joint(f"{side}_knee"), d.joint(f"{side}_hip")
        above = (v[m] - knee) @ (hip - knee) > 0
        lab[np.nonzero(m)[0]] = np.where(above, _IDX[f"{side}_hip"], _IDX[f"{side}_knee"])
    # lower face below the line from the mouth corner to the ear lobe goes with the jaw
    h = part == "head"
    q = _head_local(d, v[h])
    line = 1.50 + (0.08 - q[:, 2]) * (0.045 / 0.08)
    jaw = (q[:, 1] < line) & (q[:, 2] > -0.005) & (q[:, 1] < 1.545)
    lab[np.nonzero(h)[0][jaw]] = _IDX["jaw"]
    assert (lab >= 0).all()
    return lab


def _cut_nodes(node):
    if isinstance(node, Node):
        if node.op == "cut":
            yield node
        for c in node.children:
            yield from _cut_nodes(c)


def _cutters(node: Node):
    for c in node.children[1:]:
        yield from primitives(c)


def adjacency(faces: np.ndarray, n: int) -> scipy.sparse.csr_matrix:
    """Row-normalised vertex adjacency (uniform weights) of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    a = scipy.sparse.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    a.data[:] = 1.0
    deg = np.asarray(a.sum(1)).ravel()
    return scipy.sparse.diags(1.0 / deg) @ a


def _blend_length(j: int) -> float:
    """Length (metres) over which joint ``j``'s influence fades across its region boundary."""
    name = JOINT_NAMES[j]
    if any(f in name for f in FINGERS):
        return 0.008
    if name.endswith("wrist") or name in ("jaw", "left_eye", "right_eye"):
        return 0.012
    if name.endswith(("ankle", "foot")) or name in ("head", "neck"):
        return 0.018
    return 0.035


def skinning_weights(labels: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smooth skinning weights (V, 55): diffused one-hot labels, top 4, rows sum to 1.

    Each joint's indicator is diffused by one implicit heat step ``(I + τ L) w = w₀`` with the
    graph Laplacian weighted by inverse squared edge lengths, so the fade length ``√τ`` is a
    distance on the body (8 mm at the finger joints, 3.5 cm at the trunk, see
    ``_blend_length``), independent of the local mesh density.
    """
    import scipy.sparse.linalg

    n = len(labels)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    inv = 1.0 / np.maximum(np.sum((vertices[e[:, 0]] - vertices[e[:, 1]]) ** 2, axis=1), 1e-12)
    rows, cols = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    a = scipy.sparse.coo_matrix((np.r_[inv, inv], (rows, cols)), shape=(n, n)).tocsr()
    lap = (scipy.sparse.diags(np.asarray(a.sum(1)).ravel()) - a).tocsc()
    w = np.zeros((n, 55))
    w[np.arange(n), labels] = 1.0
    out = np.zeros_like(w)
    lengths = np.array([_blend_length(j) for j in range(55)])
    eye = scipy.sparse.identity(n, format="csc")
    for ln in np.unique(lengths):
        cols = np.nonzero(lengths == ln)[0]
        solve = scipy.sparse.linalg.factorized((eye + ln**2 * lap).tocsc())
        for j in cols:
            if w[:, j].any():
                out[:, j] = solve(w[:, j])
    return top_k(np.maximum(out, 0.0), 4)


def top_k(w: np.ndarray, k: int) -> np.ndarray:
    """Keep the ``k`` largest weights of each row (ties broken by joint index) and normalise."""
    order = np.argsort(-w, axis=1, kind="stable")[:, :k]
    out = np.zeros_like(w)
    rows = np.arange(len(w))[:, None]
    out[rows, order] = w[rows, order]
    out[out < 1e-4] = 0.0
    return out / out.sum(1, keepdims=True)


def _cone_neighbours(v: np.ndarray, p: np.ndarray, k: int) -> np.ndarray:
    """The k nearest vertices to p plus the nearest vertex in each of 26 direction cones."""
    tree = cKDTree(v)
    _, near = tree.query(p, k=k)
    dirs = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                     if (a, b, c) != (0, 0, 0)], float)  # fmt: skip
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rel = v - p
    dist = np.linalg.norm(rel, axis=1)
    cosang = (rel / np.maximum(dist, 1e-12)[:, None]) @ dirs.T
    extra = []
    for c in range(len(dirs)):
        m = cosang[:, c] > np.cos(np.deg2rad(35))
        if m.any():
            extra.append(np.nonzero(m)[0][np.argmin(dist[m])])
    return np.unique(np.concatenate([np.atleast_1d(near), np.array(extra, int)]))


def regressor_row(v: np.ndarray, p: np.ndarray, k: int = 24) -> np.ndarray:
    """Non-negative weights over vertices, summing to 1, whose combination is the point p."""
    cand = _cone_neighbours(v, p, k)
    vc = v[cand]
    n = len(cand)
    rho, mu = 10.0, 1e-3  # sum-to-one row weight; pull towards uniform weights (metres scale)
    a = np.vstack([vc.T, rho * np.ones((1, n)), mu * np.eye(n)])
    b = np.concatenate([p, [rho], mu * np.full(n, 1.0 / n)])
    w, _ = scipy.optimize.nnls(a, b, maxiter=50 * n)
    if np.linalg.norm(vc.T @ w / w.sum() - p) > 1e-4:  # fall back to the exact problem
        a, b = np.vstack([vc.T, rho * np.ones((1, n))]), np.concatenate([p, [rho]])
        w, _ = scipy.optimize.nnls(a, b, maxiter=50 * n)
    w = w / w.sum()
    row = np.zeros(len(v))
    row[cand] = w
    return row


def joint_regressor(v: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Dense regressor (J, V): each row a convex combination of vertices reproducing a joint."""
    return np.stack([regressor_row(v, p) for p in joints])


def face_parts(weights: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face part label: the joint with the largest summed weight over the face's corners
    (:func:`jsmplx.collision.face_parts_from_weights`, the collision term's rule), int64."""
    from ..collision._parts import face_parts_from_weights

    return face_parts_from_weights(np.asarray(faces), np.asarray(weights)).astype(np.int64)


def vertex_joint_ids(d: Design, v: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The 21 vertex joints (nose, eyes, ears, toes, heels, finger tips), from the geometry.

    Order: nose, reye, leye, rear, lear, LBigToe, LSmallToe, LHeel, RBigToe, RSmallToe, RHeel,
    left thumb/index/middle/ring/pinky tips, right thumb/index/middle/ring/pinky tips.
    """
    head = np.isin(labels, [_IDX["head"], _IDX["jaw"], _IDX["left_eye"], _IDX["right_eye"]])
    ids: list[int] = []

    def best(mask: np.ndarray, score: np.ndarray) -> int:
        i = np.nonzero(mask)[0]
        return int(i[np.argmax(score[i])])

    q = np.zeros_like(v)
    q[head] = _head_local(d, v[head])
    ids.append(best(head & (np.abs(q[:, 0]) < 0.01), q[:, 2]))  # nose tip: most forward
    for name in ("right_eye", "left_eye"):  # pupil: nearest to the front of the eyeball
        pupil = d.joint(name) + np.array([0.0, 0.0, 0.0125 * d.spec.head_size * d.scale])
        ids.append(best(head, -np.linalg.norm(v - pupil, axis=1)))
    ear_band = head & (np.abs(q[:, 1] - 1.582) < 0.02) & (np.abs(q[:, 2] + 0.012) < 0.02)
    ids.append(best(ear_band, -v[:, 0]))  # right ear: most lateral (-x)
    ids.append(best(ear_band, v[:, 0]))
    for side in ("left", "right"):
        foot = labels == _IDX[f"{side}_foot"]
        ankle = np.isin(labels, [_IDX[f"{side}_ankle"], _IDX[f"{side}_foot"]])
        for t in (0, 4):  # big toe, small toe: most forward point near the toe's tip
            tip = d.points[f"{side}_toe{t}_tip"]
            near = foot & (np.linalg.norm(v - tip, axis=1) < 0.015 * d.scale)
            ids.append(best(near, v[:, 2]))
        low = ankle & (v[:, 1] < d.points[f"{side}_heel"][1])
        ids.append(best(low, -v[:, 2] - 0.5 * v[:, 1]))  # heel: back and low
    for side in ("left", "right"):
        for f in ("thumb", "index", "middle", "ring", "pinky"):
            m = np.isin(labels, [_IDX[f"{side}_{f}{i}"] for i in (1, 2, 3)])
            ids.append(best(m, v @ d.points[f"{side}_{f}_dir"]))
    return np.array(ids, np.int64)
