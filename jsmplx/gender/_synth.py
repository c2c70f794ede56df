"""Rendered, labelled person crops of the male and female procedural bodies (demo training data).

Bodies, poses, shapes and cameras come from :func:`jsmplx.synthetic.make_frames` with the
gendered model files; each frame is re-rendered by the z-buffer rasteriser of
:mod:`jsmplx._render` with random lighting (direction, ambient, exposure), random clothing
colours per body part (skin for head and hands, a top, trousers, shoes; short or long sleeves
and trousers) and a random background (a two-colour gradient with random boxes and pixel
noise), then cropped by the §9.1 criteria of :mod:`jsmplx.gender._crop`. Crops that fail the
criteria are dropped and counted.
"""

from __future__ import annotations

import numpy as np

from ._crop import crop_box, extract_crop
from ._network import CLASSES, INPUT_SIZE

__all__ = ["render_frames", "render_crops"]

_SKIN = (15, 22, 23, 24, 12, *range(25, 55), 20, 21)  # head, jaw, eyes, neck, fingers, wrists
_TOP = (0, 3, 6, 9, 13, 14, 16, 17)
_SLEEVE = (18, 19)  # forearms: sleeve or skin
_LEGS = (1, 2)
_SHIN = (4, 5)  # shins: trousers or skin
_FEET = (7, 8, 10, 11)


def _part_colours(rng: np.random.Generator) -> np.ndarray:
    """RGB per joint label (55, 3) in [0, 1] for one person."""
    skin = np.array([0.95, 0.78, 0.65]) * rng.uniform(0.35, 1.05) + rng.normal(0, 0.03, 3)
    top, trousers, shoes = rng.uniform(0.05, 0.95, (3, 3))
    col = np.zeros((55, 3))
    col[list(_SKIN)] = skin
    col[list(_TOP)] = top
    col[list(_SLEEVE)] = top if rng.random() < 0.6 else skin
    col[list(_LEGS)] = trousers
    col[list(_SHIN)] = trousers if rng.random() < 0.7 else skin
    col[list(_FEET)] = shoes
    return np.clip(col, 0.0, 1.0)


def _background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    a, b = rng.uniform(0, 1, (2, 3))
    t = np.linspace(0, 1, h)[:, None, None]
    img = np.broadcast_to(a + (b - a) * t, (h, w, 3)).copy()
    for _ in range(int(rng.integers(0, 6))):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        img[y0 : y0 + int(rng.integers(10, h // 2)), x0 : x0 + int(rng.integers(10, w // 2))] = (
            rng.uniform(0, 1, 3)
        )
    img += rng.normal(0, rng.uniform(0.0, 0.06), img.shape)
    return img


def render_frames(
    n: int,
    gender: str,
    seed: int = 0,
    *,
    image_size: tuple[int, int] = (256, 256),
    fill: tuple[float, float] = (0.78, 0.95),
    yaw_deg: float = 110.0,
) -> list:
    """``n`` synthetic frames (:class:`jsmplx.synthetic.Frame`) of the ``gender`` body, each
    picture rendered as described in the module docstring; the OpenPose keypoints carry 1 px
    noise, confidences in [0.35, 1] and 4 % dropped points."""
    import dataclasses

    from .. import synthetic
    from .._render import rasterize, shade

    if gender not in CLASSES:
        raise ValueError(f"gender must be one of {CLASSES}, got {gender!r}")
    path = synthetic.model_path("smplx", gender)
    with np.load(path, allow_pickle=False) as z:
        parts = np.asarray(z["face_parts"], np.int64)
        faces = np.asarray(z["f"], np.int64)
    rng = np.random.default_rng(seed)
    frames = synthetic.make_frames(
        n, seed=int(rng.integers(2**31)), image_size=image_size, focal_length=(1500.0, 6000.0),
        fill=fill, yaw_deg=yaw_deg, noise_px=1.0, confidence=(0.35, 1.0),
        drop_prob=0.04, render=False, model_file=path, prefix=f"{gender}_", jit_forward=True,
    )  # fmt: skip
    w, h = image_size
    out = []
    for fr in frames:
        gt = fr.ground_truth
        verts = gt["vertices"][0]
        ras = rasterize(verts, faces, float(gt["focal_length"]), gt["camera_center"], (w, h))
        light = (rng.uniform(-1, 1), rng.uniform(-1, 0.3), -rng.uniform(0.4, 1.5))
        inten = shade(ras, verts, faces, color=(1.0, 1.0, 1.0), light_dir=light,
                      ambient=float(rng.uniform(0.15, 0.5)))[..., :1]  # fmt: skip
        col = _part_colours(rng)[parts[np.maximum(ras.face, 0)]]
        img = np.where(ras.mask[..., None], inten * col, _background(rng, w, h))
        img = img * rng.uniform(0.7, 1.3) + rng.normal(0, 0.01, img.shape)
        img8 = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
        out.append(dataclasses.replace(fr, image=img8))
    return out


def render_crops(
    n: int,
    gender: str,
    seed: int = 0,
    *,
    image_size: tuple[int, int] = (256, 256),
    size: int = INPUT_SIZE,
    with_keypoints: bool = False,
) -> tuple[np.ndarray, int] | tuple[np.ndarray, int, np.ndarray]:
    """``n`` frames of the ``gender`` ("male"/"female") procedural body rendered
    (:func:`render_frames`) and cropped by the §9.1 criteria.

    Returns the accepted crops ``(m, size, size, 3)`` uint8 and the number of frames whose
    person failed the criteria (``m + rejected = n``). With ``with_keypoints`` also the exact
    (noise-free) BODY_25 projections in crop pixels ``(m, 25, 3)``, rows ``(x, y, visible)``:
    the ground truth the demo's scratch stage regresses as an auxiliary target.
    """
    crops, kps, rejected = [], [], 0
    for fr in render_frames(n, gender, seed, image_size=image_size):
        body = np.asarray(fr.keypoints["people"][0]["pose_keypoints_2d"]).reshape(-1, 3)
        box = crop_box(body)
        if not box.ok:
            rejected += 1
            continue
        crops.append(extract_crop(fr.image, box, size))
        gt = np.asarray(fr.ground_truth["keypoints"][0][:25], np.float64)
        xy = (gt[:, :2] - np.array([box.x0, box.y0])) * (size / box.side)
        kps.append(np.concatenate([xy, gt[:, 2:3]], axis=1))
    out = np.stack(crops) if crops else np.zeros((0, size, size, 3), np.uint8)
    if not with_keypoints:
        return out, rejected
    return out, rejected, np.stack(kps) if kps else np.zeros((0, 25, 3))
