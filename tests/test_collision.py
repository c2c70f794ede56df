"""Self-collision detection (BVH against the all-pairs oracle) and the conical penalty (eq. 1–4)."""

from __future__ import annotations

import math
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jsmplx import collision as C
from jsmplx.collision._demo_body import demo_body

PARENTS = np.asarray(C.SMPLX_PARENTS, np.int32)
SIGMA = 1e-4
# one static configuration for every BVH call of these tests: each new one costs a compilation
KW = dict(node_capacity=16, max_candidates=8192)
MAXC = 4096


# --- meshes ----------------------------------------------------------------------------------


def _two_spheres():
    a = trimesh.creation.icosphere(3, 0.5)
    b = trimesh.creation.icosphere(3, 0.5)
    b.apply_translation([0.6, 0.15, 0.05])
    m = trimesh.util.concatenate([a, b])
    return np.asarray(m.vertices), np.asarray(m.faces, np.int32)


def _two_boxes():
    a = trimesh.creation.box([1.0, 1.0, 1.0]).subdivide().subdivide().subdivide()
    b = trimesh.creation.box([0.8, 0.8, 0.8]).subdivide().subdivide().subdivide()
    rot = trimesh.transformations.rotation_matrix(0.6, [1, 1, 0])
    b.apply_transform(rot)
    b.apply_translation([0.7, 0.2, 0.1])
    m = trimesh.util.concatenate([a, b])
    return np.asarray(m.vertices), np.asarray(m.faces, np.int32)


def _soup(n=400, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.random((n, 1, 3))
    return centres + 0.08 * rng.standard_normal((n, 3, 3))


def _duplicated_and_degenerate():
    """Two spheres where 40 faces use copies of their vertices, 30 faces are repeated with
    copied vertices, and three zero-area faces (collinear corners, a repeated corner, a point)
    cross both spheres."""
    v, f = _two_spheres()
    nv = len(v)
    copies = f[:40]
    f = f.copy()
    f[:40] = nv + np.arange(120).reshape(40, 3)
    v = np.concatenate([v, v[copies.reshape(-1)]])
    repeated = len(v) + np.arange(90).reshape(30, 3)
    v = np.concatenate([v, v[f[100:130].reshape(-1)]])
    seg = np.array([[0.1, -0.6, 0.0], [0.4, 0.6, 0.1]])
    extra = np.stack([seg[0], seg[1], 0.5 * (seg[0] + seg[1]), seg[0], seg[1], seg[1]])
    degenerate = len(v) + np.array([[0, 1, 2], [3, 3, 4], [5, 5, 5]])
    v = np.concatenate([v, extra])
    f = np.concatenate([f, repeated, degenerate]).astype(np.int32)
    return v, f


def _pairs_set(pairs, count):
    pairs = np.asarray(pairs)
    n = int(count)
    assert np.all(pairs[n:] == -1)
    assert np.all(pairs[:n, 0] < pairs[:n, 1])
    out = {tuple(map(int, p)) for p in pairs[:n]}
    assert len(out) == n, "a pair is reported twice"
    return out


def _detect(tri, **kw):
    return C.find_collisions(jnp.asarray(tri), MAXC, **KW, **kw)


def _check_against_oracle(tri, **kw):
    tri = jnp.asarray(tri)
    p, c, o = _detect(tri, **kw)
    pb, cb, ob = C.find_collisions_brute_force(tri, MAXC, **kw)
    assert not bool(o) and not bool(ob)
    got, want = _pairs_set(p, c), _pairs_set(pb, cb)
    assert got == want
    e, eb = C.penetration_penalty(tri, p, SIGMA), C.penetration_penalty(tri, pb, SIGMA)
    np.testing.assert_allclose(float(e), float(eb), rtol=1e-6)
    return got


# --- exact test ------------------------------------------------------------------------------


def test_triangle_triangle_cases():
    t = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    cases = {
        "crossing": (np.array([[0.2, 0.2, -1], [0.2, 0.2, 1], [2, 2, 0.5]]), True),
        "above": (t + [0, 0, 0.1], False),
        "coplanar overlap": (t + [0.3, 0.3, 0], True),
        "coplanar apart": (t + [1.1, 0, 0], False),
        "touching at a point": (np.array([[1.0, 0, 0], [2, 0, 1], [2, 1, -1]]), True),
        "segment through": (np.array([[0.2, 0.2, -1], [0.2, 0.2, 1], [0.2, 0.2, 0.5]]), True),
        "segment beside": (np.array([[1, 1, -1], [1, 1, 1], [1, 1, 0.5]]), False),
        "edge-edge near miss": (
            np.array([[0.5, -0.5, 0.01], [0.5, 0.6, 0.01], [0.5, 0, 1]]),
            False,
        ),
    }
    others = np.stack([u for u, _ in cases.values()])
    want = np.array([w for _, w in cases.values()])
    ts = np.broadcast_to(t, others.shape)
    test = jax.jit(C.triangles_intersect)
    np.testing.assert_array_equal(np.asarray(test(ts, others)), want)
    np.testing.assert_array_equal(np.asarray(test(others, ts)), want)
    far = t + [0, 0, 0.05]
    assert not bool(C.triangles_intersect(jnp.asarray(t), jnp.asarray(far)))
    assert bool(C.triangles_intersect(jnp.asarray(t), jnp.asarray(far), 0.06))


def test_morton_order_is_stable_argsort():
    rng = np.random.default_rng(1)
    for n in (2, 37, 5000):
        codes = rng.integers(0, 1 << 30, n).astype(np.uint32)
        codes[: n // 3] = codes[0]
        got = np.asarray(C.morton_order(jnp.asarray(codes)))
        np.testing.assert_array_equal(got, np.argsort(codes, kind="stable"))


# --- detection against the oracle --------------------------------------------------------------


def test_spheres_and_boxes_match_oracle():
    """Two interpenetrating spheres and, beside them, two interpenetrating boxes: one mesh."""
    vs, fs = _two_spheres()
    vb, fb = _two_boxes()
    v = np.concatenate([vs, vb + [4.0, 0.0, 0.0]])
    f = np.concatenate([fs, fb + len(vs)])
    got = _check_against_oracle(v[f], faces=f)
    n_spheres = len(fs)
    assert sum(j < n_spheres for _, j in got) > 50 and sum(i >= n_spheres for i, _ in got) > 20


def test_soup_matches_exhaustive_oracle():
    tri = _soup()
    got = _check_against_oracle(tri)
    # the box prefilter of the oracle changes nothing against testing every pair exactly
    pb, cb, _ = C.find_collisions_brute_force(jnp.asarray(tri), 4096, box_prefilter=False)
    assert _pairs_set(pb, cb) == got and len(got) > 100


def test_duplicated_vertices_and_zero_area_faces():
    v, f = _duplicated_and_degenerate()
    tri = v[f]
    by_index = _check_against_oracle(tri, faces=f)
    by_position = _check_against_oracle(tri)
    assert by_position < by_index  # touching neighbours only count when indices differ
    n = len(tri)
    zero_area = {n - 3, n - 2, n - 1}
    assert any(i in zero_area or j in zero_area for i, j in by_position)
    # a repeated face overlaps its original: by index it is a pair, by position it shares corners
    assert any(j - i == 2460 for i, j in by_index)
    assert not any(j - i == 2460 for i, j in by_position)
    # penalty and gradient stay finite with zero-area triangles in the pairs
    p, _, _ = _detect(tri)
    g = jax.jit(jax.grad(C.penetration_penalty))(jnp.asarray(tri), p)
    assert np.all(np.isfinite(np.asarray(g)))


def _body(flex_deg=0.0):
    v, f, parts = demo_body(arm_flex=np.deg2rad(flex_deg), legs=False)
    return v, f, parts


def test_body_with_arm_in_torso_matches_oracle_and_filter():
    v, f, parts = _body(90)
    kw = dict(faces=f, face_parts=parts, part_parents=PARENTS)
    got = _check_against_oracle(v[f], **kw)
    assert {(int(parts[i]), int(parts[j])) for i, j in got} == {(3, 18), (6, 18)}
    # in-tree pruning == filtering the unfiltered pairs afterwards
    tri = jnp.asarray(v[f])
    raw, craw, _ = _detect(tri, faces=f)
    allowed = C.part_pair_mask(jnp.asarray(PARENTS))
    kept, ckept = C.filter_pairs(raw, jnp.asarray(parts), allowed)
    assert _pairs_set(kept, ckept) == got and int(craw) > len(got)


def test_host_part_bits_equal_the_masks_and_give_the_same_pairs():
    # the host-packed masks decode to part_pair_mask (own bit on the diagonal, partner bits
    # where allowed), and passing them finds the same pairs as building them in the program
    allowed = np.asarray(C.part_pair_mask(jnp.asarray(PARENTS)))
    bits = C.part_pair_bits(np.asarray(PARENTS))
    n = len(PARENTS)
    w = -(-n // 32)
    assert bits.dtype == np.uint32 and bits.shape == (n, 2 * w)
    unpack = lambda words: ((words[:, np.arange(n) // 32] >> (np.arange(n) % 32)) & 1) > 0  # noqa: E731
    np.testing.assert_array_equal(unpack(bits[:, :w]), np.eye(n, dtype=bool))
    np.testing.assert_array_equal(unpack(bits[:, w:]), allowed)
    v, f, parts = _body(90)
    kw = dict(faces=f, face_parts=parts, part_parents=PARENTS)
    got = _check_against_oracle(v[f], **kw)
    p, c, o = _detect(jnp.asarray(v[f]), **kw, part_bits=bits)
    assert not bool(o) and _pairs_set(p, c) == got
    with pytest.raises(ValueError, match="part_bits needs face_parts"):
        _detect(jnp.asarray(v[f]), faces=f, part_bits=bits)


def test_rest_pose_body_has_no_pairs_after_filtering():
    v, f, parts = _body(0)
    tri = jnp.asarray(v[f])
    _, raw, _ = _detect(tri, faces=f)
    p, c, o = _detect(tri, faces=f, face_parts=parts, part_parents=PARENTS)
    assert int(raw) > 0  # shoulders, neck and elbows do intersect ...
    assert int(c) == 0 and not bool(o) and np.all(np.asarray(p) == -1)  # ... and are filtered


def test_leaf_tree_finds_the_oracle_pairs():
    """A fixed leaf order (the tree refitted to each pose) bounds the same triangles as the
    Morton tree, so it must report exactly the pairs of the all-pairs test: with and without
    part filtering, built from another pose than the one it detects on, and for a triangle
    soup ordered by unrelated positions."""
    v0, f, parts = _body(0)
    v, f90, parts90 = _body(90)
    np.testing.assert_array_equal(f, f90)
    np.testing.assert_array_equal(parts, parts90)
    filtered = dict(faces=f, face_parts=parts, part_parents=PARENTS)
    want = _check_against_oracle(v[f], **filtered)
    tree = C.leaf_tree(f, v0, parts, PARENTS)
    assert len(tree.masks) == math.ceil(math.log2(len(f))) + 1
    p, c, o = _detect(jnp.asarray(v[f]), tree=tree)
    assert not bool(o) and _pairs_set(p, c) == want
    # without parts: the rest pose's Morton order, the pairs of the unfiltered oracle
    bare = C.leaf_tree(f, v0)
    assert bare.masks == ()
    p, c, o = _detect(jnp.asarray(v[f]), tree=bare)
    pb, cb, ob = C.find_collisions_brute_force(jnp.asarray(v[f]), MAXC, faces=f)
    assert not bool(o) and not bool(ob) and _pairs_set(p, c) == _pairs_set(pb, cb)
    assert len(_pairs_set(pb, cb)) > len(want)
    # a soup whose leaves are ordered by positions that have nothing to do with its triangles
    # (a poor tree: buffers that hold every node pair, so that nothing overflows)
    tri = jnp.asarray(_soup(64, seed=2) * [1.0, 1.0, 0.2])
    idx = np.arange(3 * len(tri)).reshape(-1, 3)
    elsewhere = np.random.default_rng(3).random((3 * len(tri), 3))
    tree_elsewhere = C.leaf_tree(idx, elsewhere)
    assert not np.array_equal(np.asarray(tree_elsewhere.order), np.arange(len(tri)))
    p, c, o = C.find_collisions(tri, 512, node_capacity=64, max_candidates=4096,
                                tree=tree_elsewhere)  # fmt: skip
    pb, cb, _ = C.find_collisions_brute_force(tri, 512)
    assert not bool(o) and _pairs_set(p, c) == _pairs_set(pb, cb) and int(cb) > 5
    # the tree replaces the face arguments, and must be the tree of this mesh
    with pytest.raises(ValueError, match="tree replaces"):
        _detect(jnp.asarray(v[f]), tree=tree, faces=f)
    with pytest.raises(ValueError, match="faces, not"):
        _detect(jnp.asarray(v[f][:-1]), tree=tree)


def test_the_fits_fixed_tree_finds_the_pairs_of_a_tree_rebuilt_per_pose():
    """``jsmplx.self_collision`` of the embedded official-size body keeps one leaf order (from
    the rest pose); in posed meshes it reports the pairs that a Morton tree rebuilt for each
    pose reports, and the penalty on them is the same up to the order of its sum."""
    import dataclasses

    import jsmplx
    from jsmplx import synthetic

    model = jsmplx.load_model(synthetic.model_path(layout="smplx"))
    refit = jsmplx.self_collision(model)
    assert refit.tree is not None and jsmplx.self_collision(model, leaf_order=False).tree is None
    rebuilt = dataclasses.replace(refit, tree=None)
    poses = jnp.asarray(jsmplx.sample_body_poses(4, 13), jnp.float32)
    verts = jax.jit(jax.vmap(lambda q: jsmplx.forward(
        model, jsmplx.SMPLXParams(body_pose=q)).vertices))(poses)  # fmt: skip
    a = jax.jit(jax.vmap(refit.detect))(verts)
    b = jax.jit(jax.vmap(rebuilt.detect))(verts)
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    assert not np.asarray(a[2]).any() and not np.asarray(b[2]).any()
    assert (np.asarray(a[1]) > 50).sum() == 2  # measured: 78 and 194 pairs in two poses
    pen = jax.jit(lambda v, p: refit.penalty(v, p))
    for i in range(4):
        assert _pairs_set(a[0][i], a[1][i]) == _pairs_set(b[0][i], b[1][i])
        ea, eb = float(pen(verts[i], a[0][i])), float(pen(verts[i], b[0][i]))
        np.testing.assert_allclose(ea, eb, rtol=3e-7)  # measured 6e-8 / 7e-8 (float32 sums)
        assert (ea > 0) == (int(a[1][i]) > 0)


def test_leaf_order_keeps_each_limb_together():
    """The parts are ranked by a depth-first walk of the kinematic tree: every part's
    descendants take the ranks right after it, so a limb's faces are consecutive leaves."""
    from jsmplx.collision._bvh import _kinematic_rank

    parents = np.asarray(C.SMPLX_PARENTS)
    rank = _kinematic_rank(parents)
    assert sorted(rank) == list(range(len(parents)))
    for p in range(len(parents)):
        below = [q for q in range(len(parents)) if _is_below(q, p, parents)]
        assert sorted(rank[below]) == list(range(rank[p] + 1, rank[p] + 1 + len(below)))
    v0, f, parts = _body(0)
    tree = C.leaf_tree(f, v0, parts, PARENTS)
    order = np.asarray(tree.order)
    assert sorted(order) == list(range(len(f)))
    leaf_rank = rank[parts[order]]
    assert np.all(np.diff(leaf_rank) >= 0)  # part-major
    # within a part: the rest pose's Morton order (the public codes), ties by index
    codes = np.asarray(C.morton_codes(jnp.asarray(v0[f].mean(1), jnp.float32))).astype(np.int64)
    np.testing.assert_array_equal(order, np.lexsort((np.arange(len(f)), codes, rank[parts])))
    np.testing.assert_array_equal(np.asarray(tree.corners)[: len(f)], f[order])
    assert np.all(np.asarray(tree.corners)[len(f):] == -1)


def _is_below(q, p, parents):
    while parents[q] >= 0:
        q = parents[q]
        if q == p:
            return True
    return False


@jax.jit
def _pulled(d, tri, pairs, moving):
    """E_C with the faces ``moving`` translated by d along +x (the forearm out of the torso)."""
    return C.penetration_penalty(
        tri + jnp.where(moving[:, None, None], d * jnp.eye(3)[0], 0), pairs
    )


def test_penalty_decreases_as_the_arm_is_pulled_out():
    energies = {}
    pull = jax.jit(jax.grad(_pulled))
    for flex in (90, 60, 40, 0):
        v, f, parts = _body(flex)
        tri = jnp.asarray(v[f])
        p, c, _ = _detect(tri, faces=f, face_parts=parts, part_parents=PARENTS)
        forearm = jnp.asarray(np.isin(parts, [18, 20]))
        energies[flex] = float(_pulled(0.0, tri, p, forearm))
        if flex:
            assert float(pull(0.0, tri, p, forearm)) < 0
            assert float(_pulled(1e-3, tri, p, forearm)) < energies[flex]
    assert energies[90] > energies[40] > energies[0] == 0.0, energies


def test_overflow_is_reported():
    tri = jnp.asarray(_soup(64, seed=5) * [1.0, 1.0, 0.2])
    _, c, o = C.find_collisions(tri, 4)
    assert bool(o) and int(c) > 4
    _, c_ok, o_ok = C.find_collisions(tri, 256)
    assert not bool(o_ok) and int(c_ok) == int(c)
    _, _, o = C.find_collisions(tri, 256, node_capacity=1, max_candidates=4)
    assert bool(o)


def test_margin_gives_a_superset():
    tri = jnp.asarray(_soup())
    p0, c0, _ = _detect(tri)
    p1, c1, _ = _detect(tri, margin=0.02)
    pb, cb, _ = C.find_collisions_brute_force(tri, MAXC, margin=0.02)
    s0, s1 = _pairs_set(p0, c0), _pairs_set(p1, c1)
    assert s0 < s1 and s1 == _pairs_set(pb, cb)


def test_vmap_jit_and_no_retrace():
    tri = jnp.asarray(_soup())
    batch = jnp.stack([tri, tri * 0.9, tri[::-1]])
    traces = []

    def detect(t):
        traces.append(1)
        return _detect(t)

    vdetect = jax.jit(jax.vmap(detect))
    pb, cb, ob = vdetect(batch)
    vdetect(batch + 0.0)
    assert len(traces) == 1
    for i in range(batch.shape[0]):
        p, c, o = _detect(batch[i])
        np.testing.assert_array_equal(np.asarray(pb[i]), np.asarray(p))
        assert int(cb[i]) == int(c) and bool(ob[i]) == bool(o)
    e = jax.vmap(C.penetration_penalty)(batch, pb)
    for i in range(batch.shape[0]):
        np.testing.assert_allclose(float(e[i]), float(C.penetration_penalty(batch[i], pb[i])))


# --- penalty ---------------------------------------------------------------------------------


def _circumcircle_np(tri):
    """Circumcentre, radius and unit normal ``(b − a) × (c − a)`` of a triangle by a 3×3 linear
    solve (float64); None for a zero-area triangle."""
    a, b, c = tri
    n = np.cross(b - a, c - a)
    if np.linalg.norm(n) == 0:
        return None
    n = n / np.linalg.norm(n)
    o = np.linalg.solve(np.stack([b - a, c - a, n]),
                        [(b @ b - a @ a) / 2, (c @ c - a @ a) / 2, n @ a])  # fmt: skip
    return o, np.linalg.norm(a - o), n


def _numpy_penalty(tri, pairs, sigma, penalize_outside=True):
    """Eq. (1)–(4) evaluated directly, circumcentre by a 3x3 linear solve."""

    def cone(rec, pts):
        circle = _circumcircle_np(rec)
        if circle is None:
            return np.zeros(3)
        o, r, n = circle
        out = np.zeros(3)
        for k, v in enumerate(pts):
            x = n @ (v - o)
            top = sigma if penalize_outside else 0.0
            if x <= -sigma:
                ups = -x + 1 - sigma
            elif x < top:
                ups = (
                    -(1 - 2 * sigma) / (4 * sigma**2) * x**2 - x / (2 * sigma) + (3 - 2 * sigma) / 4
                )
            else:
                ups = 0.0
            den = r - r / sigma * x
            if den <= 0:
                continue
            phi = np.linalg.norm((v - o) - x * n) / den
            if phi < 1:
                out[k] = ((1 - phi) * ups) ** 2
        return out

    total = 0.0
    for s, t in pairs:
        if s < 0:
            continue
        total += np.sum(cone(tri[s], tri[t]) ** 2) + np.sum(cone(tri[t], tri[s]) ** 2)
    return total


def _soup_pairs(scale=1.0):
    tri = _soup(120, seed=3) * scale
    p, c, _ = C.find_collisions(jnp.asarray(tri), 512)
    assert int(c) > 10
    return tri, p


@pytest.mark.parametrize("penalize_outside", [True, False])
def test_penalty_matches_numpy(penalize_outside):
    tri, p = _soup_pairs()
    sigma = 0.02  # a cone height at the scale of the soup, so every branch of eq. (3) is hit
    penalty = jax.jit(C.penetration_penalty, static_argnums=(2, 3))
    got = float(penalty(jnp.asarray(tri), p, sigma, penalize_outside))
    want = _numpy_penalty(tri, np.asarray(p), sigma, penalize_outside)
    assert want > 0
    np.testing.assert_allclose(got, want, rtol=1e-10)
    v, f, parts = _body(90)
    tri = v[f]
    pb, _, _ = _detect(tri, faces=f, face_parts=parts, part_parents=PARENTS)
    got = float(penalty(jnp.asarray(tri), pb, SIGMA, penalize_outside))
    np.testing.assert_allclose(
        got, _numpy_penalty(tri, np.asarray(pb), SIGMA, penalize_outside), rtol=1e-10
    )


def test_penalty_gradient_matches_finite_differences():
    tri, p = _soup_pairs()
    tri = jnp.asarray(tri, jnp.float64)
    f = jax.jit(lambda t: C.penetration_penalty(t, p, 0.02))
    g = jax.jit(jax.grad(f))(tri)
    assert float(jnp.abs(g).max()) > 0
    rng = np.random.default_rng(0)
    eps = 1e-6
    for _ in range(4):
        d = jnp.asarray(rng.standard_normal(tri.shape))
        fd = (f(tri + eps * d) - f(tri - eps * d)) / (2 * eps)
        np.testing.assert_allclose(float(jnp.vdot(g, d)), float(fd), rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("edge", [1e-2, 1e-3])
@pytest.mark.parametrize("sine", [1e-2, 1e-3, 1e-4, 1e-6])
def test_sliver_receiver_has_a_finite_float32_gradient(edge, sine):
    """A flat triangle (height ``sine · edge``) with a point inside its cone: the float32
    gradient is finite, and near the float64 one where the height is ≥ 1 µm (measured: at most
    1.6e-3 relative). The form with ``|α × β|⁴`` in the reverse pass gave inf/NaN from
    ``edge = 1 mm, sine = 1e-3`` on."""
    tri = np.array([[0, 0, 0], [edge, 0, 0], [0.5 * edge, sine * edge, 0]]) + [0.1, 0.2, 0.3]
    o, r, n = _circumcircle_np(tri)
    pt = (o + 0.2 * r * np.array([1.0, 0, 0]) - 3e-5 * n)[None]
    f = jax.grad(lambda t, p: C.cone_field(t, p).sum(), argnums=(0, 1))
    g64 = f(jnp.asarray(tri), jnp.asarray(pt))
    g32 = f(jnp.asarray(tri, jnp.float32), jnp.asarray(pt, jnp.float32))
    assert float(C.cone_field(jnp.asarray(tri), jnp.asarray(pt))[0]) > 0
    for a, b in zip(g32, g64, strict=True):
        assert np.all(np.isfinite(np.asarray(a)))
        if sine * edge >= 1e-6:
            err = float(jnp.abs(a.astype(jnp.float64) - b).max() / jnp.abs(b).max())
            assert err < 2e-3


def test_penalty_is_safe_and_zero_without_pairs():
    tri = jnp.asarray(_soup(10), jnp.float64)
    tri = tri.at[0].set(jnp.zeros((3, 3))).at[1, 2].set(tri[1, 0])  # a point and a segment
    pairs = jnp.asarray([[0, 2], [1, 3], [0, 1], [-1, -1]], jnp.int32)
    vg = jax.jit(jax.value_and_grad(C.penetration_penalty))
    e, g = vg(tri, pairs)
    assert np.isfinite(float(e)) and np.all(np.isfinite(np.asarray(g)))
    none = jnp.full((4, 2), -1, jnp.int32)
    e, g = vg(tri, none)
    assert float(e) == 0.0 and float(jnp.abs(g).max()) == 0.0


# --- parts -----------------------------------------------------------------------------------


def test_part_pair_mask_smplx():
    allowed = np.asarray(C.part_pair_mask(jnp.asarray(PARENTS)))
    assert allowed.shape == (55, 55) and np.all(allowed == allowed.T)
    assert not allowed.diagonal().any()
    for a, b in C.SMPLX_IGNORED_PART_PAIRS + ((16, 18), (0, 3), (15, 22)):
        assert not allowed[a, b]
    assert allowed[18, 3] and allowed[20, 1] and allowed[4, 5]


def test_face_parts_from_weights():
    faces = jnp.asarray([[0, 1, 2], [1, 2, 3]])
    w = jnp.asarray([[1.0, 0, 0], [0.4, 0.6, 0], [0.4, 0.6, 0], [0, 0, 1.0]])
    np.testing.assert_array_equal(np.asarray(C.face_parts_from_weights(faces, w)), [0, 1])


def test_load_part_segmentation(tmp_path):
    segm = np.array([0, 0, 1, 2, 2], np.int64)
    face_parents = np.array([-1, -1, 0, 1, 1], np.int64)
    path = tmp_path / "segm.pkl"
    path.write_bytes(pickle.dumps({"segm": segm, "parents": face_parents}, protocol=2))
    fp, pp = C.load_part_segmentation(path)
    np.testing.assert_array_equal(fp, segm)
    np.testing.assert_array_equal(pp, [-1, 0, 1])

    class Evil:
        def __reduce__(self):
            import os

            return (os.getcwd, ())

    bad = tmp_path / "evil.pkl"
    bad.write_bytes(pickle.dumps({"segm": Evil(), "parents": face_parents}, protocol=2))
    with pytest.raises(pickle.UnpicklingError, match=r"evil\.pkl.*posix\.getcwd"):
        C.load_part_segmentation(bad)
