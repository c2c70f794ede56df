"""Labelling persons of a data folder with the gender classifier (supplementary §9).

For every person of ``<data>/keypoints/<stem>_keypoints.json`` the §9.1 crop of
``<data>/images/<stem>.{png,jpg,jpeg}`` is classified; a probability of at least
:data:`THRESHOLD` (0.9) for one class gives ``male`` or ``female``, anything else — a lower
confidence or a person failing the crop criteria — gives ``neutral``, so that the fit uses the
gendered model only for confident persons. The label is written into the person's JSON entry
as ``gender_pd`` with ``gender_pd_conf`` (the winning probability; ``null`` when the person was
not classified), the file rewritten atomically with every other field kept.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from ._crop import crop_box, extract_crop
from ._network import CLASSES, ResNetParams, preprocess, probabilities

__all__ = ["THRESHOLD", "gender_label", "classify_crops", "label_folder"]

#: Confidence needed for a gendered label (§9: below it the neutral model is used).
THRESHOLD = 0.9

_probs = jax.jit(probabilities)


def gender_label(probs: np.ndarray, threshold: float = THRESHOLD) -> tuple[str, float]:
    """``(label, confidence)`` of one softmax ``(p_male, p_female)``: the more probable class
    when its probability is ``>= threshold``, else ``"neutral"``; confidence = the larger one."""
    p = np.asarray(probs, np.float64)
    k = int(np.argmax(p))
    conf = float(p[k])
    return (CLASSES[k] if conf >= threshold else "neutral"), conf


def classify_crops(params: ResNetParams, crops: np.ndarray, batch_size: int = 32) -> np.ndarray:
    """Class probabilities ``(N, 2)`` (order ``CLASSES``) of uint8 crops ``(N, 224, 224, 3)``;
    batches are padded to ``batch_size`` so one compiled program serves every call."""
    crops = np.asarray(crops, np.uint8)
    out = []
    for s in range(0, len(crops), batch_size):
        chunk = crops[s : s + batch_size]
        n = len(chunk)
        if n < batch_size:
            chunk = np.concatenate([chunk, np.zeros((batch_size - n, *chunk.shape[1:]), np.uint8)])
        out.append(np.asarray(_probs(params, preprocess(chunk)))[:n])
    return np.concatenate(out) if out else np.zeros((0, len(CLASSES)))


def _image_for(images: pathlib.Path, stem: str) -> pathlib.Path | None:
    for suf in (".png", ".jpg", ".jpeg"):
        p = images / f"{stem}{suf}"
        if p.is_file():
            return p
    return None


def label_folder(
    data_folder: str | os.PathLike[str],
    params: ResNetParams | None = None,
    *,
    threshold: float = THRESHOLD,
    min_conf: float = 0.3,
    log: Callable[[str], None] | None = print,
) -> dict[str, Any]:
    """Write ``gender_pd`` / ``gender_pd_conf`` into every person of ``data_folder``'s keypoint
    files (see the module docstring); ``params`` default to the shipped demo classifier.

    A file that cannot be read, or whose image is missing or unreadable, is reported in one line
    (naming the file) and left unchanged; the other files are still labelled. Returns counts:
    ``files``, ``persons``, ``male``, ``female``, ``neutral``, ``not_classified`` (crop criteria
    failed) and ``errors`` (one-line messages).
    """
    from .._render import load_image
    from .._write import write_json
    from ._io import load_demo

    params = load_demo() if params is None else params
    root = pathlib.Path(data_folder)
    kp_dir, img_dir = root / "keypoints", root / "images"
    if not kp_dir.is_dir():
        raise FileNotFoundError(f"{kp_dir}: no keypoints folder in the data folder")
    counts: dict[str, Any] = {"files": 0, "persons": 0, "male": 0, "female": 0, "neutral": 0,
                              "not_classified": 0, "errors": []}  # fmt: skip

    def error(msg: str) -> None:
        counts["errors"].append(msg)
        if log is not None:
            log(msg)

    for path in sorted(kp_dir.glob("*_keypoints.json")):
        stem = path.name[: -len("_keypoints.json")]
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            people = data["people"]
            if not isinstance(people, list):
                raise TypeError("'people' is not a list")
        except (OSError, ValueError, KeyError, TypeError) as err:
            error(f"{path}: not an OpenPose keypoint file ({err}); left unchanged")
            continue
        ipath = _image_for(img_dir, stem)
        if ipath is None:
            error(f"{path}: no image {img_dir / stem}.png/.jpg/.jpeg; left unchanged")
            continue
        try:
            image = load_image(ipath)
        except Exception as err:  # noqa: BLE001 - one bad image fails one file
            error(f"{ipath}: not a readable image ({err}); {path.name} left unchanged")
            continue
        boxes, crops = [], []
        for person in people:
            try:
                body = np.asarray(person.get("pose_keypoints_2d", []), np.float64).reshape(-1, 3)
            except (ValueError, AttributeError):
                body = np.zeros((0, 3))
            box = crop_box(body, min_conf=min_conf)
            boxes.append(box)
            if box.ok:
                crops.append(extract_crop(image, box))
        probs = classify_crops(params, np.stack(crops)) if crops else np.zeros((0, 2))
        k = 0
        for person, box in zip(people, boxes, strict=True):
            if box.ok:
                label, conf = gender_label(probs[k], threshold)
                k += 1
                person["gender_pd"], person["gender_pd_conf"] = label, round(conf, 6)
            else:
                counts["not_classified"] += 1
                label = "neutral"
                person["gender_pd"], person["gender_pd_conf"] = label, None
            counts[label] += 1
            counts["persons"] += 1
        write_json(path, data)
        counts["files"] += 1
    if log is not None:
        log(f"gender: {counts['persons']} persons in {counts['files']} files: "
            f"{counts['male']} male, {counts['female']} female, {counts['neutral']} neutral "
            f"({counts['not_classified']} not classifiable by the crop criteria)")  # fmt: skip
    return counts
