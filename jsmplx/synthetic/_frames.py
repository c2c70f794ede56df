"""Synthetic frames with ground truth: random bodies, cameras, pictures and OpenPose keypoints.

Each person gets a plausible random pose (body from ``jsmplx._posegen``, fingers from the
curl model of the hand PCA, jaw opening, eye rotations), shape and expression, is placed in
front of a pinhole camera (REFERENCE §6: focal f, principal point at the image centre, camera
rotation identity, camera looking down +z with y down, so the body's root is turned by π about
x) and posed through ``jsmplx.forward`` of the procedural model. The OpenPose keypoints are the
projected output joints through the SMPLify-X map (``jsmplx.openpose``); noise, confidences,
dropped points and occluders are applied on top, and the ground truth keeps the exact, clean
projection. The picture is a flat-shaded painter's rendering of the meshes (no detector should
need more).
"""

from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass, field

import numpy as np

from .._rotations import axis_rotation as _rot

__all__ = ["Frame", "make_frames", "write_frames", "project", "keypoint_json"]


@dataclass
class Frame:
    """One synthetic image: ``name``, ``image`` (H, W, 3) uint8, the OpenPose JSON dict
    ``keypoints`` and the ``ground_truth`` arrays (leading axis = person)."""

    name: str
    image: np.ndarray
    keypoints: dict
    ground_truth: dict[str, np.ndarray] = field(default_factory=dict)


def project(points: np.ndarray, focal: float, center: np.ndarray) -> np.ndarray:
    """Pinhole projection (…, 3) → (…, 2): ``u = f X/Z + cx``, ``v = f Y/Z + cy``."""
    return focal * points[..., :2] / points[..., 2:3] + center


def _axis_angle(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


def _hand_poses(rng: np.random.Generator, n: int, side: str) -> np.ndarray:
    """Absolute finger poses (n, 45) from the same curl model as the hand PCA."""
    from ._shape import _flex_axes
    from ._spec import build_design

    d = build_design()
    axes = np.stack(_flex_axes(d, side))
    limits = np.tile(np.deg2rad([90.0, 100.0, 70.0]), 5)
    limits[12:] = np.deg2rad([50.0, 60.0, 70.0])
    grip = rng.beta(1.3, 2.0, size=(n, 1))
    per = np.clip(grip + 0.15 * rng.standard_normal((n, 5)), 0.0, 1.0)
    curl = np.repeat(per, 3, axis=1) * limits * (0.8 + 0.4 * rng.random((n, 15)))
    return (curl[:, :, None] * axes[None]).reshape(n, 45)


def keypoint_json(kp: np.ndarray) -> dict:
    """OpenPose person dict from (137, 3) points: BODY_25, left hand, right hand, face 70."""

    def flat(a: np.ndarray) -> list[float]:
        return [float(x) for x in a.reshape(-1)]

    return {
        "person_id": [-1],
        "pose_keypoints_2d": flat(kp[:25]),
        "face_keypoints_2d": flat(kp[67:137]),
        "hand_left_keypoints_2d": flat(kp[25:46]),
        "hand_right_keypoints_2d": flat(kp[46:67]),
        "pose_keypoints_3d": [],
        "face_keypoints_3d": [],
        "hand_left_keypoints_3d": [],
        "hand_right_keypoints_3d": [],
    }


def _openpose_order(joints: np.ndarray) -> np.ndarray:
    """(…, J, 3) output joints (with contour) → (…, 137, 3): body, hands, face 0..69."""
    from .. import openpose

    m = openpose.model_joint_map("smplx", use_face_contour=True)  # 135 = 25+21+21+51+17
    t = joints[..., m, :]
    pupils = joints[..., [24, 23], :]  # OpenPose face 68 = right pupil, 69 = left pupil
    return np.concatenate([t[..., :67, :], t[..., 118:135, :], t[..., 67:118, :], pupils], -2)


def _render(image_size, verts_list, faces, focal, center, occluders) -> np.ndarray:
    from PIL import Image, ImageDraw

    w, h = image_size
    img = Image.new("RGB", (w, h), (40, 44, 52))
    draw = ImageDraw.Draw(img)
    tris = [v[faces] for v in verts_list]
    if tris:
        tri = np.concatenate(tris)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        view = -tri.mean(1) / np.linalg.norm(tri.mean(1), axis=1, keepdims=True)
        lam = np.einsum("ij,ij->i", n, view)
        uv = project(tri, focal, center)
        order = np.argsort(-tri[:, :, 2].mean(1), kind="stable")  # far to near
        for i in order:
            if lam[i] <= 0:
                continue
            g = int(60 + 180 * lam[i])
            draw.polygon([tuple(p) for p in uv[i]], fill=(g, int(g * 0.9), int(g * 0.8)))
    for x0, y0, x1, y1 in occluders:
        draw.rectangle([x0, y0, x1, y1], fill=(90, 90, 90))
    return np.asarray(img)


def make_frames(
    n: int,
    seed: int = 0,
    *,
    persons: int = 1,
    image_size: tuple[int, int] = (640, 640),
    focal_length: float | tuple[float, float] = 5000.0,
    fill: tuple[float, float] = (0.55, 0.85),
    yaw_deg: float = 45.0,
    noise_px: float = 0.0,
    confidence: tuple[float, float] = (1.0, 1.0),
    drop_prob: float = 0.0,
    occlusion_prob: float = 0.0,
    render: bool = True,
    prefix: str = "synth_",
    model_file: str | pathlib.Path | None = None,
    jit_forward: bool = True,
) -> list[Frame]:
    """``n`` synthetic frames with ground truth (see the module docstring).

    ``persons`` bodies per image, side by side; ``focal_length`` a value or a (lo, hi) range;
    ``fill`` the range of the person's height as a fraction of the image height (sets the
    distance); ``yaw_deg`` the largest body turn about the vertical. Keypoints get Gaussian
    ``noise_px`` noise, confidences uniform in ``confidence``, each point is missing (0, 0, 0)
    with ``drop_prob``, and with ``occlusion_prob`` a grey box hides a random part of the image
    and the points under it. Points outside the image are missing. Ground truth per frame:
    all parameters (hand poses absolute, 45 axis-angle each, ``flat_hand_mean``), ``full_pose``
    (165), ``joints`` (P, 144, 3) and ``vertices`` in camera coordinates, ``keypoints`` (P, 137,
    3) exact projections in OpenPose order with visibility, ``focal_length``,
    ``camera_center``, ``camera_rotation``, ``camera_translation`` and ``image_size``.
    ``jit_forward`` (default) compiles the body model's forward pass once; ``False`` runs it
    op by op, which compiles each primitive on its own the first time: 8 frames of the
    official-size body in a fresh process took 13.6 s against 4.5–5.2 s compiled
    (``python -m benchmarks.synthetic --first-call``, 2-core CPU). Both give the same bodies
    within float32 round-off (2e-6 m).
    """
    import jax.numpy as jnp

    from .. import SMPLXParams, forward, load_model
    from .._posegen import sample_body_poses
    from ._build import model_path

    path = pathlib.Path(model_file) if model_file is not None else model_path()
    dtype = jnp.float64 if jnp.zeros(()).dtype == jnp.float64 else jnp.float32  # x64 if enabled
    model = load_model(path, use_pca=False, flat_hand_mean=True, use_face_contour=True, dtype=dtype)
    faces = np.asarray(model.faces)
    if jit_forward:
        import jax

        forward = jax.jit(forward)  # noqa: F811 - the same function, compiled once
    rng = np.random.default_rng(seed)
    total = n * persons
    body = sample_body_poses(total, int(rng.integers(2**31)))
    lh, rh = _hand_poses(rng, total, "left"), _hand_poses(rng, total, "right")
    w, h = image_size
    center = np.array([w / 2.0, h / 2.0])
    frames = []
    for i in range(n):
        f = float(focal_length if np.isscalar(focal_length) else rng.uniform(*focal_length))
        gt: dict[str, list] = {k: [] for k in (
            "betas", "expression", "global_orient", "body_pose", "left_hand_pose",
            "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose", "transl", "full_pose",
            "joints", "vertices", "keypoints")}  # fmt: skip
        verts_list = []
        people = []
        occluders = []
        slots = (np.arange(persons) - (persons - 1) / 2) / max(persons, 1)
        for p in range(persons):
            k = i * persons + p
            betas = np.clip(rng.standard_normal(10), -2.5, 2.5)
            expr = np.clip(0.7 * rng.standard_normal(10), -2.0, 2.0)
            jaw = np.array([rng.uniform(0.0, 0.3), rng.normal(0, 0.03), rng.normal(0, 0.03)])
            leye, reye = rng.normal(0, 0.1, 3), rng.normal(0, 0.1, 3)
            r = _rot(0, np.pi) @ _rot(1, np.deg2rad(rng.uniform(-yaw_deg, yaw_deg)))
            r = r @ _rot(0, np.deg2rad(rng.normal(0, 5))) @ _rot(2, np.deg2rad(rng.normal(0, 4)))
            orient = _axis_angle(r)
            depth = f * 1.7 / (rng.uniform(*fill) * h)
            params = dict(betas=betas, expression=expr, global_orient=orient,
                          body_pose=body[k], left_hand_pose=lh[k], right_hand_pose=rh[k],
                          jaw_pose=jaw, leye_pose=leye, reye_pose=reye)  # fmt: skip
            jp = {a: jnp.asarray(b) for a, b in params.items()}
            rest = forward(model, SMPLXParams(**jp))
            j0 = np.asarray(rest.joints, np.float64)
            mid = 0.5 * (j0.max(0) + j0.min(0))
            lateral = slots[p] * w * depth / f * 0.9 if persons > 1 else 0.0
            transl = np.array([lateral, 0.0, depth]) - mid
            out = forward(model, SMPLXParams(**jp, transl=jnp.asarray(transl)))
            joints = np.asarray(out.joints, np.float64)
            verts = np.asarray(out.vertices, np.float64)
            kp_xy = project(_openpose_order(joints), f, center)
            inside = np.all((kp_xy >= 0) & (kp_xy < np.array([w, h])), axis=1)
            kp = np.c_[kp_xy, inside.astype(np.float64)]
            for key, val in params.items():
                gt[key].append(val)
            gt["transl"].append(transl)
            gt["full_pose"].append(np.asarray(out.full_pose, np.float64))
            gt["joints"].append(joints)
            gt["vertices"].append(verts)
            gt["keypoints"].append(kp)
            verts_list.append(verts)
            people.append(kp.copy())
        if occlusion_prob > 0 and rng.random() < occlusion_prob:
            cx, cy = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
            bw, bh = rng.uniform(0.1, 0.3) * w, rng.uniform(0.1, 0.3) * h
            occluders.append((cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2))
        persons_json = []
        for kp in people:
            vis = kp[:, 2] > 0
            for x0, y0, x1, y1 in occluders:
                vis &= ~((kp[:, 0] >= x0) & (kp[:, 0] <= x1) & (kp[:, 1] >= y0) & (kp[:, 1] <= y1))
            vis &= rng.random(len(kp)) >= drop_prob
            noisy = kp[:, :2] + noise_px * rng.standard_normal((len(kp), 2))
            conf = rng.uniform(*confidence, size=len(kp))
            det = np.where(vis[:, None], np.c_[noisy, conf], 0.0)
            persons_json.append(keypoint_json(det))
        name = f"{prefix}{i:05d}"
        image = (
            _render(image_size, verts_list, faces, f, center, occluders)
            if render
            else np.zeros((h, w, 3), np.uint8)
        )
        gt_arrays = {k: np.stack(v) for k, v in gt.items()}
        gt_arrays.update(
            focal_length=np.array(f), camera_center=center, camera_rotation=np.eye(3),
            camera_translation=np.zeros(3), image_size=np.array([w, h]),
            flat_hand_mean=np.array(True), seed=np.array(seed),
        )  # fmt: skip
        frames.append(Frame(name, image, {"version": 1.3, "people": persons_json}, gt_arrays))
    return frames


def write_frames(frames: list[Frame], folder: str | pathlib.Path) -> pathlib.Path:
    """Write frames in the data-folder layout: images/NAME.png, keypoints/NAME_keypoints.json,
    ground_truth/NAME.npz. Returns the folder."""
    from PIL import Image

    root = pathlib.Path(folder)
    for sub in ("images", "keypoints", "ground_truth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for fr in frames:
        Image.fromarray(fr.image).save(root / "images" / f"{fr.name}.png")
        (root / "keypoints" / f"{fr.name}_keypoints.json").write_text(json.dumps(fr.keypoints))
        np.savez_compressed(root / "ground_truth" / f"{fr.name}.npz", **fr.ground_truth)
    return root
