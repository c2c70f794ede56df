"""A procedural body of ellipsoids, face parts labelled by SMPL-X joint, for tests and benchmarks.

Each segment (torso, head, limbs) is a subdivided icosphere stretched between two joint positions,
so neighbouring segments interpenetrate at the joints (parent/child parts, filtered out) like a
real body does. ``arm_flex`` bends the left elbow so that the forearm and hand are driven into the
torso; ``contact`` adds self-contact of the right hand on the right thigh and of the knees.
Built with numpy/trimesh, never under ``jit``.
"""

from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["demo_body"]


def _segment(p, q, radius: float, subdiv: int, part: int, overlap: float = 0.35):
    p, q = np.asarray(p, float), np.asarray(q, float)
    axis = q - p
    length = float(np.linalg.norm(axis))
    sphere = trimesh.creation.icosphere(subdivisions=subdiv, radius=1.0)
    v = np.asarray(sphere.vertices) * np.array([radius, radius, length / 2 + overlap * radius])
    rot = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length)[:3, :3]
    v = v @ rot.T + (p + q) / 2
    f = np.asarray(sphere.faces)
    return v, f, np.full(len(f), part)


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def demo_body(
    *,
    arm_flex: float = 0.0,
    contact: bool = False,
    legs: bool = True,
    torso_subdiv: int = 3,
    head_subdiv: int = 2,
    limb_subdiv: int = 2,
    hand_subdiv: int = 1,
    n_faces: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (V, 3), faces (F, 3) and face parts (F,) of a standing ellipsoid body (metres).

    Parts are SMPL-X joint indices (pelvis 0 … spine3 9 by height on the torso, neck 12, head 15,
    shoulders 16/17 for the upper arms, elbows 18/19, wrists 20/21, hips 1/2, knees 4/5, ankles
    7/8). ``arm_flex`` (radians) rotates the left forearm about the elbow towards the torso;
    at 0 the rest pose has intersections only between parts that the SMPL-X filter drops.
    ``n_faces`` trims the top of the head to an exact face count.
    """
    pieces = []
    # torso, labelled by height: pelvis / spine1 / spine2 / spine3
    tv, tf, _ = _segment([0, 0, 1.0], [0, 0, 1.45], 0.15, torso_subdiv, 0, overlap=1.0)
    cz = tv[tf].mean(1)[:, 2]
    tp = np.select([cz < 1.0, cz < 1.15, cz < 1.3], [0, 3, 6], 9)
    pieces.append((tv, tf, tp))
    pieces.append(_segment([0, 0, 1.58], [0, 0, 1.66], 0.05, max(hand_subdiv - 1, 0), 12))
    pieces.append(_segment([0, 0, 1.72], [0, 0, 1.84], 0.10, head_subdiv, 15))
    down = np.array([0.0, 0.0, -1.0])
    for side, (sh, el, wr) in ((1, (16, 18, 20)), (-1, (17, 19, 21))):
        out = _rot_y(-side * np.deg2rad(15)) @ down  # abducted by 15 degrees
        shoulder = np.array([0.17 * side, 0.0, 1.45])
        elbow = shoulder + 0.28 * out
        fore = out
        if side == 1 and arm_flex:
            fore = _rot_y(arm_flex) @ out
        if side == -1 and contact:  # right hand pressed on the right thigh
            fore = _rot_y(-np.deg2rad(40)) @ out
        wrist = elbow + 0.25 * fore
        pieces.append(_segment(shoulder, elbow, 0.045, limb_subdiv, sh))
        pieces.append(_segment(elbow, wrist, 0.04, limb_subdiv, el))
        pieces.append(_segment(wrist, wrist + 0.12 * fore, 0.035, hand_subdiv, wr))
    if legs:
        for side, (hip, knee, ankle) in ((1, (1, 4, 7)), (-1, (2, 5, 8))):
            hip_p = np.array([0.09 * side, 0.0, 0.92])
            knee_p = np.array([(0.035 if contact else 0.1) * side, 0.0, 0.5])
            ankle_p = np.array([0.1 * side, 0.0, 0.1])
            pieces.append(_segment(hip_p, knee_p, 0.07, limb_subdiv, hip))
            pieces.append(_segment(knee_p, ankle_p, 0.05, limb_subdiv, knee))
            toe = ankle_p + [0, 0.16, -0.04]
            pieces.append(_segment(ankle_p, toe, 0.04, hand_subdiv, ankle))
    verts, faces, parts, offset = [], [], [], 0
    for v, f, p in pieces:
        verts.append(v)
        faces.append(f + offset)
        parts.append(p)
        offset += len(v)
    v, f, p = np.concatenate(verts), np.concatenate(faces), np.concatenate(parts)
    if n_faces is not None:
        if n_faces > len(f):
            raise ValueError(f"the body has only {len(f)} faces, fewer than {n_faces}")
        head = np.flatnonzero(p == 15)
        top = head[np.argsort(-v[f[head]].mean(1)[:, 2])][: len(f) - n_faces]
        keep = np.setdiff1d(np.arange(len(f)), top)
        f, p = f[keep], p[keep]
    return v.astype(np.float64), f.astype(np.int32), p.astype(np.int32)
