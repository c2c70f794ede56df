"""Tracking persons across the frames of a video: OpenPose ``person_id`` or Hungarian matching.

Each frame holds a list of detections (2D keypoints ``(K, 3)``: x, y, confidence). A track is
a list of (frame, detection) pairs. When a detection carries an OpenPose ``person_id`` (≥ 0) it
joins the track of that id. Otherwise detections are assigned to the live tracks by a minimum
cost bipartite matching (Hungarian method, ``scipy.optimize.linear_sum_assignment``), where the
cost of a (track, detection) pair is the mean distance between the detection's keypoints and
the track's constant-velocity prediction (over keypoints seen in both, divided by the track's
box diagonal) plus half of ``1 − IoU`` of the boxes. Pairs above ``max_cost`` are not matched;
an unmatched detection starts a new track and a track unseen for more than ``max_gap`` frames
ends (a later detection starts a new one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Float
from scipy.optimize import linear_sum_assignment

__all__ = ["Track", "keypoint_box", "match_cost", "track_persons", "identity_switches"]


@dataclass(frozen=True)
class Track:
    """One tracked person: ``frames`` (increasing frame indices) and, for each, the index of
    its detection in that frame; ``person_id`` the OpenPose id (−1 when matched by geometry)."""

    track_id: int
    frames: np.ndarray
    detections: np.ndarray
    person_id: int = -1


def keypoint_box(kp: Float[np.ndarray, "K 3"]) -> np.ndarray | None:
    """Bounding box ``(x0, y0, x1, y1)`` of the keypoints with positive confidence (None when
    none is seen)."""
    seen = kp[:, 2] > 0
    if not seen.any():
        return None
    xy = kp[seen, :2]
    return np.concatenate([xy.min(0), xy.max(0)])


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    lo, hi = np.maximum(a[:2], b[:2]), np.minimum(a[2:], b[2:])
    inter = float(np.prod(np.clip(hi - lo, 0.0, None)))
    area = lambda r: float(np.prod(np.clip(r[2:] - r[:2], 0.0, None)))  # noqa: E731
    union = area(a) + area(b) - inter
    return inter / union if union > 0 else 0.0


def match_cost(pred: Float[np.ndarray, "K 3"], det: Float[np.ndarray, "K 3"]) -> float:
    """Cost of assigning detection ``det`` to a track predicted at ``pred`` (module
    docstring): mean keypoint distance over the co-visible points / box diagonal of ``pred``
    + ``0.5 (1 − IoU)``; ``inf`` when either has no visible point."""
    bp, bd = keypoint_box(pred), keypoint_box(det)
    if bp is None or bd is None:
        return float("inf")
    scale = max(float(np.linalg.norm(bp[2:] - bp[:2])), 1.0)
    common = (pred[:, 2] > 0) & (det[:, 2] > 0)
    if common.any():
        dist = float(np.linalg.norm(pred[common, :2] - det[common, :2], axis=1).mean())
    else:
        dist = float(np.linalg.norm((bp[:2] + bp[2:]) / 2 - (bd[:2] + bd[2:]) / 2))
    return dist / scale + 0.5 * (1.0 - _iou(bp, bd))


@dataclass
class _Live:
    track_id: int
    person_id: int
    last_frame: int
    keypoints: np.ndarray
    velocity: np.ndarray
    frames: list[int] = field(default_factory=list)
    detections: list[int] = field(default_factory=list)

    def predict(self, frame: int) -> np.ndarray:
        p = self.keypoints.copy()
        p[:, :2] += self.velocity * (frame - self.last_frame)
        return p

    def add(self, frame: int, det: int, kp: np.ndarray, smoothing: float) -> None:
        bo, bn = keypoint_box(self.keypoints), keypoint_box(kp)
        if bo is not None and bn is not None and self.frames:
            step = ((bn[:2] + bn[2:]) - (bo[:2] + bo[2:])) / 2 / max(frame - self.last_frame, 1)
            # the first estimate is the first step; later ones are smoothed
            a = smoothing if len(self.frames) > 1 else float(smoothing > 0)
            self.velocity = a * step + (1 - a) * self.velocity
        # keep the last position of points missing from this detection
        merged = np.where(kp[:, 2:3] > 0, kp, self.predict(frame))
        self.keypoints, self.last_frame = merged, frame
        self.frames.append(frame)
        self.detections.append(det)


def track_persons(
    keypoints: Sequence[Sequence[Float[np.ndarray, "K 3"]]],
    person_ids: Sequence[Sequence[int]] | None = None,
    *,
    max_gap: int = 15,
    max_cost: float = 0.6,
    smoothing: float = 0.5,
) -> list[Track]:
    """Tracks of the detections ``keypoints[frame][detection]`` (module docstring).

    ``person_ids[frame][detection]``: OpenPose ids (−1 or absent: match by geometry).
    ``max_gap``: frames a track may go unseen before it ends; ``max_cost``: the matching gate;
    ``smoothing``: the exponential smoothing factor of the box-centre velocity. Host-side
    numpy; returns the tracks ordered by their first frame.
    """
    live: list[_Live] = []
    done: list[_Live] = []
    next_id = 0
    for f, dets in enumerate(keypoints):
        ids = list(person_ids[f]) if person_ids is not None else [-1] * len(dets)
        for t in [t for t in live if f - t.last_frame > max_gap]:
            live.remove(t)
            done.append(t)
        free = []
        for d, kp in enumerate(dets):
            pid = int(ids[d]) if d < len(ids) else -1
            if pid < 0:
                free.append(d)
                continue
            t = next((t for t in live if t.person_id == pid), None)
            if t is None:
                t = _Live(next_id, pid, f, np.asarray(kp, float), np.zeros(2))
                next_id += 1
                live.append(t)
            t.add(f, d, np.asarray(kp, float), smoothing)
        cand = [t for t in live if t.person_id < 0 and t.last_frame < f]
        cost = np.full((len(cand), len(free)), np.inf)
        for i, t in enumerate(cand):
            pred = t.predict(f)
            for j, d in enumerate(free):
                cost[i, j] = match_cost(pred, np.asarray(dets[d], float))
        matched: set[int] = set()
        if cand and free:
            big = 1e6
            rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, big))
            for i, j in zip(rows, cols, strict=True):
                if cost[i, j] <= max_cost:
                    cand[i].add(f, free[j], np.asarray(dets[free[j]], float), smoothing)
                    matched.add(free[j])
        for d in free:
            if d not in matched:
                t = _Live(next_id, -1, f, np.asarray(dets[d], float), np.zeros(2))
                next_id += 1
                t.add(f, d, np.asarray(dets[d], float), smoothing)
                live.append(t)
    everything = sorted(done + live, key=lambda t: (t.frames[0], t.track_id))
    return [
        Track(k, np.asarray(t.frames, int), np.asarray(t.detections, int), t.person_id)
        for k, t in enumerate(everything)
    ]


def identity_switches(
    tracks: Sequence[Track], truth: Sequence[Sequence[int]]
) -> int:
    """Identity switches of ``tracks`` against the true person of each detection
    (``truth[frame][detection]``): along each true person's frames, the number of times the
    track that holds it changes (a person split over two tracks counts one switch)."""
    owner: dict[tuple[int, int], int] = {}
    for t in tracks:
        for f, d in zip(t.frames, t.detections, strict=True):
            owner[(int(f), int(d))] = t.track_id
    last: dict[int, int] = {}
    switches = 0
    for f, persons in enumerate(truth):
        for d, p in enumerate(persons):
            k = owner.get((f, d))
            if k is None:
                continue
            if p in last and last[p] != k:
                switches += 1
            last[p] = k
    return switches
