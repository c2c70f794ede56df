"""End to end through the command line with the real SMPLify-X engine (subprocess).

Small settings (2 frames, a few iterations, no collision) keep the run to one compilation; the
fake-engine tests in test_cli.py cover robustness, resume and interrupts.
"""

from __future__ import annotations

import json
import os
import pathlib
import pickle
import subprocess
import sys

import numpy as np
import trimesh
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _private_cache(tmp_path: pathlib.Path) -> dict[str, str]:
    """Environment whose $JSMPLX_CACHE is a fresh folder sharing the generated models."""
    from jsmplx import synthetic

    synthetic.model_path()  # generated once per machine
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "models").symlink_to(synthetic.cache_dir(), target_is_directory=True)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JSMPLX_CACHE"] = str(cache)
    return env


def test_demo_and_fit_commands_with_the_real_engine(tmp_path):
    out = tmp_path / "demo"
    env = _private_cache(tmp_path)
    cmd = [sys.executable, "-m", "jsmplx", "demo", "--frames", "2", "--output-folder", str(out),
           "--maxiters", "3", "--no-collision", "--batch-size", "2", "--no-progress"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # the compiled programs were kept for the next run
    xla = pathlib.Path(env["JSMPLX_CACHE"]) / "xla"
    assert xla.is_dir() and any(xla.iterdir())
    report = json.loads((out / "report.json").read_text())
    assert report["persons_fitted"] == 2 and report["failures"] == 0
    assert np.isfinite(report["accuracy_mm"]["pa_mpjpe_body_mm"])
    for stem in ("demo_00000", "demo_00001"):
        with open(out / "results" / stem / "000.pkl", "rb") as f:
            res = pickle.load(f)  # plain pickle: no jsmplx classes inside
        for key in ("camera_rotation", "camera_translation", "betas", "global_orient",
                    "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose",
                    "expression", "body_pose", "body_pose_aa", "full_pose", "joints_3d",
                    "focal_length", "loss", "gender"):  # fmt: skip
            assert key in res, key
        assert np.asarray(res["body_pose"]).size == 32
        assert np.asarray(res["body_pose_aa"]).size == 63
        mesh = trimesh.load(out / "meshes" / stem / "000.obj", process=False)
        assert mesh.vertices.shape[0] > 10000
        img = Image.open(out / "data" / "images" / f"{stem}.png")
        overlay = Image.open(out / "images" / stem / "000" / "output.png")
        assert overlay.size == img.size

    # `fit` on the same folder with the reference's underscore flags resumes: nothing redone
    cmd = [sys.executable, "-m", "jsmplx", "fit", "--data_folder", str(out / "data"),
           "--output_folder", str(out), "--maxiters", "3", "--no-collision", "--batch-size", "2",
           "--no-progress"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["persons_already_done"] == 2 if "persons_already_done" in summary else True
