"""Accuracy of a fit against ground truth: PA-MPJPE and v2v after a similarity Procrustes
alignment (SMPL-X paper §5 and supplementary Table A.1; REFERENCE §9).

The alignment is the least-squares similarity (scale, rotation, translation) of Umeyama
(1991). Table A.1 estimates it on the body joints only, or on body + hands + face joints, and
applies it to every joint and vertex; the errors are then broken down by part (body, left hand,
right hand, face). Everything here is host-side numpy in float64 with optional leading batch
axes (``(..., N, 3)``); nothing is traced.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
from jaxtyping import Float

from . import openpose

__all__ = [
    "Similarity",
    "procrustes",
    "procrustes_align",
    "mpjpe",
    "pa_mpjpe",
    "v2v",
    "infer_layout",
    "part_joint_indices",
    "target_part_indices",
    "ALIGNMENTS",
    "PARTS",
    "evaluate_parts",
    "mean_table",
    "format_table",
]

#: The two alignments of Table A.1: on the body joints, or on body + hands + face joints.
ALIGNMENTS: tuple[str, ...] = ("body", "body_hands_face")
#: The parts of the per-part breakdown (``hands`` is both hands together).
PARTS: tuple[str, ...] = ("body", "left_hand", "right_hand", "hands", "face", "all")


class Similarity(NamedTuple):
    """``x ↦ s · R x + t`` with batch axes: ``scale`` ``(...)``, ``rotation`` ``(..., 3, 3)``,
    ``translation`` ``(..., 3)``."""

    scale: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: Float[np.ndarray, "... N 3"]) -> np.ndarray:
        """The transformed points ``s R x + t`` (batch axes broadcast)."""
        p = np.asarray(points, np.float64)
        rotated = np.einsum("...ij,...nj->...ni", self.rotation, p)
        return self.scale[..., None, None] * rotated + self.translation[..., None, :]


def procrustes(
    source: Float[np.ndarray, "... N 3"],
    target: Float[np.ndarray, "... N 3"],
    weights: Float[np.ndarray, "... N"] | None = None,
) -> Similarity:
    """The similarity ``T`` minimising ``Σ_n w_n |T(source_n) − target_n|²`` (Umeyama 1991).

    With centred point sets ``X = source − μ_s``, ``Y = target − μ_t`` and ``Σ = Yᵀ W X``
    (SVD ``U D Vᵀ``): ``R = U S Vᵀ`` with ``S = diag(1, 1, det(U Vᵀ))`` (no reflections),
    ``s = tr(D S) / Σ w |X|²``, ``t = μ_t − s R μ_s`` (Umeyama's Eqs. 40–42, weighted).
    Degenerate sources (all points equal) give ``s = 0`` and ``t = μ_t``.
    """
    x = np.asarray(source, np.float64)
    y = np.asarray(target, np.float64)
    if x.shape != y.shape or x.shape[-1] != 3:
        raise ValueError(f"source {x.shape} and target {y.shape} must both be (..., N, 3)")
    if weights is None:
        w = np.ones(x.shape[:-1])
    else:
        w = np.broadcast_to(np.asarray(weights, np.float64), x.shape[:-1])
    wsum = np.maximum(w.sum(-1, keepdims=True), 1e-300)
    wn = (w / wsum)[..., None]
    mx = (wn * x).sum(-2)
    my = (wn * y).sum(-2)
    xc = x - mx[..., None, :]
    yc = y - my[..., None, :]
    cov = np.einsum("...ni,...nj->...ij", wn * yc, xc)
    u, d, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u @ vt))
    sign = np.where(sign == 0, 1.0, sign)
    s_diag = np.ones(d.shape)
    s_diag[..., 2] = sign
    rot = (u * s_diag[..., None, :]) @ vt
    var = (wn[..., 0] * (xc**2).sum(-1)).sum(-1)
    safe = np.where(var > 0, var, 1.0)
    scale = np.where(var > 0, (d * s_diag).sum(-1) / safe, 0.0)
    trans = my - scale[..., None] * np.einsum("...ij,...j->...i", rot, mx)
    return Similarity(scale, rot, trans)


def procrustes_align(
    source: Float[np.ndarray, "... N 3"],
    target: Float[np.ndarray, "... N 3"],
    weights: Float[np.ndarray, "... N"] | None = None,
) -> np.ndarray:
    """``source`` after its similarity Procrustes alignment (:func:`procrustes`) onto
    ``target``."""
    return procrustes(source, target, weights).apply(source)


def mpjpe(pred: Float[np.ndarray, "... N 3"], gt: Float[np.ndarray, "... N 3"]) -> np.ndarray:
    """Mean per-joint position error ``mean_n |pred_n − gt_n|`` without alignment (same units
    as the input; batch axes kept)."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1).mean(
        -1
    )


def pa_mpjpe(
    pred: Float[np.ndarray, "... N 3"],
    gt: Float[np.ndarray, "... N 3"],
    align_on: Sequence[int] | np.ndarray | None = None,
) -> np.ndarray:
    """Procrustes-aligned MPJPE: :func:`mpjpe` after the similarity of :func:`procrustes`,
    estimated on the joints ``align_on`` (all joints when None) and applied to all of them."""
    p = np.asarray(pred, np.float64)
    g = np.asarray(gt, np.float64)
    idx = slice(None) if align_on is None else np.asarray(align_on)
    t = procrustes(p[..., idx, :], g[..., idx, :])
    return mpjpe(t.apply(p), g)


def v2v(
    pred_vertices: Float[np.ndarray, "... V 3"],
    gt_vertices: Float[np.ndarray, "... V 3"],
    transform: Similarity | None = None,
) -> np.ndarray:
    """Mean vertex-to-vertex distance ``mean_v |T(pred_v) − gt_v|`` (same topology). ``T`` is
    the given similarity (e.g. estimated on joints, as in Table A.1), else the similarity
    Procrustes alignment of the vertices themselves."""
    p = np.asarray(pred_vertices, np.float64)
    g = np.asarray(gt_vertices, np.float64)
    if p.shape != g.shape:
        raise ValueError(f"v2v needs the same topology: {p.shape} vs {g.shape}")
    t = procrustes(p, g) if transform is None else transform
    return mpjpe(t.apply(p), g)


def infer_layout(num_joints: int) -> tuple[str, bool] | None:
    """``(kind, use_face_contour)`` of a model from its number of output joints (127 / 144
    SMPL-X, 73 SMPL+H, 45 SMPL), or None for any other count."""
    return {
        127: ("smplx", False),
        144: ("smplx", True),
        73: ("smplh", False),
        45: ("smpl", False),
    }.get(int(num_joints))


#: The target groups (:func:`jsmplx.openpose.target_slices`) that make up each part.
_PART_TARGETS: dict[str, tuple[str, ...]] = {
    "body": ("body",),
    "left_hand": ("left_hand",),
    "right_hand": ("right_hand",),
    "hands": ("left_hand", "right_hand"),
    "face": ("face", "contour"),
    "body_hands_face": ("body", "left_hand", "right_hand", "face", "contour"),
}


def part_joint_indices(
    kind: str = "smplx", use_face_contour: bool = False
) -> dict[str, np.ndarray]:
    """Indices into ``forward(...).joints`` of each part, from the OpenPose target map
    (:func:`jsmplx.openpose.model_joint_map` sliced by :func:`jsmplx.openpose.target_slices`).

    ``body``: the 25 BODY_25 joints (nose, neck, shoulders … heels); ``left_hand`` /
    ``right_hand``: wrist, 15 finger joints and 5 tips each; ``face``: the 51 landmarks (+ 17
    contour points); ``hands`` both hands; ``body_hands_face`` and ``all`` every one of them
    (sorted, unique: the wrists belong to body and hands). Parts a model lacks (hands of SMPL,
    face of SMPL / SMPL+H) are empty.
    """
    jmap = openpose.model_joint_map(kind, use_face_contour)
    sl = openpose.target_slices(use_face_contour)

    def pick(*names: str) -> np.ndarray:
        idx = np.concatenate([jmap[sl[n]] for n in names if n in sl])
        return np.unique(idx[idx >= 0]).astype(np.int64)

    out = {part: pick(*names) for part, names in _PART_TARGETS.items()}
    out["all"] = out["body_hands_face"]
    return out


def target_part_indices(
    kind: str = "smplx",
    use_face_contour: bool = False,
    gt_kind: str | None = None,
    gt_use_face_contour: bool | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Joint correspondences of two layouts in the OpenPose target order (REFERENCE §4).

    Returns ``(pred_idx, gt_idx, parts)``: for each of the 118 (135 when both have the face
    contour) targets, the joint of the prediction's layout ``kind`` and of the ground truth's
    layout ``gt_kind`` (default the same); and for each part of :data:`PARTS` plus
    ``body_hands_face`` the targets both layouts have. In ``all`` / ``body_hands_face`` a
    ground-truth joint that two targets share (the wrists: body and hand) is kept once.
    """
    gt_kind = kind if gt_kind is None else gt_kind
    gt_contour = use_face_contour if gt_use_face_contour is None else gt_use_face_contour
    contour = bool(use_face_contour and gt_contour)
    pm = openpose.model_joint_map(kind, contour)
    gm = openpose.model_joint_map(gt_kind, contour)
    sl = openpose.target_slices(contour)
    ok = (pm >= 0) & (gm >= 0)

    def pick(*names: str) -> np.ndarray:
        idx = np.concatenate([np.arange(len(pm))[sl[n]] for n in names if n in sl])
        return idx[ok[idx]]

    parts = {part: pick(*names) for part, names in _PART_TARGETS.items()}
    every = parts["body_hands_face"]
    _, first = np.unique(gm[every], return_index=True)
    parts["body_hands_face"] = parts["all"] = np.sort(every[first])
    return np.maximum(pm, 0).astype(np.int64), np.maximum(gm, 0).astype(np.int64), parts


def evaluate_parts(
    pred_joints: Float[np.ndarray, "... J 3"],
    gt_joints: Float[np.ndarray, "... Jg 3"],
    pred_vertices: Float[np.ndarray, "... V 3"] | None = None,
    gt_vertices: Float[np.ndarray, "... V 3"] | None = None,
    *,
    kind: str | None = None,
    use_face_contour: bool | None = None,
    gt_kind: str | None = None,
    gt_use_face_contour: bool | None = None,
    alignments: Sequence[str] = ALIGNMENTS,
) -> dict[str, dict[str, np.ndarray]]:
    """Table A.1 errors of a batch of fits (input units; × 1000 for mm from metres).

    Joints of both sides are put in the OpenPose target order (:func:`target_part_indices`),
    so a prediction in one layout (SMPL, SMPL+H) can be scored against SMPL-X ground truth.
    For each alignment in ``alignments`` (``"body"``: the similarity estimated on the body
    joints; ``"body_hands_face"``: on body + hands + face joints) the similarity of
    :func:`procrustes` is applied to the predicted joints and vertices, and the mean joint error
    of every part is reported as ``mpjpe_<part>``, plus ``v2v`` when vertices of one topology are
    given. A further entry ``"self"`` holds the conventional per-metric alignments:
    ``pa_mpjpe`` on all joints both layouts have, ``v2v`` with the vertices' own alignment.
    Layouts are inferred from the joint counts when not given; parts a layout lacks are
    omitted. Values keep the batch axes.
    """
    pj = np.asarray(pred_joints, np.float64)
    gj = np.asarray(gt_joints, np.float64)

    def layout(n: int, k: str | None, c: bool | None, who: str) -> tuple[str, bool]:
        if k is not None:
            return k, bool(c)
        got = infer_layout(n)
        if got is None:
            raise ValueError(f"cannot infer the {who} layout from {n} joints; pass its kind")
        return got

    kind, contour = layout(pj.shape[-2], kind, use_face_contour, "prediction")
    gt_kind, gt_contour = layout(gj.shape[-2], gt_kind, gt_use_face_contour, "ground-truth")
    pi, gi, parts = target_part_indices(kind, contour, gt_kind, gt_contour)
    pt, gt = pj[..., pi, :], gj[..., gi, :]
    have_v = pred_vertices is not None and gt_vertices is not None
    if have_v:
        pv = np.asarray(pred_vertices, np.float64)
        gv = np.asarray(gt_vertices, np.float64)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name in alignments:
        on = parts[name]
        t = procrustes(pt[..., on, :], gt[..., on, :])
        err = np.linalg.norm(t.apply(pt) - gt, axis=-1)
        row = {f"mpjpe_{p}": err[..., parts[p]].mean(-1) for p in PARTS if parts[p].size}
        if have_v:
            row["v2v"] = v2v(pv, gv, t)
        out[name] = row
    every = parts["all"]
    out["self"] = {"pa_mpjpe": pa_mpjpe(pt[..., every, :], gt[..., every, :])}
    if have_v:
        out["self"]["v2v"] = v2v(pv, gv)
    return out


def mean_table(
    result: Mapping[str, Mapping[str, np.ndarray]],
    scale: float = 1000.0,
    statistic: str = "mean",
) -> dict[str, dict[str, float]]:
    """Batch means (or medians, ``statistic="median"``) of :func:`evaluate_parts`, non-finite
    rows left out, times ``scale`` (metres → mm by default). Table A.1 reports means; the
    median shows the typical frame when a few frames fail (e.g. limbs flipped in depth)."""
    if statistic not in ("mean", "median"):
        raise ValueError(f"statistic must be 'mean' or 'median', not {statistic!r}")
    reduce = np.mean if statistic == "mean" else np.median
    out: dict[str, dict[str, float]] = {}
    for a, row in result.items():
        out[a] = {}
        for k, v in row.items():
            v = np.asarray(v, np.float64).ravel()
            v = v[np.isfinite(v)]
            out[a][k] = float(reduce(v) * scale) if v.size else float("nan")
    return out


def format_table(
    tables: Mapping[str, Mapping[str, Mapping[str, float]]],
    metrics: Sequence[str] = ("mpjpe_body", "mpjpe_hands", "mpjpe_face", "v2v"),
    alignments: Sequence[str] = ALIGNMENTS,
    digits: int = 1,
) -> str:
    """A markdown table in the style of Table A.1: one row per method (``tables[method]`` is a
    :func:`mean_table`), columns ``metric`` under each alignment (mm)."""
    head = ["method"] + [f"{m} ({a})" for a in alignments for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method, tab in tables.items():
        cells = [method]
        for a in alignments:
            for m in metrics:
                v = tab.get(a, {}).get(m)
                cells.append("–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
