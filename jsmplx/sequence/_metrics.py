"""Accuracy of fitted tracks against ground truth: PA-MPJPE, acceleration error, shape spread.

The acceleration error is the one video body-estimation papers report (e.g. HMMR, VIBE): the
mean over frames and joints of ``‖Δ²J_pred − Δ²J_true‖`` with ``Δ²J_t = J_{t+1} − 2J_t +
J_{t−1}`` on root-relative 3D joints, in mm/frame². PA-MPJPE aligns each frame by a
similarity Procrustes (:func:`jsmplx.evaluate.pa_mpjpe`).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float

from ..evaluate import pa_mpjpe
from ._temporal import difference

__all__ = ["acceleration_error", "sequence_metrics"]


def acceleration_error(
    pred: Float[np.ndarray, "T J 3"], gt: Float[np.ndarray, "T J 3"]
) -> Float[np.ndarray, " Tm2"]:
    """Per-frame acceleration error (module docstring), in the units of the joints per
    frame², for frames 1 … T−2."""
    rel_p = np.asarray(pred) - np.asarray(pred)[:, :1]
    rel_g = np.asarray(gt) - np.asarray(gt)[:, :1]
    acc = np.asarray(difference(rel_p, 2)) - np.asarray(difference(rel_g, 2))
    return np.linalg.norm(acc, axis=-1).mean(-1)


def sequence_metrics(
    joints: Float[np.ndarray, "T J 3"],
    gt_joints: Float[np.ndarray, "T J 3"],
    betas: Float[np.ndarray, "T B"] | None = None,
    joint_ids: slice | np.ndarray = slice(0, 22),
) -> dict[str, float]:
    """``pa_mpjpe_mm``, ``accel_error_mm`` (mm/frame²) on the body skeleton joints (metres
    in), and ``betas_std`` (mean over coefficients of the standard deviation of per-frame
    betas along the track) when ``betas`` are given."""
    p, g = np.asarray(joints)[:, joint_ids], np.asarray(gt_joints)[:, joint_ids]
    out = {
        "pa_mpjpe_mm": float(np.mean(pa_mpjpe(p, g)) * 1000.0),
        "accel_error_mm": float(np.mean(acceleration_error(p, g)) * 1000.0),
    }
    if betas is not None:
        out["betas_std"] = float(np.asarray(betas).std(0).mean())
    return out
