"""Person crops for the gender classifier, chosen as in the SMPLify-X supplementary §9.1.

A person is classified only when the detector saw enough of the body: at least one confident
OpenPose BODY_25 joint in each of six groups — the head, the torso and each of the four limbs
(:data:`PART_GROUPS`). The crop is tight around the person: the bounding box of the confident
body joints, grown by a margin on each side (keypoints stop at the joints, the body does not),
made square about its centre so that resizing keeps the proportions. Crops whose side is under
200 px are rejected (too little detail); the rest are resampled to 224×224 (§9.2), pixels
outside the image filled with black.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._network import INPUT_SIZE

__all__ = ["PART_GROUPS", "MIN_CROP_PX", "CropBox", "crop_box", "extract_crop"]

#: BODY_25 joints of each part; a person needs a confident joint in every group.
PART_GROUPS: dict[str, tuple[int, ...]] = {
    "head": (0, 15, 16, 17, 18),  # nose, eyes, ears
    "torso": (1, 2, 5, 8, 9, 12),  # neck, shoulders, hips
    "right arm": (3, 4),  # elbow, wrist
    "left arm": (6, 7),
    "right leg": (10, 11, 22, 23, 24),  # knee, ankle, toes, heel
    "left leg": (13, 14, 19, 20, 21),
}
#: Smallest accepted crop side (pixels), §9.1.
MIN_CROP_PX = 200


@dataclass(frozen=True)
class CropBox:
    """A square crop ``[x0, x0 + side) × [y0, y0 + side)`` in image pixels, or the reason
    (``reason``, non-empty) why the person cannot be classified."""

    x0: float
    y0: float
    side: float
    reason: str = ""

    @property
    def ok(self) -> bool:
        """``True`` when the person passes the §9.1 criteria."""
        return not self.reason


def crop_box(
    body: np.ndarray,
    *,
    min_conf: float = 0.3,
    margin: float = 0.15,
    min_side: float = MIN_CROP_PX,
) -> CropBox:
    """The §9.1 crop of one person from its BODY_25 keypoints ``(≥25, 3)`` rows ``(x, y, c)``.

    A joint is confident when ``c > min_conf``. The box is the bounding box of the confident
    joints grown by ``margin`` times its larger side on every side, squared about its centre;
    ``reason`` names the first failed criterion (a part without a confident joint, or a side
    below ``min_side``).
    """
    kp = np.asarray(body, np.float64)[:25]
    if kp.shape != (25, 3):
        return CropBox(0.0, 0.0, 0.0, f"need 25 BODY_25 keypoints, got {kp.shape[0]}")
    conf = np.isfinite(kp).all(1) & (kp[:, 2] > min_conf)
    for name, ids in PART_GROUPS.items():
        if not conf[list(ids)].any():
            return CropBox(0.0, 0.0, 0.0, f"no confident {name} joint")
    pts = kp[conf, :2]
    lo, hi = pts.min(0), pts.max(0)
    extent = float(np.max(hi - lo))
    side = extent * (1.0 + 2.0 * margin)
    c = 0.5 * (lo + hi)
    box = CropBox(float(c[0] - side / 2), float(c[1] - side / 2), side)
    if side < min_side:
        reason = f"crop {side:.0f} px is smaller than {min_side:.0f} px"
        return CropBox(box.x0, box.y0, side, reason)
    return box


def extract_crop(image: np.ndarray, box: CropBox, size: int = INPUT_SIZE) -> np.ndarray:
    """The pixels of ``box`` from ``image`` ``(H, W, 3)`` uint8, resampled (bilinear) to
    ``size × size``; outside the image is black."""
    from PIL import Image

    img = Image.fromarray(np.asarray(image, np.uint8))
    x0, y0 = box.x0, box.y0
    x1, y1 = x0 + box.side, y0 + box.side
    out = img.transform(
        (size, size),
        Image.Transform.EXTENT,
        (x0, y0, x1, y1),
        resample=Image.Resampling.BILINEAR,
        fillcolor=(0, 0, 0),
    )
    return np.asarray(out, np.uint8)
