"""The body's implicit surface: a smooth union of round cones, ellipsoids and boxes.

Each primitive gives an (approximate) signed distance, negative inside. Primitives are
combined by the polynomial smooth minimum ``smin_k(a, b) = min(a, b) − k h²/4`` with
``h = max(k − |a − b|, 0)/k`` (smooth subtraction is its mirror; a clamped input does not
blend, so the far field is exactly ``CLAMP``), in a small tree whose blend
radius ``k`` is chosen per junction (a few centimetres at the trunk, millimetres between fingers
and palm so that the fingers stay apart). Every primitive distance is clamped at ``CLAMP``; the
clamp leaves the zero set unchanged (all blend radii are far below it) and makes culling exact:
a primitive that is farther than ``CLAMP`` from a whole block of samples contributes the
constant ``CLAMP`` there, so it need not be evaluated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._spec import FINGERS, Design

__all__ = ["CLAMP", "Node", "body_sdf", "evaluate"]

CLAMP = 0.10


@dataclass
class Prim:
    """A primitive: ``kind`` in {"cone", "ellipsoid", "box"} with its parameters."""

    kind: str
    a: np.ndarray
    b: np.ndarray | None = None
    r: np.ndarray | float = 0.0
    rot: np.ndarray | None = None  # rows: local axes in world coordinates
    round_: float = 0.0
    uid: int = -1
    part: str = ""  # the joint (or labelling rule) the primitive's surface belongs to

    def distance(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (approximate) of points ``p`` (N, 3), computed in the dtype of ``p``."""
        dt = p.dtype
        a = self.a.astype(dt)
        if self.kind == "cone":
            ab = self.b.astype(dt) - a
            ap = p - a
            t = np.clip(ap @ ab / (ab @ ab), 0.0, 1.0)
            r0, r1 = np.asarray(self.r, dt)
            q = ap - t[:, None] * ab
            return np.sqrt(np.einsum("ij,ij->i", q, q)) - (r0 + t * (r1 - r0))
        q = p - a
        if self.rot is not None:
            q = q @ self.rot.T.astype(dt)
        r = np.asarray(self.r, dt)
        if self.kind == "ellipsoid":
            k0 = np.sqrt(np.sum((q / r) ** 2, axis=1))
            k1 = np.sqrt(np.sum((q / (r * r)) ** 2, axis=1))
            return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)
        # rounded box with half extents r and rounding radius round_
        rr = dt.type(self.round_)
        d = np.abs(q) - (r - rr)
        outside = np.sqrt(np.sum(np.maximum(d, 0.0) ** 2, axis=1))
        return outside + np.minimum(d.max(axis=1), 0.0) - rr


@dataclass
class Node:
    """``op`` "union" (smooth min of children, in order) or "cut" (children[0] minus the rest)."""

    op: str
    k: float
    children: list = field(default_factory=list)


def _smin(a, b, k: float):
    if np.isscalar(a) or np.isscalar(b):
        if (np.isscalar(a) and a >= CLAMP) or (np.isscalar(b) and b >= CLAMP):
            return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    h = np.where((a >= CLAMP) | (b >= CLAMP), 0.0, h)
    return np.minimum(a, b) - 0.25 * k * h * h


def _eval(node, p: np.ndarray, near):
    if isinstance(node, Prim):
        if near is None:
            return np.minimum(node.distance(p), CLAMP)
        m = near(node.uid)
        if m is None:  # near every point
            return np.minimum(node.distance(p), CLAMP)
        if not m.any():
            return CLAMP
        out = np.full(p.shape[0], CLAMP, p.dtype)
        out[m] = np.minimum(node.distance(p[m]), CLAMP)
        return out
    vals = [_eval(c, p, near) for c in node.children]
    if node.op == "union":
        out = vals[0]
        for v in vals[1:]:
            out = _smin(out, v, node.k)
        return out
    out = vals[0]
    for v in vals[1:]:
        out = -_smin(-out, v, node.k)  # smooth max(out, -v)
    return out


def primitives(node) -> list[Prim]:
    """All primitives of a tree, in evaluation order."""
    if isinstance(node, Prim):
        return [node]
    return [q for c in node.children for q in primitives(c)]


def evaluate(node, p: np.ndarray, near=None) -> np.ndarray:
    """Value of the tree at points ``p`` (N, 3).

    ``near``, when given, maps a primitive id to a boolean (N,) mask of the points it may be
    closer than ``CLAMP`` to (or None for all points); elsewhere it counts as ``CLAMP``.
    """
    out = _eval(node, p, near)
    return np.broadcast_to(np.asarray(out, dtype=np.float64), (p.shape[0],)).copy()


def _cone(a, b, r0, r1) -> Prim:
    return Prim("cone", np.asarray(a, float), np.asarray(b, float), np.array([r0, r1], float))


def _ell(c, r, rot=None) -> Prim:
    return Prim("ellipsoid", np.asarray(c, float), r=np.asarray(r, float), rot=rot)


def _box(c, half, rounding, rot=None) -> Prim:
    return Prim("box", np.asarray(c, float), r=np.asarray(half, float), rot=rot, round_=rounding)


def _tag(node, part: str):
    for q in primitives(node):
        q.part = part
    return node


def body_sdf(d: Design) -> Node:
    """The implicit surface tree of a design (see the module docstring)."""
    P, s = d.points, d.scale
    gt, gl = d.g_trunk, d.g_limb
    sp = d.spec
    j = d.joint
    ch, bl = sp.chest_depth, sp.belly
    hs = sp.head_size * s

    pel, sp1, sp2, sp3, neck = j("pelvis"), j("spine1"), j("spine2"), j("spine3"), j("neck")
    hipw = sp.hip_width / 0.17

    def sv(*xs):  # a stature-scaled vector
        return s * np.array(xs)

    torso = Node("union", 0.045 * s, [
        _ell(pel + sv(0, -0.01, -0.01), sv(0.165 * gt * hipw**0.5, 0.115, 0.105 * gt)),
        _ell(pel + sv(0.07 * hipw, -0.05, -0.05), sv(0.085 * gt, 0.085, 0.075 * gt)),
        _ell(pel + sv(-0.07 * hipw, -0.05, -0.05), sv(0.085 * gt, 0.085, 0.075 * gt)),
        _ell(0.5 * (sp1 + sp2) + sv(0, -0.03, 0.01), sv(0.13 * gt, 0.12, 0.095 * gt * bl)),
        _ell(0.5 * (sp2 + sp3) + sv(0, 0.05, 0.0), sv(0.150 * gt, 0.16, 0.105 * gt * ch)),
    ])  # fmt: skip
    shoulder_l, shoulder_r = j("left_shoulder"), j("right_shoulder")
    bar = _cone(shoulder_r * np.array([0.8, 1, 1]) + s * np.array([0, -0.02, 0]),
                shoulder_l * np.array([0.8, 1, 1]) + s * np.array([0, -0.02, 0]),
                0.058 * s * gt, 0.058 * s * gt)  # fmt: skip
    torso.children.append(bar)
    _tag(torso, "torso")
    neck_c = _cone(neck + s * np.array([0, -0.04, 0.0]), j("head") + s * np.array([0, 0.02, 0.005]),
                   0.056 * s * gt**0.5, 0.052 * s * gt**0.5)  # fmt: skip
    neck_c.part = "neck"

    # Head, designed about the head joint and scaled by the head size.
    H = j("head")

    def h(x, y, z):
        return H + hs * (np.array([x, y, z]) - np.array([0.0, 1.51, -0.01]))

    skull = Node("union", 0.02 * hs, [
        _ell(h(0, 1.605, -0.012), hs * np.array([0.074, 0.095, 0.094])),
        _ell(h(0, 1.52, 0.022), hs * np.array([0.058, 0.058, 0.064])),
        _ell(h(0, 1.474, 0.062), hs * np.array([0.020, 0.016, 0.018])),
        _ell(h(0.040, 1.545, 0.045), hs * np.array([0.028, 0.028, 0.028])),
        _ell(h(-0.040, 1.545, 0.045), hs * np.array([0.028, 0.028, 0.028])),
        _cone(h(-0.048, 1.607, 0.066), h(0.048, 1.607, 0.066), 0.012 * hs, 0.012 * hs),
    ])  # fmt: skip
    _tag(skull, "head")
    eyes = [_ell(j(n), hs * np.full(3, 0.0125)) for n in ("left_eye", "right_eye")]
    eyes[0].part, eyes[1].part = "left_eye", "right_eye"
    head = Node("union", 0.005 * hs, [skull, *eyes])
    nose = Node("union", 0.008 * hs, [
        _cone(h(0, 1.590, 0.078), h(0, 1.550, 0.103), 0.008 * hs, 0.010 * hs),
        _cone(h(0, 1.588, 0.066), h(0, 1.548, 0.088), 0.010 * hs, 0.014 * hs),
        _ell(h(0, 1.546, 0.088), hs * np.array([0.020, 0.010, 0.014])),
    ])  # fmt: skip
    head = Node("union", 0.01 * hs, [head, _tag(nose, "head")])
    ears = [_ell(h(sx * 0.076, 1.582, -0.012), hs * np.array([0.011, 0.030, 0.019]))
            for sx in (1.0, -1.0)]  # fmt: skip
    head = Node("union", 0.007 * hs, [head, *[_tag(e, "head") for e in ears]])
    lips = Node("union", 0.004 * hs, [
        _ell(h(0, 1.507, 0.080), hs * np.array([0.024, 0.008, 0.011])),
        _ell(h(0, 1.496, 0.078), hs * np.array([0.022, 0.008, 0.011])),
    ])  # fmt: skip
    head = Node("union", 0.006 * hs, [head, _tag(lips, "head")])
    groove = _ell(h(0, 1.5015, 0.093), hs * np.array([0.023, 0.0022, 0.012]))
    groove.part = "head"
    head = Node("cut", 0.0015 * hs, [head, groove])

    legs, arms = [], []
    for side in ("left", "right"):
        hip, knee, ankle = j(f"{side}_hip"), j(f"{side}_knee"), j(f"{side}_ankle")
        sx = 1.0 if side == "left" else -1.0
        leg = Node("union", 0.03 * s, [
            _cone(hip + sv(sx * 0.005, 0.0, -0.005), knee, 0.080 * s * gl, 0.053 * s * gl),
            _ell(knee + s * np.array([0, 0.0, 0.005]), s * np.array([0.050, 0.055, 0.050]) * gl),
            _cone(knee, ankle, 0.047 * s * gl, 0.031 * s * gl),
            _ell(knee + s * np.array([0, -0.14, -0.025]), s * np.array([0.046, 0.09, 0.045]) * gl),
        ])  # fmt: skip
        for q, part in zip(leg.children, ("hip", "leg", "knee", "knee"), strict=True):
            q.part = f"{side}_{part}"
        heel, sole = P[f"{side}_heel"], P[f"{side}_sole"]
        foot = Node("union", 0.018 * s, [
            _ell(ankle, s * np.array([0.036, 0.034, 0.036])),
            _ell(heel, s * np.array([0.032, 0.035, 0.036])),
            _box(sole, s * np.array([0.040, 0.028, 0.075]), 0.022 * s),
        ])  # fmt: skip
        toes = [_cone(P[f"{side}_toe{t}_root"], P[f"{side}_toe{t}_tip"],
                      P[f"{side}_toe{t}_r"][0] * 1.1, P[f"{side}_toe{t}_r"][0])
                for t in range(5)]  # fmt: skip
        _tag(foot, f"{side}_ankle")
        _tag(Node("union", 0, toes), f"{side}_foot")
        foot = Node("union", 0.006 * s, [foot, *toes])
        legs.append(Node("union", 0.025 * s, [leg, foot]))

        shoulder, elbow, wrist = j(f"{side}_shoulder"), j(f"{side}_elbow"), j(f"{side}_wrist")
        cd = ch**0.5
        arm = Node("union", 0.025 * s, [
            _ell(shoulder + sv(sx * 0.01, 0.0, 0.0), sv(0.060, 0.055, 0.055) * gl * cd),
            _cone(shoulder, elbow, 0.047 * s * gl * cd, 0.036 * s * gl),
            _ell(0.75 * elbow + 0.25 * wrist, s * np.array([0.075, 0.036, 0.040]) * gl),
            _cone(elbow, wrist, 0.036 * s * gl, 0.026 * s * gl),
        ])  # fmt: skip
        for q, part in zip(arm.children, ("shoulder", "shoulder", "elbow", "elbow"), strict=True):
            q.part = f"{side}_{part}"
        mirror = np.array([sx, 1.0, 1.0])
        palm_c = P[f"{side}_hand_center"]
        hand = Node("union", 0.012 * s, [
            _box(palm_c, s * np.array([0.046, 0.0125, 0.040]), 0.010 * s),
            _ell(wrist + mirror * sv(0.035, -0.008, 0.024), sv(0.032, 0.014, 0.020)),
        ])  # fmt: skip
        _tag(hand, f"{side}_wrist")
        fingers = []
        for f in FINGERS:
            r0, r1 = P[f"{side}_{f}_r"][:2]
            names = [f"{side}_{f}{i}" for i in (1, 2, 3)]
            pts = [j(n) for n in names] + [P[f"{side}_{f}_tip"]]
            rs = np.linspace(r0, r1, 4)
            segs = [_cone(pts[i], pts[i + 1], rs[i], rs[i + 1]) for i in range(3)]
            if f == "thumb":
                segs[0] = _cone(pts[0], pts[1], r0 * 1.15, r0)
            for i, q in enumerate(segs):
                q.part = names[i]
            fingers.append(Node("union", 0.002 * s, segs))
        hand = Node("union", 0.006 * s, [hand, *fingers])
        arms.append(Node("union", 0.015 * s, [arm, hand]))

    body = Node("union", 0.035 * s, [torso, *legs])
    body = Node("union", 0.03 * s, [body, neck_c])
    body = Node("union", 0.02 * s, [body, head])
    body = Node("union", 0.03 * s, [body, *arms])
    for i, q in enumerate(primitives(body)):
        q.uid = i
        assert q.part, "untagged primitive"
    return body
