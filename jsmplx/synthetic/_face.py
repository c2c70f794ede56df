"""Face landmarks of the procedural head: the 51 static points and the 79×17 contour table.

Static landmarks are designed in the head's frontal plane (brows, nose ridge and base, eye
corners and lids, outer and inner lips, in the order of OpenPose face points 17–67) and dropped
onto the surface along −z; each is stored as a triangle and barycentric coordinates.

The dynamic contour table holds, for each head yaw row of the SMPL-X look-up (rows 0..39 for
0..39°, rows 40..78 for −1..−39°), the 17 jaw-line points (OpenPose face 0–16, subject's right
ear level, round the chin, to the left) of the lower face's silhouette as seen by a camera that
views the head from that yaw: rays fan out from a point between nose and mouth in the image
plane and each keeps the farthest lower-face vertex in its narrow wedge.
"""

from __future__ import annotations

import numpy as np

from ._spec import Design

__all__ = ["static_landmarks", "dynamic_contour", "row_angles"]

# (x, y) in the reference head frame (metres; subject's right is −x), OpenPose face 17..67.
_LMK_XY = np.array([
    # right brow (outer to inner), left brow (inner to outer)
    (-0.050, 1.604), (-0.040, 1.611), (-0.030, 1.614), (-0.020, 1.613), (-0.010, 1.609),
    (0.010, 1.609), (0.020, 1.613), (0.030, 1.614), (0.040, 1.611), (0.050, 1.604),
    # nose ridge, top to tip
    (0.0, 1.595), (0.0, 1.582), (0.0, 1.568), (0.0, 1.553),
    # nose base, right to left
    (-0.014, 1.538), (-0.007, 1.535), (0.0, 1.534), (0.007, 1.535), (0.014, 1.538),
    # right eye: outer corner, upper lid ×2, inner corner, lower lid ×2
    (-0.045, 1.590), (-0.036, 1.595), (-0.027, 1.595), (-0.019, 1.590), (-0.027, 1.586),
    (-0.036, 1.586),
    # left eye: inner corner, upper lid ×2, outer corner, lower lid ×2
    (0.019, 1.590), (0.027, 1.595), (0.036, 1.595), (0.045, 1.590), (0.036, 1.586),
    (0.027, 1.586),
    # outer lips: right corner, upper lip to left corner, lower lip back
    (-0.022, 1.5015), (-0.015, 1.507), (-0.006, 1.510), (0.0, 1.509), (0.006, 1.510),
    (0.015, 1.507), (0.022, 1.5015), (0.015, 1.494), (0.006, 1.491), (0.0, 1.490),
    (-0.006, 1.491), (-0.015, 1.494),
    # inner lips: right corner, upper, left corner, lower
    (-0.017, 1.5015), (-0.007, 1.503), (0.0, 1.503), (0.007, 1.503), (0.017, 1.5015),
    (0.007, 1.500), (0.0, 1.500), (-0.007, 1.500),
])  # fmt: skip
assert _LMK_XY.shape == (51, 2)


def _head(d: Design, q: np.ndarray) -> np.ndarray:
    hs = d.spec.head_size * d.scale
    return d.joint("head") + hs * (q - np.array([0.0, 1.51, -0.01]))


def _ray_hits(v, f, origins, direction):
    """First hit (face index, barycentric) of each ray with the mesh (Möller–Trumbore)."""
    tri = v[f]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    faces, bary = [], []
    for o in origins:
        s = o - tri[:, 0]
        u = np.einsum("ij,ij->i", s, p) * inv
        qv = np.cross(s, e1)
        w = (qv @ direction) * inv
        t = np.einsum("ij,ij->i", qv, e2) * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
        if not hit.any():
            raise RuntimeError("a landmark ray missed the head")
        k = np.nonzero(hit)[0][np.argmin(t[hit])]
        faces.append(k)
        bary.append((1 - u[k] - w[k], u[k], w[k]))
    return np.array(faces, np.int64), np.array(bary, np.float64)


def static_landmarks(d: Design, v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 51 static landmarks as (faces (51,), barycentric coordinates (51, 3))."""
    q = np.c_[_LMK_XY, np.full(len(_LMK_XY), 0.3)]
    origins = np.stack([_head(d, p) for p in q])
    return _ray_hits(v, f, origins, np.array([0.0, 0.0, -1.0]))


def row_angles() -> np.ndarray:
    """Yaw in degrees of each row of the contour table: 0..39 then −1..−39."""
    return np.concatenate([np.arange(40), -np.arange(1, 40)]).astype(np.float64)


def dynamic_contour(
    d: Design, v: np.ndarray, f: np.ndarray, face_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Contour table: faces (79, 17) and barycentric coordinates (79, 17, 3).

    ``face_mask`` marks the vertices that may carry the jaw line (lower face, in front of the
    ears). Row ``r`` views the head from the direction (sin a, 0, cos a), a = ``row_angles()[r]``
    — the view of a head turned by −a, as the SMPL-X look-up (which negates the neck yaw)
    expects.
    """
    hs = d.spec.head_size * d.scale
    centre = _head(d, np.array([0.0, 1.535, 0.03]))
    # for each vertex one face using it (preferring a face wholly inside the mask) and the corner
    corner_of = np.full(len(v), -1, np.int64)
    inside = face_mask[f].all(1)
    for pref in (False, True):  # the later pass (faces inside the mask) wins
        for c in range(3):
            sel = np.nonzero(inside == pref)[0]
            corner_of[f[sel, c]] = sel * 3 + c
    cand = np.nonzero(face_mask)[0]
    phis = np.pi + np.arange(17) * np.pi / 16
    faces = np.zeros((79, 17), np.int64)
    bary = np.zeros((79, 17, 3))
    for r, a in enumerate(np.deg2rad(row_angles())):
        u_axis = np.array([np.cos(a), 0.0, -np.sin(a)])  # image right
        rel = v[cand] - centre
        pu, pv = rel @ u_axis, rel[:, 1]
        ang = np.arctan2(pv, pu) % (2 * np.pi)
        rad = np.hypot(pu, pv)
        for k, phi in enumerate(phis):
            diff = np.abs((ang - phi + np.pi) % (2 * np.pi) - np.pi)
            m = diff < np.deg2rad(6.0)
            if not m.any():
                m = diff <= diff.min() + 1e-9
            score = rad * np.cos(diff) - 0.02 * hs * (diff / np.deg2rad(6.0)) ** 2
            i = cand[np.nonzero(m)[0][np.argmax(score[m])]]
            c = corner_of[i]
            faces[r, k] = c // 3
            bary[r, k, c % 3] = 1.0
    return faces, bary
