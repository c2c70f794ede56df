"""The fixed synthetic evaluation set: procedural bodies with exact and with corrupted 2D.

Frames come from :func:`jsmplx.synthetic.make_frames` (random body, hand, jaw and eye poses,
shapes and expressions, body turned up to ``yaw_deg``), split evenly over a few focal lengths,
each group drawn from its own child of one ``numpy`` seed sequence, so the set is a pure function
of ``(n_frames, seed, options)``. The exact 2D targets are the clean projections (confidence 1,
0 outside the image); the noisy copy adds, in this order, Gaussian pixel noise, a random
confidence per point, dropped points (confidence 0) and *wrong-confidence* points: detections
moved far from the truth while keeping a high confidence, which the robust data term (GMoF)
must absorb.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from . import openpose
from .openpose import keypoints_to_targets

__all__ = ["NoiseOptions", "EvalSet", "make_eval_set", "corrupt_targets", "openpose_to_targets"]


@dataclasses.dataclass(frozen=True)
class NoiseOptions:
    """Corruption of the exact 2D targets (pixels).

    ``pixel_sigma`` Gaussian noise per coordinate; ordinary points get a confidence uniform in
    ``confidence``; a fraction ``drop`` of the visible points is missing (0, 0, 0); a fraction
    ``wrong`` is moved by ``wrong_offset_px`` (uniform range, random direction) with a confidence
    uniform in ``wrong_confidence``.
    """

    pixel_sigma: float = 3.0
    confidence: tuple[float, float] = (0.6, 1.0)
    drop: float = 0.1
    wrong: float = 0.05
    wrong_offset_px: tuple[float, float] = (25.0, 80.0)
    wrong_confidence: tuple[float, float] = (0.7, 1.0)


@dataclasses.dataclass(frozen=True)
class EvalSet:
    """``N`` single-person frames with ground truth (camera frame, metres).

    ``targets_exact`` / ``targets_noisy`` ``(N, T, 3)`` SMPLify-X targets ``(x, y, c)``
    (T = 118, or 135 with the face contour); ``image_sizes`` ``(N, 2)`` ``(W, H)``;
    ``focal_lengths`` ``(N,)``; ``joints`` ``(N, 144, 3)`` and ``vertices`` ``(N, V, 3)`` of the
    true body (SMPL-X layout with contour: its first 127 joints are those of a contour-free
    model); ``params`` the true parameters, each ``(N, …)``.
    """

    seed: int
    targets_exact: np.ndarray
    targets_noisy: np.ndarray
    image_sizes: np.ndarray
    focal_lengths: np.ndarray
    joints: np.ndarray
    vertices: np.ndarray
    params: dict[str, np.ndarray]
    noise: NoiseOptions

    def __len__(self) -> int:
        return int(self.targets_exact.shape[0])

    def targets(self, noisy: bool) -> np.ndarray:
        """The noisy or the exact targets."""
        return self.targets_noisy if noisy else self.targets_exact

    def subset(self, index: Sequence[int] | slice | np.ndarray) -> EvalSet:
        """The frames ``index`` (numpy indexing of the leading axis)."""
        pick = lambda x: np.asarray(x)[index]  # noqa: E731
        return dataclasses.replace(
            self,
            targets_exact=pick(self.targets_exact),
            targets_noisy=pick(self.targets_noisy),
            image_sizes=pick(self.image_sizes),
            focal_lengths=pick(self.focal_lengths),
            joints=pick(self.joints),
            vertices=pick(self.vertices),
            params={k: pick(v) for k, v in self.params.items()},
        )

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write the set as one ``.npz`` (no pickles); read it back with :meth:`load`."""
        arrays: dict[str, Any] = {
            "seed": np.asarray(self.seed),
            "targets_exact": self.targets_exact,
            "targets_noisy": self.targets_noisy,
            "image_sizes": self.image_sizes,
            "focal_lengths": self.focal_lengths,
            "joints": self.joints,
            "vertices": self.vertices,
        }
        arrays.update({f"param_{k}": v for k, v in self.params.items()})
        for f in dataclasses.fields(NoiseOptions):
            arrays[f"noise_{f.name}"] = np.asarray(getattr(self.noise, f.name))
        p = pathlib.Path(path)
        np.savez_compressed(p, **arrays)
        return p

    @classmethod
    def load(cls, path: str | pathlib.Path) -> EvalSet:
        """Read a set written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        noise = NoiseOptions(
            **{
                f.name: (
                    tuple(d[f"noise_{f.name}"].tolist())
                    if d[f"noise_{f.name}"].ndim
                    else float(d[f"noise_{f.name}"])
                )
                for f in dataclasses.fields(NoiseOptions)
            }
        )
        return cls(
            seed=int(d["seed"]),
            targets_exact=d["targets_exact"],
            targets_noisy=d["targets_noisy"],
            image_sizes=d["image_sizes"],
            focal_lengths=d["focal_lengths"],
            joints=d["joints"],
            vertices=d["vertices"],
            params={k[6:]: v for k, v in d.items() if k.startswith("param_")},
            noise=noise,
        )


def openpose_to_targets(keypoints: np.ndarray, use_face_contour: bool = False) -> np.ndarray:
    """``(…, 137, 3)`` OpenPose points (BODY_25, left hand, right hand, face 70) → the
    ``(…, 118|135, 3)`` SMPLify-X targets of :func:`jsmplx.openpose.keypoints_to_targets`."""
    k = np.asarray(keypoints, np.float64)
    return keypoints_to_targets(
        k[..., :25, :], k[..., 25:46, :], k[..., 46:67, :], k[..., 67:137, :], use_face_contour
    )


def corrupt_targets(
    targets: np.ndarray, noise: NoiseOptions, rng: np.random.Generator
) -> np.ndarray:
    """A corrupted copy of exact targets ``(N, T, 3)``: pixel noise, confidences, dropped and
    wrong-confidence points (:class:`NoiseOptions`). Points with confidence 0 stay missing."""
    t = np.array(targets, np.float64)
    shape = t.shape[:-1]
    seen = t[..., 2] > 0
    xy = t[..., :2] + noise.pixel_sigma * rng.standard_normal(shape + (2,))
    conf = rng.uniform(*noise.confidence, size=shape)
    u = rng.random(shape)
    drop = u < noise.drop
    wrong = (u >= noise.drop) & (u < noise.drop + noise.wrong)
    ang = rng.uniform(0.0, 2 * np.pi, size=shape)
    dist = rng.uniform(*noise.wrong_offset_px, size=shape)
    xy = np.where(
        wrong[..., None], xy + dist[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1), xy
    )
    conf = np.where(wrong, rng.uniform(*noise.wrong_confidence, size=shape), conf)
    keep = seen & ~drop
    return np.where(keep[..., None], np.concatenate([xy, conf[..., None]], -1), 0.0)


def make_eval_set(
    n_frames: int = 100,
    seed: int = 0,
    *,
    focal_lengths: Sequence[float] = (1000.0, 2500.0, 5000.0),
    image_size: tuple[int, int] = (640, 640),
    yaw_deg: float = 60.0,
    noise: NoiseOptions = NoiseOptions(),
    use_face_contour: bool = False,
    model_file: str | pathlib.Path | None = None,
) -> EvalSet:
    """The fixed evaluation set: ``n_frames`` frames, frame ``i`` at focal length
    ``focal_lengths[i % len(focal_lengths)]`` (pixels; the distance follows from the body
    filling 55–85 % of the image height), each focal group generated by
    :func:`jsmplx.synthetic.make_frames` from a child of ``numpy.random.SeedSequence(seed)``,
    the noise from the last child. Deterministic; no images are rendered.
    """
    from .synthetic import make_frames

    if n_frames < 1:
        raise ValueError("n_frames must be >= 1")
    focals = [float(f) for f in focal_lengths]
    children = np.random.SeedSequence(seed).spawn(len(focals) + 1)
    groups = [np.arange(k, n_frames, len(focals)) for k in range(len(focals))]
    order = np.empty(n_frames, np.int64)
    per: list[Any] = []
    pos = 0
    for k, idx in enumerate(groups):
        if idx.size == 0:
            continue
        frames = make_frames(
            int(idx.size),
            seed=int(children[k].generate_state(1)[0]),
            image_size=image_size,
            focal_length=focals[k],
            yaw_deg=yaw_deg,
            render=False,
            prefix=f"eval_f{int(focals[k])}_",
            model_file=model_file,
        )
        per.extend(frames)
        order[idx] = np.arange(pos, pos + idx.size)
        pos += idx.size
    frames = [per[i] for i in order]
    gt = [f.ground_truth for f in frames]
    exact = openpose_to_targets(np.stack([g["keypoints"][0] for g in gt]), use_face_contour)
    rng = np.random.default_rng(children[-1])
    noisy = corrupt_targets(exact, noise, rng)
    keys = ("betas", "expression", "global_orient", "body_pose", "left_hand_pose",
            "right_hand_pose",
            "jaw_pose", "leye_pose", "reye_pose", "transl", "full_pose")  # fmt: skip
    assert exact.shape[1] == openpose.NUM_TARGETS[use_face_contour]
    return EvalSet(
        seed=int(seed),
        targets_exact=exact,
        targets_noisy=noisy,
        image_sizes=np.stack([np.asarray(g["image_size"], np.float64) for g in gt]),
        focal_lengths=np.asarray([float(g["focal_length"]) for g in gt]),
        joints=np.stack([g["joints"][0] for g in gt]),
        vertices=np.stack([g["vertices"][0] for g in gt]),
        params={k: np.stack([g[k][0] for g in gt]) for k in keys},
        noise=noise,
    )
