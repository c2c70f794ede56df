"""Animation files in the AMASS SMPL-X layout.

An AMASS SMPL-X ``.npz`` holds per sequence of ``T`` frames (REFERENCE §11): ``poses`` (T, 165)
axis-angle in the SMPL-X full-pose order (root 3, body 63, jaw 3, eyes 6, hands 90), ``trans``
(T, 3), ``betas``, ``gender``, ``mocap_frame_rate`` (the SMPL+H release of AMASS spells it
``mocap_framerate``), ``surface_model_type = "smplx"`` and the same pose split as
``root_orient`` (T, 3), ``pose_body`` (T, 63), ``pose_jaw`` (T, 3), ``pose_eye`` (T, 6),
``pose_hand`` (T, 90). Public descriptions checked: the key list and shapes of the AMASS
SMPL+H files (``poses`` with the root in columns 0–2 and the body in 3–65, ``trans``,
``betas``, ``gender``, ``mocap_framerate``), e.g. the loaders described in the fairmotion and
human_body_prior tutorials; the SMPL-X Blender add-on (Meshcapade ``SMPL_blender_addon``,
README: "animated body from animation .npz file (AMASS or SMPL-X)"); and a Blender SMPL-X
exporter (``Renforce-Dynamics/blender_bvh2npz``, SMPLX_exporter README) listing ``gender``,
``surface_model_type``, ``mocap_frame_rate``, ``betas``, ``root_orient``, ``trans`` and the
split pose fields.

``trans`` is the model translation: the joints of frame ``t`` are
``forward(betas, poses[t]).joints`` (with zero translation) ``+ trans[t]``. jsmplx fits in the
camera frame (y down, z forward), so the files are in camera coordinates.
"""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np
from jaxtyping import Float

from .._write import write_npz

__all__ = ["amass_arrays", "write_amass", "read_amass", "POSE_SLICES"]

POSE_SLICES = {
    "root_orient": slice(0, 3),
    "pose_body": slice(3, 66),
    "pose_jaw": slice(66, 69),
    "pose_eye": slice(69, 75),
    "pose_hand": slice(75, 165),
}
"""Columns of the 165-D SMPL-X full pose (REFERENCE §2) of each AMASS split field."""


def amass_arrays(
    poses: Float[np.ndarray, "T 165"],
    trans: Float[np.ndarray, "T 3"],
    betas: Float[np.ndarray, " B"],
    *,
    gender: str = "neutral",
    frame_rate: float = 30.0,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The arrays of an AMASS SMPL-X file (module docstring) from the full poses (absolute
    hand poses, i.e. with the hand mean added), translations and the one shape of a track.
    ``extra`` arrays (e.g. ``missing`` flags) are added under their own names."""
    poses = np.asarray(poses, np.float64)
    trans = np.asarray(trans, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 165:
        raise ValueError(f"poses must be (T, 165), got {poses.shape}")
    if trans.shape != (poses.shape[0], 3):
        raise ValueError(f"trans must be ({poses.shape[0]}, 3), got {trans.shape}")
    out: dict[str, Any] = {
        "poses": poses,
        "trans": trans,
        "betas": np.asarray(betas, np.float64).reshape(-1),
        "gender": str(gender),
        "mocap_frame_rate": np.asarray(float(frame_rate)),
        "mocap_framerate": np.asarray(float(frame_rate)),
        "surface_model_type": "smplx",
    }
    for k, s in POSE_SLICES.items():
        out[k] = poses[:, s]
    for k, v in (extra or {}).items():
        if k not in out:
            out[k] = np.asarray(v)
    return out


def write_amass(path: str | pathlib.Path, arrays: dict[str, Any]) -> pathlib.Path:
    """Write :func:`amass_arrays` to ``path`` (atomic, loadable without ``allow_pickle``)."""
    write_npz(path, arrays)
    return pathlib.Path(path)


def read_amass(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read an AMASS-layout ``.npz`` (no pickles) into a dict of arrays."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
