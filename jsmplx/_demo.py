"""Synthetic data for ``jsmplx demo``: frames of the procedural body with ground truth.

Writes the reference data-folder layout (``images/``, ``keypoints/``) from
:func:`jsmplx.synthetic.make_frames`, plus the ground truth twice: ``ground_truth/<stem>.npz``
with every person (as :func:`jsmplx.synthetic.write_frames` stores it) and
``ground_truth/<stem>/<person:03d>.npz`` with ``joints_3d`` / ``vertices`` per person, which
``jsmplx evaluate`` reads.
"""

from __future__ import annotations

import os
import pathlib
import tempfile

import numpy as np

from . import synthetic

__all__ = ["write_demo_frames"]


def write_demo_frames(
    data_folder: pathlib.Path, n_frames: int, *, seed: int = 0, focal_length: float = 5000.0
) -> None:
    """Write ``n_frames`` synthetic single-person frames (exact 2D keypoints) to ``data_folder``.

    The ground-truth joints are the 127 output joints without the face contour (the fit's
    default layout); meshes share the procedural body's topology.
    """
    frames = synthetic.make_frames(n_frames, seed, focal_length=focal_length, prefix="demo_")
    root = synthetic.write_frames(frames, data_folder)
    for fr in frames:
        gt = fr.ground_truth
        folder = root / "ground_truth" / fr.name
        folder.mkdir(parents=True, exist_ok=True)
        for p in range(gt["joints"].shape[0]):
            fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp.npz")
            os.close(fd)
            np.savez(tmp, joints_3d=gt["joints"][p, :127], vertices=gt["vertices"][p])
            os.replace(tmp, folder / f"{p:03d}.npz")
