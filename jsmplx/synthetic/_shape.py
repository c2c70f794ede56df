"""Blend shapes of the procedural body: shape directions, expressions and the hand PCA.

Shape: each named trait of ``_spec.SHAPE_TRAITS`` is moved by ± one population standard
deviation; the two perturbed skeletons carry the rest surface through per-joint similarities
(translation, length scale along the bone, rotation of the bone, cross-section scale) blended by
the skinning weights, and the central difference is the trait's displacement field ``D_t``
(V·3). With traits ``s ~ N(0, I)`` the body is ``T + sᵀD``; the SVD ``D = U S Wᵀ`` gives
orthogonal directions ``B = S Wᵀ`` (largest variance first) with ``β = Uᵀ s ~ N(0, I)``, the
same population — the convention of SMPL's PCA shape space. ``U`` is kept so a named trait
maps to betas: ``β = Uᵀ e_t``.

Expression: ten named, compactly supported displacement fields on the face, made mutually
orthogonal by symmetric (Löwdin) orthogonalisation — the orthogonal set nearest the designed
fields — each scaled so a coefficient of 1 moves its most-moved vertex by the designed peak
(2.5–6 mm).

Hands: finger-curl samples (flexion about each finger's own axis, a little spread, thumb
opposition) give the mean and the 45 principal directions (rows, orthonormal).
"""

from __future__ import annotations

import numpy as np

from ._spec import FINGERS, SHAPE_TRAITS, BodySpec, Design, build_design, perturbed

__all__ = ["EXPRESSION_NAMES", "shape_directions", "expression_directions", "hand_pca"]

EXPRESSION_NAMES: tuple[str, ...] = (
    "jaw_open", "smile", "frown", "brow_raise", "brow_furrow", "eyes_close", "lips_pucker",
    "mouth_wide", "cheeks_puff", "nose_wrinkle",
)  # fmt: skip


def _rotation_between(u0: np.ndarray, u1: np.ndarray) -> np.ndarray:
    c = float(u0 @ u1)
    ax = np.cross(u0, u1)
    s = np.linalg.norm(ax)
    if s < 1e-12:
        return np.eye(3)
    k = ax / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def carry(d0: Design, d1: Design, v: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Vertices of design ``d0`` moved to design ``d1`` by the weight-blended bone similarities."""
    out = np.zeros_like(v)
    for j in range(weights.shape[1]):
        m = weights[:, j] > 0
        if not m.any():
            continue
        a0, e0, r0 = d0.bones[j]
        a1, e1, r1 = d1.bones[j]
        l0, l1 = np.linalg.norm(e0 - a0), np.linalg.norm(e1 - a1)
        u0, u1 = (e0 - a0) / l0, (e1 - a1) / l1
        rel = v[m] - a0
        t = rel @ u0
        radial = (rel - t[:, None] * u0) * (r1 / r0)
        radial -= (radial @ u0)[:, None] * u0
        moved = a1 + (t[:, None] * (l1 / l0) * u0 + radial) @ _rotation_between(u0, u1).T
        out[m] += weights[m, j, None] * moved
    return out


def shape_directions(
    spec: BodySpec, v: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA shape directions (V, 3, T), singular values (T,) and trait-to-beta matrix U (T, T)."""
    d0 = build_design(spec)
    fields = []
    for name, std in SHAPE_TRAITS:
        plus = carry(d0, build_design(perturbed(spec, name, std)), v, weights)
        minus = carry(d0, build_design(perturbed(spec, name, -std)), v, weights)
        fields.append(((plus - minus) / 2).ravel())
    D = np.stack(fields)  # (T, 3V)
    u, s, wt = np.linalg.svd(D, full_matrices=False)
    for k in range(len(s)):  # deterministic sign: the largest trait loading is positive
        i = np.argmax(np.abs(u[:, k]))
        if u[i, k] < 0:
            u[:, k] *= -1
            wt[k] *= -1
    B = s[:, None] * wt
    return B.reshape(len(s), -1, 3).transpose(1, 2, 0), s, u


def _bump(q: np.ndarray, c, radius: float) -> np.ndarray:
    r2 = np.sum((q - np.asarray(c)) ** 2, axis=1) / radius**2
    return np.where(r2 < 1, (1 - r2) ** 3, 0.0)


def expression_directions(d: Design, v: np.ndarray, head_mask: np.ndarray) -> np.ndarray:
    """Ten face-local expression directions (V, 3, 10), named by ``EXPRESSION_NAMES``."""
    hs = d.spec.head_size * d.scale
    q = (v - d.joint("head")) / hs + np.array([0.0, 1.51, -0.01])
    front = head_mask & (q[:, 2] > 0.02)
    below = q[:, 1] < 1.5015
    mm = 1e-3 * hs
    fields, peaks = [], []

    def add(parts):
        f = np.zeros_like(v)
        for w, disp in parts:
            f += w[:, None] * np.asarray(disp) * mm
        fields.append(np.where(front[:, None], f, 0.0))
        peaks.append(max(np.linalg.norm(disp) for _, disp in parts) * mm)

    sx = np.sign(q[:, 0])
    corner = _bump(np.c_[np.abs(q[:, 0]), q[:, 1:]], (0.022, 1.5015, 0.075), 0.014)
    add(
        [
            (_bump(q, (0, 1.480, 0.070), 0.035) * below, (0, -6.0, -1.0)),
            (_bump(q, (0, 1.507, 0.085), 0.012) * ~below, (0, 1.0, 0)),
        ]
    )
    add([(corner, (0, 4.0, -2.0)), (corner * sx, (3.0, 0, 0))])
    add([(corner, (0, -4.0, 0.0))])
    brow = _bump(np.c_[np.abs(q[:, 0]), q[:, 1:]], (0.03, 1.612, 0.075), 0.022)
    add([(brow, (0, 5.0, 0.0))])
    inner = _bump(np.c_[np.abs(q[:, 0]), q[:, 1:]], (0.014, 1.607, 0.080), 0.020)
    add([(inner, (0, -3.0, 0.0)), (inner * sx, (-2.0, 0, 0))])
    lid = _bump(np.c_[np.abs(q[:, 0]), q[:, 1:]], (0.032, 1.598, 0.076), 0.016)
    add([(lid, (0, -4.0, 0.5))])
    lips = _bump(q, (0, 1.5015, 0.085), 0.022)
    add([(lips, (0, 0, 5.0)), (lips * sx * np.minimum(np.abs(q[:, 0]) / 0.02, 1), (-3.0, 0, 0))])
    add([(corner * sx, (4.0, 0, 0)), (corner, (0, 0, -1.0))])
    cheek = _bump(np.c_[np.abs(q[:, 0]), q[:, 1:]], (0.045, 1.530, 0.055), 0.022)
    add([(cheek * sx, (3.0, 0, 0)), (cheek, (0, 0, 2.0))])
    nose = _bump(np.c_[np.abs(q[:, 0]), q[:, 1:]], (0.012, 1.552, 0.090), 0.012)
    add([(nose, (0, 2.5, 0)), (_bump(q, (0, 1.515, 0.085), 0.012) * ~below, (0, 1.0, 0))])
    F = np.stack([f.ravel() for f in fields])  # (E, 3V)
    g = F @ F.T
    evals, evecs = np.linalg.eigh(g)
    F = (evecs @ np.diag(evals**-0.5) @ evecs.T) @ F  # Löwdin: orthonormal, nearest to F
    F = F.reshape(len(fields), -1, 3)
    F *= (np.asarray(peaks) / np.linalg.norm(F, axis=2).max(axis=1))[:, None, None]
    return F.reshape(len(fields), -1, 3).transpose(1, 2, 0)


def _flex_axes(d: Design, side: str) -> list[np.ndarray]:
    """Per hand joint (15, SMPL-X finger order) the axis of flexion towards the palm."""
    palm_normal = np.array([0.0, -1.0, 0.0])
    axes = []
    for f in FINGERS:
        u = d.points[f"{side}_{f}_dir"]
        n = palm_normal
        if f == "thumb":  # the thumb curls across the palm, towards the little finger
            n = np.array([0.0, -0.5, -1.0 if side == "left" else -1.0])
            n = n / np.linalg.norm(n)
        a = np.cross(u, n)
        axes += [a / np.linalg.norm(a)] * 3
    return axes


def hand_pca(d: Design, n: int = 4000, seed: int = 0) -> dict[str, np.ndarray]:
    """Hand pose PCA from finger-curl samples: components (45, 45) rows, means (45,), per hand.

    A sample draws a grip ``g`` (0 open to 1 fist) shared by the fingers, a per-finger offset,
    per-joint curl limits (knuckle 90°, middle 100°, end 70°; thumb 50°, 60°, 70°), a small
    spread about the palm normal and joint noise of 0.03 rad, so the basis is full rank.
    """
    rng = np.random.default_rng(seed)
    limits = np.tile(np.deg2rad([90.0, 100.0, 70.0]), 5)
    limits[12:] = np.deg2rad([50.0, 60.0, 70.0])
    out = {}
    axes_l = np.stack(_flex_axes(d, "left"))
    grip = rng.beta(1.3, 2.0, size=(n, 1))
    per = np.clip(grip + 0.18 * rng.standard_normal((n, 5)), -0.08, 1.0)
    curl = np.repeat(per, 3, axis=1) * limits * (0.8 + 0.4 * rng.random((n, 15)))
    spread = np.deg2rad(8.0) * rng.standard_normal((n, 5)) * (1 - per)
    pose = curl[:, :, None] * axes_l[None]
    pose[:, ::3, :] += spread[:, :, None] * np.array([0.0, 1.0, 0.0])
    pose = pose.reshape(n, 45) + 0.03 * rng.standard_normal((n, 45))
    mean = pose.mean(0)
    _, _, comps = np.linalg.svd(pose - mean, full_matrices=False)
    for k in range(45):
        i = np.argmax(np.abs(comps[k]))
        if comps[k, i] < 0:
            comps[k] *= -1
    mirror = np.tile([1.0, -1.0, -1.0], 15)  # reflection x -> -x of an axis-angle vector
    out["hands_componentsl"], out["hands_meanl"] = comps, mean
    out["hands_componentsr"], out["hands_meanr"] = comps * mirror, mean * mirror
    return out
