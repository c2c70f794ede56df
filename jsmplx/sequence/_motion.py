"""Smooth synthetic motions of the embedded body, with OpenPose detections and ground truth.

A motion is a gait cycle (hips, knees, ankles, arm swing, a little spine twist) at a walking
frequency, a heading that turns smoothly (a smoothstep between two yaw angles), and a reach
(the right arm raised forward over a smooth bump in time), written as per-joint Euler angles,
clipped to the anatomical limits of :mod:`jsmplx._posegen` and converted to axis-angle. The
body walks along a straight path in front of the camera (REFERENCE §6 camera: focal ``f``,
principal point at the image centre, y down). Detections are the projected SMPLify-X keypoints
with Gaussian noise, random dropped points, a short occlusion (frames where one person is not
detected at all) and the persons listed in a random order in each frame, so identities must
come from tracking. With two persons, their paths cross in the image.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._posegen import JOINT_NAMES, clip_to_limits, euler_to_axis_angle
from .._rotations import axis_rotation as _rot

__all__ = ["SyntheticSequence", "motion_angles", "make_sequence", "write_sequence"]

_J = {n: i for i, n in enumerate(JOINT_NAMES)}


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def motion_angles(
    n_frames: int,
    *,
    fps: float = 30.0,
    step_hz: float = 0.9,
    phase: float = 0.0,
    yaw_deg: tuple[float, float] = (-30.0, 30.0),
    reach: tuple[float, float] = (0.55, 0.85),
) -> tuple[np.ndarray, np.ndarray]:
    """Body pose ``(T, 63)`` axis-angle and heading yaw ``(T,)`` (radians) of a walk that
    turns from ``yaw_deg[0]`` to ``yaw_deg[1]`` over the middle third and reaches forward
    with the right arm during the fraction ``reach`` of the sequence (module docstring)."""
    t = np.arange(n_frames) / fps
    u = np.arange(n_frames) / max(n_frames - 1, 1)
    ph = 2 * np.pi * step_hz * t + phase
    s, c = np.sin(ph), np.cos(ph)
    e = np.zeros((n_frames, 21, 3))
    e[:, _J["left_hip"], 0] = -22 * s - 4
    e[:, _J["right_hip"], 0] = 22 * s - 4
    e[:, _J["left_knee"], 0] = 8 + 32 * (0.5 + 0.5 * np.sin(ph + 1.2)) ** 2
    e[:, _J["right_knee"], 0] = 8 + 32 * (0.5 + 0.5 * np.sin(ph + np.pi + 1.2)) ** 2
    e[:, _J["left_ankle"], 0] = 6 * c
    e[:, _J["right_ankle"], 0] = -6 * c
    e[:, _J["spine1"], 1] = 5 * s
    e[:, _J["spine3"], 1] = -4 * s
    e[:, _J["left_shoulder"]] = np.stack([0 * s, 18 * s, -72 + 0 * s], -1)
    e[:, _J["right_shoulder"]] = np.stack([0 * s, 18 * s, 72 + 0 * s], -1)
    e[:, _J["left_elbow"], 1] = -22 - 8 * s
    e[:, _J["right_elbow"], 1] = 22 - 8 * s
    # reach: right arm forward and up, elbow straighter, a smooth bump in time
    lo, hi = reach
    r = np.sin(np.pi * np.clip((u - lo) / max(hi - lo, 1e-9), 0.0, 1.0)) ** 2
    target = {"right_shoulder": (0.0, 80.0, 15.0), "right_elbow": (0.0, 10.0, 0.0),
              "spine1": (12.0, 0.0, 0.0)}  # fmt: skip
    for name, xyz in target.items():
        j = _J[name]
        e[:, j] = (1 - r[:, None]) * e[:, j] + r[:, None] * np.asarray(xyz)
    yaw = np.deg2rad(yaw_deg[0] + (yaw_deg[1] - yaw_deg[0]) * _smoothstep(3 * u - 1))
    pose = euler_to_axis_angle(clip_to_limits(e)).reshape(n_frames, 63)
    return pose, yaw


@dataclass
class SyntheticSequence:
    """A synthetic video: ``frames`` (OpenPose JSON dicts, one per frame), ``truth`` (the true
    person of each detection of each frame), ``ground_truth`` (per person: ``betas``,
    ``full_pose`` (T, 165), ``transl``, ``joints`` (T, J, 3) camera frame, ``detected`` (T,)),
    ``image_size`` (W, H), ``focal_length`` and ``fps``."""

    frames: list[dict]
    truth: list[list[int]]
    ground_truth: list[dict[str, np.ndarray]]
    image_size: tuple[int, int]
    focal_length: float
    fps: float
    names: list[str] = field(default_factory=list)


def make_sequence(
    n_frames: int,
    *,
    persons: int = 1,
    seed: int = 0,
    fps: float = 30.0,
    noise_px: float = 3.0,
    drop_prob: float = 0.1,
    occlusion: int = 6,
    image_size: tuple[int, int] = (640, 480),
    focal_length: float = 5000.0,
    model_file: str | pathlib.Path | None = None,
    prefix: str = "seq_",
) -> SyntheticSequence:
    """A synthetic video of ``persons`` (1 or 2) walking bodies (module docstring).

    Person 0 walks left to right; person 1, 30 % farther away, right to left, at up to 1 m/s,
    so their paths cross at mid-sequence. For ``occlusion`` frames around the middle (one
    person: around the first third) the farthest person is not detected at all.
    ``drop_prob`` drops single points, ``noise_px`` is the Gaussian noise of the points.
    """
    import jax
    import jax.numpy as jnp
    from scipy.spatial.transform import Rotation

    from .. import SMPLXParams, forward, load_model
    from ..synthetic import model_path
    from ..synthetic._frames import _hand_poses, _openpose_order, keypoint_json, project

    if persons not in (1, 2):
        raise ValueError(f"persons must be 1 or 2, got {persons}")
    path = pathlib.Path(model_file) if model_file is not None else model_path()
    model = load_model(path, use_pca=False, flat_hand_mean=True, use_face_contour=True)
    dt = model.v_template.dtype
    rng = np.random.default_rng(seed)
    w, h = image_size
    center = np.array([w / 2.0, h / 2.0])
    t = np.arange(n_frames)
    run = jax.jit(jax.vmap(lambda p: forward(model, p).joints))
    gts = []
    for p in range(persons):
        depth = focal_length * 1.7 / (0.62 * h) * (1.0 + 0.3 * p)
        # walk at up to 1 m/s, crossing x = 0 at mid-sequence, within ±28 % of the width
        half = 0.28 * w * depth / focal_length
        speed = min(1.0, 2 * half * fps / max(n_frames - 1, 1))
        sign = 1.0 if p == 0 else -1.0
        x = sign * speed * (t - (n_frames - 1) / 2) / fps
        yaw0 = (-35.0, 25.0) if p == 0 else (30.0, -20.0)
        pose, yaw = motion_angles(
            n_frames, fps=fps, phase=float(rng.uniform(0, 2 * np.pi)), yaw_deg=yaw0
        )
        orient = np.stack([
            Rotation.from_matrix(_rot(0, np.pi) @ _rot(1, float(a))).as_rotvec() for a in yaw
        ])  # fmt: skip
        betas = np.clip(rng.standard_normal(model.num_betas), -2.0, 2.0)
        lh, rh = _hand_poses(rng, 1, "left")[0], _hand_poses(rng, 1, "right")[0]
        bob = 0.015 * np.cos(2 * np.pi * 2 * 0.9 * t / fps)
        transl = np.stack([x, bob, np.full(n_frames, depth)], -1)
        params = SMPLXParams(
            betas=jnp.asarray(np.tile(betas, (n_frames, 1)), dt),
            expression=jnp.zeros((n_frames, model.num_expression_coeffs), dt),
            global_orient=jnp.asarray(orient, dt),
            body_pose=jnp.asarray(pose, dt),
            left_hand_pose=jnp.asarray(np.tile(lh, (n_frames, 1)), dt),
            right_hand_pose=jnp.asarray(np.tile(rh, (n_frames, 1)), dt),
            jaw_pose=jnp.zeros((n_frames, 3), dt),
            leye_pose=jnp.zeros((n_frames, 3), dt),
            reye_pose=jnp.zeros((n_frames, 3), dt),
            transl=jnp.asarray(transl, dt),
        )
        joints = np.asarray(run(params), np.float64)
        mid = 0.5 * (joints[0].max(0) + joints[0].min(0)) - transl[0]
        transl = transl - np.array([mid[0], mid[1], 0.0])
        joints = joints - np.array([mid[0], mid[1], 0.0])
        full = np.concatenate(
            [orient, pose, np.zeros((n_frames, 9)), np.tile(np.r_[lh, rh], (n_frames, 1))], 1
        )
        gts.append(dict(betas=betas, full_pose=full, transl=transl, joints=joints,
                        detected=np.ones(n_frames, bool)))  # fmt: skip
    occ_at = n_frames // 2 if persons == 2 else n_frames // 3
    occ = np.arange(max(occ_at - occlusion // 2, 0), min(occ_at - occlusion // 2 + occlusion,
                                                         n_frames))  # fmt: skip
    gts[-1]["detected"][occ] = False
    frames, truth = [], []
    for i in range(n_frames):
        people, who = [], []
        for p in range(persons):
            if not gts[p]["detected"][i]:
                continue
            xy = project(_openpose_order(gts[p]["joints"][i]), focal_length, center)
            vis = np.all((xy >= 0) & (xy < np.array([w, h])), 1)
            vis &= rng.random(len(xy)) >= drop_prob
            noisy = xy + noise_px * rng.standard_normal(xy.shape)
            kp = np.where(vis[:, None], np.c_[noisy, np.ones(len(xy))], 0.0)
            people.append(keypoint_json(kp))
            who.append(p)
        order = rng.permutation(len(people))
        frames.append({"version": 1.3, "people": [people[k] for k in order]})
        truth.append([who[k] for k in order])
    names = [f"{prefix}{i:05d}" for i in range(n_frames)]
    return SyntheticSequence(frames, truth, gts, (w, h), float(focal_length), float(fps), names)


def write_sequence(seq: SyntheticSequence, folder: str | pathlib.Path) -> pathlib.Path:
    """Write a :class:`SyntheticSequence` as a data folder: ``keypoints/<name>_keypoints.json``
    per frame, ``images/<name>.png`` (blank, of the image size), and the ground truth in
    ``ground_truth/sequence.npz`` (``person<p>.<key>`` arrays, ``truth`` per detection,
    ``image_size``, ``focal_length``, ``fps``)."""
    import json

    from PIL import Image

    from .._write import atomic_write_bytes, write_npz

    root = pathlib.Path(folder)
    for sub in ("images", "keypoints", "ground_truth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    blank = Image.new("RGB", seq.image_size, (40, 44, 52))
    for name, fr in zip(seq.names, seq.frames, strict=True):
        blank.save(root / "images" / f"{name}.png")
        atomic_write_bytes(
            root / "keypoints" / f"{name}_keypoints.json", json.dumps(fr).encode(), fsync=False
        )
    gt: dict[str, Any] = {}
    for p, d in enumerate(seq.ground_truth):
        for k, v in d.items():
            gt[f"person{p}.{k}"] = v
    n = max((len(x) for x in seq.truth), default=0)
    gt["truth"] = np.array([x + [-1] * (n - len(x)) for x in seq.truth], np.int64).reshape(-1, n)
    gt.update(image_size=np.asarray(seq.image_size), focal_length=seq.focal_length, fps=seq.fps)
    write_npz(root / "ground_truth" / "sequence.npz", gt)
    return root
