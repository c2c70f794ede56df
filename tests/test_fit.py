"""The fitting engine on the golden-format model: exactness under vmap, stage losses, NaN
safety, the hypotheses and the search, the vertex-subset path, weights from the reference YAML
keys. Sharding, batch invariance and accuracy under the defaults: test_fit_synthetic.py."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmplx
from jsmplx import openpose
from jsmplx._camera import estimate_depth, project
from jsmplx._fit import FitOptions, fit, fit_rows, initial_orientations, prepare_frames
from jsmplx._objective import (
    BodyPrior,
    default_schedule,
    gmof,
    make_problem,
    objective,
    schedule_from_config,
    stage,
    with_decoder_weights,
    without_face,
)
from jsmplx._rotations import rodrigues
from jsmplx._subset import forward_joints, joints_model

# small budgets; fit() searches 2 hypotheses per person and keeps 1 after the first stage
OPTS = FitOptions(max_iters=8, camera_iters=8, use_collision=False, hypotheses=2, keep=1)


@pytest.fixture(scope="module")
def model(golden):
    meta = json.loads((golden / "smplx_cases.json").read_text())
    # float64: the tests run with x64 enabled (conftest), and optimistix 0.1.0 builds its L-BFGS
    # history in the default float type
    return jsmplx.load_model(
        golden / "model.npz", vertex_ids=meta["vertex_ids"], num_pca_comps=6, dtype=jnp.float64
    )


def _targets(model, n, seed=0, noise=0.0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = jsmplx.SMPLXParams(
            global_orient=jnp.asarray(initial_orientations(False) + rng.normal(size=3) * 0.1),
            body_pose=jnp.asarray(rng.normal(size=63) * 0.1),
            betas=jnp.asarray(rng.normal(size=10) * 0.5),
            transl=jnp.asarray([0.1, -0.2, 12.0]),
        )
        j = jsmplx.forward(model, p).joints[openpose.model_joint_map("smplx")]
        x = np.asarray(project(j, 5000.0, jnp.array([500.0, 400.0]), jnp.zeros(3)))
        x = x + rng.normal(size=x.shape) * noise
        out.append(np.concatenate([x, np.ones((118, 1))], 1))
    return np.stack(out)


@pytest.fixture(scope="module")
def batch(model):
    return _targets(model, 3)


@pytest.fixture(scope="module")
def batched_result(model, batch):
    problem = make_problem(model, BodyPrior(kind="l2"))
    data, _ = prepare_frames(batch, np.tile([1000.0, 800.0], (3, 1)), dtype=np.float64)
    orient = jnp.asarray(np.tile(initial_orientations(False), (3, 1)), jnp.float64)
    return problem, data, orient, fit_rows(problem, default_schedule(), data, orient, OPTS)


def test_vmap_batch_equals_per_row(batched_result):
    problem, data, orient, res = batched_result
    for i in range(3):
        d = jax.tree_util.tree_map(lambda x, i=i: x[i : i + 1], data)
        one = fit_rows(problem, default_schedule(), d, orient[i : i + 1], OPTS)
        np.testing.assert_allclose(one.joints[0], res.joints[i], atol=1e-5)
        np.testing.assert_array_equal(one.stage_steps[0], res.stage_steps[i])


def test_each_stage_does_not_increase_its_loss(batched_result):
    _, _, _, res = batched_result
    assert np.all(np.asarray(res.stage_losses) <= np.asarray(res.stage_start) * (1 + 1e-6))
    assert np.all(np.isfinite(np.asarray(res.loss)))


def test_all_missing_keypoints_flagged_not_nan(model, batch):
    bad = batch.copy()
    bad[1, :, 2] = 0.0  # nothing detected
    bad[2, 5:9, :2] = np.nan  # a few NaN points
    out = fit(model, bad, np.array([1000.0, 800.0]), prior=BodyPrior(kind="l2"), options=OPTS)
    assert list(out["valid"]) == [True, False, True]
    assert np.isfinite(out["loss"]).all()
    assert np.isfinite(out["joints"]).all()
    size = np.array([1000.0, 800.0])
    good = fit(model, batch[[0]], size, prior=BodyPrior(kind="l2"), options=OPTS)
    np.testing.assert_allclose(out["joints"][0], good["joints"][0], atol=1e-5)


def test_hypotheses_are_the_stated_rotations(model):
    """Hypothesis 1 is the flip of supplementary §3 (π about the body's vertical axis), 2 and 3
    tilt about the body's left-right axis, and the archetype poses enter as the prior's
    variable (63-D under L2)."""
    from jsmplx._fit import HYPOTHESES, make_hypotheses

    problem = make_problem(model, BodyPrior(kind="l2"))
    hyp = make_hypotheses(problem, len(HYPOTHESES))
    base = rodrigues(jnp.asarray(initial_orientations(False)))
    rel = [np.asarray(base.T @ rodrigues(o)) for o in hyp.orient]
    np.testing.assert_allclose(rel[0], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(rel[1], np.diag([-1.0, 1.0, -1.0]), atol=1e-9)
    np.testing.assert_allclose(rodrigues(hyp.orient[1]), rodrigues(initial_orientations(True)),
                               atol=1e-9)  # fmt: skip
    for i, sign in ((2, 1.0), (3, -1.0)):
        c, s = np.cos(0.6), sign * np.sin(0.6)
        np.testing.assert_allclose(rel[i], [[1, 0, 0], [0, c, -s], [0, s, c]], atol=1e-9)
    for i, (_, _, _, pose) in enumerate(HYPOTHESES):
        assert (np.abs(np.asarray(hyp.body[i])).max() > 0.1) == (
            pose not in ("mean", "sample:0", "sample:1")
        )
    with pytest.raises(ValueError, match="hypotheses"):
        make_hypotheses(problem, 0)


def test_search_finds_a_body_seen_from_behind(model):
    """Targets of a body facing away from the camera: the back hypothesis wins the search on
    its final loss (no ground truth involved) and lands nearer the truth than the front one."""
    rng = np.random.default_rng(4)
    back = rodrigues(jnp.asarray(initial_orientations(True)))
    p = jsmplx.SMPLXParams(
        global_orient=jsmplx._rotations.matrix_to_axis_angle(back),
        body_pose=jnp.asarray(rng.normal(size=63) * 0.1),
        transl=jnp.asarray([0.1, -0.2, 12.0]),
    )
    j = jsmplx.forward(model, p).joints[openpose.model_joint_map("smplx")]
    x = np.asarray(project(j, 5000.0, jnp.array([500.0, 400.0]), jnp.zeros(3)))
    t = np.concatenate([x, np.ones((118, 1))], 1)[None]
    opts = FitOptions(max_iters=30, camera_iters=30, use_collision=False, hypotheses=2, keep=2)
    out = fit(model, t, np.array([1000.0, 800.0]), prior=BodyPrior(kind="l2"), options=opts)
    losses = out["hypothesis_losses"][0]
    assert out["hypothesis"][0] == 1 and out["flipped"][0], losses
    assert losses[1] < losses[0] and out["loss"][0] == losses[1]
    r = np.asarray(rodrigues(jnp.asarray(out["var_global_orient"][0])))
    assert np.trace(np.asarray(back).T @ r) > 2.0  # within 60° of the true orientation


def test_subset_path_equals_full_forward(golden):
    meta = json.loads((golden / "smplx_cases.json").read_text())
    cases = np.load(golden / "smplx_cases.npz")
    keys = ["betas", "expression", "global_orient", "body_pose", "left_hand_pose",
            "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose", "transl"]  # fmt: skip
    for name, cfg in meta["configs"].items():
        m = jsmplx.load_model(golden / "model.npz", vertex_ids=meta["vertex_ids"], **cfg)
        jm = joints_model(m)
        p = jsmplx.SMPLXParams(**{k: jnp.asarray(cases[f"{name}/{k}"]) for k in keys})
        sub = jax.vmap(forward_joints, in_axes=(None, 0))(jm, p)
        full = jax.vmap(jsmplx.forward, in_axes=(None, 0))(m, p).joints
        np.testing.assert_allclose(sub, full, atol=2e-6)
        assert jm.vertices.v_template.shape[0] < m.num_vertices


def test_face_free_problem_is_the_same_objective_where_the_face_weighs_zero(model, batch):
    # stages 1-4 of the default schedule give the face keypoints weight 0: there the fit uses
    # the joints model without the landmark corners (placeholders for the landmarks); value
    # and gradient must equal the full problem's, and differ where the face has weight
    prior = BodyPrior(kind="l2")
    problem = make_problem(model, prior)
    free = without_face(problem)
    assert free.joints.vertices.v_template.shape[0] < problem.joints.vertices.v_template.shape[0]
    sched = default_schedule(jnp.float64)
    opts = FitOptions().for_schedule(sched)
    assert opts.face_free_stages == 4  # face_joints = (0, 0, 0, 0, 2)
    data, _ = prepare_frames(batch, np.tile([1000.0, 800.0], (3, 1)), dtype=np.float64)
    d = jax.tree_util.tree_map(lambda x: x[0], data)
    rng = np.random.default_rng(3)
    v = jsmplx.FitVariables(
        transl=jnp.asarray([0.1, -0.2, 12.0]), global_orient=jnp.asarray(rng.normal(size=3)),
        body=jnp.asarray(rng.normal(size=63) * 0.2), betas=jnp.asarray(rng.normal(size=10)),
        expression=jnp.asarray(rng.normal(size=10)), jaw_pose=jnp.asarray(rng.normal(size=3)),
        leye_pose=jnp.zeros(3), reye_pose=jnp.zeros(3),
        left_hand_pose=jnp.asarray(rng.normal(size=6)),
        right_hand_pose=jnp.asarray(rng.normal(size=6)))  # fmt: skip
    # compiled once per problem (the stage weights are an argument)
    f = jax.jit(jax.value_and_grad(lambda v, pr, w: objective(v, d, w, pr)[0]))
    for i in range(5):
        w = stage(sched, i)
        (a, ga), (b, gb) = (f(v, pr, w) for pr in (problem, free))
        flat = lambda g: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)])  # noqa: E731
        ga, gb = flat(ga), flat(gb)
        if i < opts.face_free_stages:
            np.testing.assert_allclose(b, a, rtol=1e-12)
            np.testing.assert_allclose(gb, ga, rtol=1e-9, atol=1e-9 * np.abs(ga).max())
        else:  # the face keypoints count: the placeholders change the objective
            assert abs(float(b) - float(a)) > 1e-3 * abs(float(a))


def test_decoder_weights_leave_the_stage_objective_unchanged(model, batch):
    # the fit programs decode VPoser with the decoder's weights in both layouts
    # (with_decoder_weights, once before their loops): the same value and gradient as the
    # problem the user built; no-op without VPoser and when already there
    prior = BodyPrior(kind="vposer", vposer=jsmplx.vposer.init(jax.random.PRNGKey(2), 2,
                                                               hidden=48, dtype=jnp.float64))
    problem = make_problem(model, prior)
    fast = with_decoder_weights(problem)
    assert problem.prior.decoder is None and fast.prior.decoder is not None
    assert with_decoder_weights(fast) is fast
    plain = make_problem(model, BodyPrior(kind="l2"))
    assert with_decoder_weights(plain) is plain
    data, _ = prepare_frames(batch, np.tile([1000.0, 800.0], (3, 1)), dtype=np.float64)
    d = jax.tree_util.tree_map(lambda x: x[1], data)
    rng = np.random.default_rng(4)
    v = jsmplx.FitVariables(
        transl=jnp.asarray([0.1, -0.2, 12.0]), global_orient=jnp.asarray(rng.normal(size=3)),
        body=jnp.asarray(rng.normal(size=32)), betas=jnp.asarray(rng.normal(size=10)),
        expression=jnp.asarray(rng.normal(size=10)), jaw_pose=jnp.asarray(rng.normal(size=3)),
        leye_pose=jnp.zeros(3), reye_pose=jnp.zeros(3),
        left_hand_pose=jnp.asarray(rng.normal(size=6)),
        right_hand_pose=jnp.asarray(rng.normal(size=6)))  # fmt: skip
    sched = default_schedule(jnp.float64)
    flat = lambda g: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)])  # noqa: E731
    f = jax.jit(jax.value_and_grad(lambda v, pr, w: objective(v, d, w, pr)[0]))
    for i in (1, 4):  # without and with the face
        (a, ga), (b, gb) = f(v, problem, stage(sched, i)), f(v, fast, stage(sched, i))
        np.testing.assert_allclose(float(b), float(a), rtol=1e-12)
        ga, gb = flat(ga), flat(gb)
        np.testing.assert_allclose(gb, ga, rtol=1e-9, atol=1e-12 * np.abs(ga).max())
    # the whole fit, with the option (the default) and without: the same iterations and
    # results up to round-off (float64), which the L-BFGS path amplifies stage by stage
    # (measured: losses 8e-13 relative apart after stage 2, 1e-7 after stage 5; joints 3.5e-5 m)
    orient = jnp.asarray(np.tile(initial_orientations(False), (3, 1)), jnp.float64)
    assert FitOptions().decoder_weights
    no_copy = dataclasses.replace(OPTS, decoder_weights=False)
    # the option reaches the program: its copy is one optimisation barrier more (the results
    # below would also agree if the option did nothing)
    barriers = lambda o: str(jax.make_jaxpr(  # noqa: E731
        lambda dd: fit_rows(problem, sched, dd, orient, o).loss)(data)
    ).count("optimization_barrier")
    assert barriers(OPTS) == barriers(no_copy) + 1
    on = fit_rows(problem, sched, data, orient, OPTS)
    off = fit_rows(problem, sched, data, orient, no_copy)
    np.testing.assert_array_equal(np.asarray(on.stage_steps), np.asarray(off.stage_steps))
    lo, lf = np.asarray(on.stage_losses), np.asarray(off.stage_losses)
    np.testing.assert_allclose(lo[:, :3], lf[:, :3], rtol=2e-12)
    np.testing.assert_allclose(lo, lf, rtol=2e-7)
    np.testing.assert_allclose(np.asarray(on.joints), np.asarray(off.joints), atol=7e-5)


def test_gmof_and_depth_guess():
    r = jnp.array([0.0, 10.0, 100.0, 1e4])
    want = [0.0, 1e4 * 100 / 10100, 5e3, 1e4 * 1e8 / (1e8 + 1e4)]
    np.testing.assert_allclose(gmof(r, 100.0), want, rtol=1e-6)
    j3 = np.zeros((25, 3))
    j3[5], j3[12], j3[2], j3[9] = [0.2, 0.5, 0], [0.1, 0, 0], [-0.2, 0.5, 0], [-0.1, 0, 0]
    depth = 8.0
    x2 = np.asarray(project(jnp.asarray(j3), 5000.0, jnp.zeros(2), jnp.array([0, 0, depth])))
    est = estimate_depth(jnp.asarray(j3), jnp.asarray(x2), jnp.ones(25), 5000.0)
    np.testing.assert_allclose(est, depth, rtol=1e-6)  # a fronto-parallel torso is exact


def test_schedule_from_reference_yaml_keys():
    cfg = {
        "data_weights": [1, 1, 1, 1, 1],
        "body_pose_prior_weights": [404.0, 404.0, 57.4, 4.78, 4.78],
        "shape_weights": [100.0, 50.0, 10.0, 5.0, 5.0],
        "expr_weights": [100.0, 50.0, 10.0, 5.0, 5.0],
        "hand_pose_prior_weights": [404.0, 404.0, 57.4, 4.78, 4.78],
        "jaw_pose_prior_weights": [[4040.0, 40400.0, 40400.0]] * 2
        + [[574.0, 5740.0, 5740.0]]
        + [[47.8, 478.0, 478.0]] * 2,
        "hand_joints_weights": [0.0, 0.0, 0.0, 0.1, 2.0],
        "face_joints_weights": [0.0, 0.0, 0.0, 0.0, 2.0],
        "coll_loss_weights": [0.0, 0.0, 0.0, 0.01, 1.0],
    }
    a = schedule_from_config(cfg)
    b = default_schedule()
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(x, y)


def test_pair_mesh_penalty_equals_full_mesh_penalty(model):
    """The collision stages pose only the colliding triangles' vertices: same E_C."""
    from jsmplx import collision
    from jsmplx._fit import self_collision
    from jsmplx._objective import pair_mesh
    from jsmplx._subset import pose_state, pose_subset

    coll = self_collision(model, max_collisions=64, max_vertices=384)
    rng = np.random.default_rng(5)
    params = jsmplx.SMPLXParams(body_pose=jnp.asarray(rng.normal(size=63) * 0.3))
    verts = jsmplx.forward(model, params).vertices
    pairs, count, _ = coll.detect(verts)
    assert int(count) > 0  # the golden mesh is a random triangle soup: it collides
    pm = pair_mesh(model, pairs, coll.max_vertices)
    jm = joints_model(model)
    sub = pose_subset(pose_state(jm, params), pm.vertices)
    got = collision.penetration_penalty(sub[pm.triangles], pm.pairs)
    want = collision.penetration_penalty(verts[model.faces], pairs)
    kept = int(jnp.sum(jnp.all(pm.pairs >= 0, -1)))
    assert not bool(pm.overflow) and kept == min(int(count), 64)
    np.testing.assert_allclose(got, want, rtol=1e-9)
    # a vertex budget too small for the pairs: dropped pairs are reported, never silent
    small = pair_mesh(model, pairs, 8)
    assert bool(small.overflow)


def test_frozen_correctives_pose_the_pairs_as_a_body_with_fixed_correctives(model):
    """``pair_mesh(..., feature=f(θ₀))`` poses the pair vertices of the block with the pose
    correctives of θ₀ held fixed. Oracle: the full forward pass of a copy of the model whose
    template carries those correctives and whose ``posedirs`` are zero (rest joints from the
    original template, as SMPL regresses them before the correctives). Values at θ₁ and the
    gradient with respect to the pose; at θ₀ itself the live pair mesh (``feature=None``)."""
    import equinox as eqx

    from jsmplx._fit import self_collision
    from jsmplx._objective import pair_mesh
    from jsmplx._subset import pose_state, pose_subset

    coll = self_collision(model, max_collisions=64, max_vertices=384)
    jm = joints_model(model)
    rng = np.random.default_rng(8)
    p0 = jsmplx.SMPLXParams(body_pose=jnp.asarray(rng.normal(size=63) * 0.3))
    pose1 = jnp.asarray(rng.normal(size=63) * 0.3)
    betas = jnp.asarray(rng.normal(size=10))
    pairs, count, _ = coll.detect(jsmplx.forward(model, p0).vertices)
    assert int(count) > 0
    s0 = pose_state(jm, p0)
    assert float(jnp.abs(s0.feature @ model.posedirs_cm).max()) > 1e-3  # correctives to freeze
    frozen = pair_mesh(model, pairs, coll.max_vertices, s0.feature)
    live = pair_mesh(model, pairs, coll.max_vertices)
    assert frozen.vertices.posedirs is None
    np.testing.assert_array_equal(frozen.triangles, live.triangles)
    np.testing.assert_allclose(pose_subset(s0, frozen.vertices), pose_subset(s0, live.vertices),
                               atol=1e-12)  # fmt: skip

    nv, npd = model.num_vertices, model.posedirs_cm.shape[0]
    corr = (s0.feature @ model.posedirs_cm).reshape(3, nv)
    blend = model.blend_cm.at[-npd:].set(0.0)
    fields = lambda m: (m.v_template, m.v_template_cm, m.blend_cm)  # noqa: E731
    oracle = eqx.tree_at(fields, model, (model.v_template + corr.T, model.v_template_cm + corr,
                                         blend))  # fmt: skip
    ok = frozen.pairs[:, 0] >= 0  # triangle i and i + K are pair i's (pair_mesh's layout)
    assert int(jnp.sum(ok)) > 0
    keep = jnp.concatenate([ok, ok])[:, None, None]
    w = jnp.asarray(rng.normal(size=(frozen.triangles.shape[0], 3, 3)))

    def got(pose):
        st = pose_state(jm, jsmplx.SMPLXParams(betas=betas, body_pose=pose))
        return jnp.sum(jnp.where(keep, w * pose_subset(st, frozen.vertices)[frozen.triangles], 0))

    def want(pose):
        verts = jsmplx.forward(oracle, jsmplx.SMPLXParams(betas=betas, body_pose=pose)).vertices
        faces = model.faces[jnp.maximum(jnp.concatenate([pairs[:, 0], pairs[:, 1]]), 0)]
        return jnp.sum(jnp.where(keep, w * verts[faces], 0))

    np.testing.assert_allclose(got(pose1), want(pose1), rtol=1e-10)
    np.testing.assert_allclose(jax.grad(got)(pose1), jax.grad(want)(pose1), rtol=1e-9, atol=1e-10)
    # the live pair mesh at θ₁ differs: the correctives of θ₁ are not those of θ₀
    st1 = pose_state(jm, jsmplx.SMPLXParams(betas=betas, body_pose=pose1))
    moved = pose_subset(st1, live.vertices) - pose_subset(st1, frozen.vertices)
    assert float(jnp.abs(jnp.where(keep, moved[frozen.triangles], 0)).max()) > 1e-3


def test_skip_empty_pairs_keeps_the_objective(model, batch):
    """``PairMesh.skip_empty`` (``FitOptions.skip_empty_pairs``, default on): the collision
    stage's objective has the same value and first derivatives (reverse and forward mode,
    under ``vmap`` with a colliding and a collision-free row) as the masked penalty, with
    live pairs and with none."""
    from jsmplx._fit import _zeros_variables, self_collision
    from jsmplx._objective import body_params, pair_mesh

    assert FitOptions().skip_empty_pairs
    coll = self_collision(model, max_collisions=64, max_vertices=384)
    problem = make_problem(model, BodyPrior(kind="l2"), collision=coll)
    rng = np.random.default_rng(5)
    v = _zeros_variables(problem, jnp.float64)
    v = dataclasses.replace(v, body=jnp.asarray(rng.normal(size=v.body.shape) * 0.3))
    pairs, count, _ = coll.detect(jsmplx.forward(model, body_params(problem, v)[0]).vertices)
    assert int(count) > 0
    meshes = [pair_mesh(model, p, 384) for p in (pairs, jnp.full_like(pairs, -1))]
    data, _ = prepare_frames(batch[:1], np.array([[1000.0, 800.0]]), dtype=np.float64)
    d = jax.tree_util.tree_map(lambda x: x[0], data)
    w = stage(default_schedule(jnp.float64), 3)
    f = lambda vv, pm: objective(vv, d, w, problem, True, pm)[0]  # noqa: E731
    skip = lambda pm: dataclasses.replace(pm, skip_empty=True)  # noqa: E731

    def close(a, b):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12 * float(jnp.abs(y).max()))

    # compiled once per form (the mesh is an argument; skip_empty is a static field)
    vag = jax.jit(jax.value_and_grad(f))
    jvp = jax.jit(lambda q, t, pm: jax.jvp(lambda x: f(x, pm), (q,), (t,)))
    t = jax.tree_util.tree_map(jnp.ones_like, v)
    for pm in meshes:
        close(vag(v, skip(pm)), vag(v, pm))
        close(jvp(v, t, skip(pm)), jvp(v, t, pm))
    stack = lambda *xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    vs, pms = stack(v, v), stack(*meshes)
    batched = jax.jit(jax.vmap(jax.value_and_grad(f)))
    close(batched(vs, skip(pms)), batched(vs, pms))


def test_when_any_runs_only_for_live_rows():
    """``when_any`` evaluates its function only when some row is live (counted by a host
    callback inside it), and then gives the plain function's value and gradient."""
    from jsmplx._objective import when_any

    calls = []

    def fn(x, consts):
        jax.debug.callback(lambda: calls.append(1))
        return jnp.sum(jnp.sin(x) ** 2)

    def f(live, x):
        return jax.vmap(jax.value_and_grad(lambda q, a: when_any(a, fn, q)))(x, live)

    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 5)))
    value, grad = jax.jit(f)(jnp.array([False, False]), x)
    jax.block_until_ready(grad)
    assert calls == [] and not np.any(np.asarray(value)) and not np.any(np.asarray(grad))
    value, grad = jax.jit(f)(jnp.array([True, False]), x)
    jax.block_until_ready(grad)
    assert len(calls) >= 1
    want = jax.value_and_grad(lambda q: jnp.sum(jnp.sin(q) ** 2))(x[0])
    np.testing.assert_allclose(value, [want[0], 0.0], rtol=1e-14)
    np.testing.assert_allclose(grad, np.stack([want[1], np.zeros(5)]), rtol=1e-14)


def _collision_rows(model, batch):
    """A collision problem on the 3 rows of ``batch`` (float64) and options with collision."""
    from jsmplx._fit import self_collision

    coll = self_collision(model, max_collisions=64, max_vertices=384)
    problem = make_problem(model, BodyPrior(kind="l2"), collision=coll)
    sched = default_schedule(jnp.float64)
    data, _ = prepare_frames(batch, np.tile([1000.0, 800.0], (3, 1)), dtype=np.float64)
    orient = jnp.asarray(np.tile(initial_orientations(False), (3, 1)), jnp.float64)
    on = dataclasses.replace(OPTS, use_collision=True).for_schedule(sched)
    return problem, sched, data, orient, on


def test_collision_tree_option_reaches_the_fit(model, batch):
    """``FitOptions.collision_tree`` (default on) keeps the set-up's fixed leaf order in the
    compiled fit, whose detections then sort nothing; off, each detection sorts its faces by
    Morton code (two radix passes). The pairs are the same either way (tests/test_collision.py
    checks them against the all-pairs oracle); the soup of this model overflows every buffer,
    so its fits are not compared here."""
    problem, sched, data, orient, on = _collision_rows(model, batch)
    assert on.collision_tree and FitOptions().collision_tree
    off = dataclasses.replace(on, collision_tree=False)
    sorts = lambda o: str(jax.make_jaxpr(  # noqa: E731
        lambda dd: fit_rows(problem, sched, dd, orient, o).loss)(data)).count("sort[")  # fmt: skip
    # the program detects at two places (the collision stages' blocks, the final mesh), and
    # without the tree each detection sorts twice (two radix passes); the one sort left with
    # the tree is pair_mesh's (the distinct corner vertices of the pairs)
    assert sorts(on) == 1 and sorts(off) == 1 + 2 * 2


def test_frozen_correctives_option_reaches_the_fit(model, batch):
    """``FitOptions.frozen_correctives`` (default on): the collision stages' objective has no
    product with the pair vertices' ``(P, 3M)`` pose correctives; only the detection block's
    start forms them, once. Off, the objective's value and its gradient each read them."""
    from jax.extend import core as jex_core

    problem, sched, data, orient, on = _collision_rows(model, batch)
    assert on.frozen_correctives and FitOptions().frozen_correctives
    off = dataclasses.replace(on, frozen_correctives=False)
    shape = (model.posedirs_cm.shape[0], 3 * 384)

    def products(o):
        jaxpr = jax.make_jaxpr(lambda dd: fit_rows(problem, sched, dd, orient, o).loss)(data)
        n = 0
        stack = [jaxpr.jaxpr]
        while stack:
            j = stack.pop()
            for eqn in getattr(j, "jaxpr", j).eqns:
                if eqn.primitive.name == "dot_general" and any(
                    tuple(getattr(x.aval, "shape", ()))[-2:] == shape for x in eqn.invars
                ):
                    n += 1
                stack.extend(jex_core.jaxprs_in_params(eqn.params))
        return n

    assert (products(on), products(off)) == (1, 2)


def test_camera_objective_rigid_root_equals_full_forward(model):
    """The camera stage's shortcut (joints rotated rigidly about the root joint) against the
    full forward pass, value and gradient, for a random non-mean body."""
    import equinox as eqx

    from jsmplx._fit import _zeros_variables
    from jsmplx._objective import body_params, camera_objective, stage

    problem = make_problem(model, BodyPrior(kind="l2"))
    rng = np.random.default_rng(7)
    v = _zeros_variables(problem, jnp.float64)
    v = eqx.tree_at(
        lambda q: (q.body, q.betas, q.left_hand_pose),
        v,
        (jnp.asarray(rng.normal(size=v.body.shape) * 0.3), jnp.asarray(rng.normal(size=10)),
         jnp.asarray(rng.normal(size=v.left_hand_pose.shape))),
    )  # fmt: skip
    rest = forward_joints(problem.joints, body_params(problem, v)[0])
    t = np.concatenate([rng.uniform(100, 900, (118, 2)), np.ones((118, 1))], 1)[None]
    data, _ = prepare_frames(t, np.array([[1000.0, 800.0]]), dtype=np.float64)
    data = jax.tree_util.tree_map(lambda x: x[0], data)
    w = stage(default_schedule(jnp.float64), 0)

    def loss(y, shortcut):
        vv = eqx.tree_at(lambda q: (q.transl, q.global_orient), v, y)
        return camera_objective(vv, data, w, problem, rest if shortcut else None)[0]

    for _ in range(3):
        y = (jnp.asarray(rng.normal(size=3) * [0.2, 0.2, 1.0] + [0, 0, 10.0]),
             jnp.asarray(rng.normal(size=3)))  # fmt: skip
        full, g_full = jax.value_and_grad(loss)(y, False)
        fast, g_fast = jax.value_and_grad(loss)(y, True)
        np.testing.assert_allclose(fast, full, rtol=1e-10)
        for a, b in zip(g_fast, g_full, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8 * float(np.abs(b).max()))


def test_summary_records_the_search_and_the_capped_stages():
    """summary.json per person: the winner, every hypothesis's final loss (None where pruned),
    the capped stages; and the count of persons with a capped stage."""
    from jsmplx._pipeline import PersonResult, RunSummary, _fit_summary

    z = np.zeros(3)
    summary = RunSummary()
    entries = []
    for capped in ([False, True, False], [False, False, False], [True, False, True]):
        extras = {"hypothesis": 2, "hypothesis_name": "front, tilt +0.6",
                  "hypothesis_losses": np.array([5.0, np.inf, 3.0]),
                  "stage_capped": np.array(capped)}  # fmt: skip
        res = PersonResult(*([z] * 16), focal_length=5000.0, extras=extras)
        entries.append(_fit_summary(res, summary))
    assert entries[0] == {"hypothesis": 2, "hypothesis_name": "front, tilt +0.6",
                          "hypothesis_losses": [5.0, None, 3.0], "stages_capped": [1]}  # fmt: skip
    assert entries[2]["stages_capped"] == [0, 2]
    assert summary.to_json()["fit"] == {"persons_with_capped_stages": 2}
    # a collision buffer's overflow (the engine's extra): per person and counted
    for over in (True, False, True):
        res = PersonResult(*([z] * 16), focal_length=5000.0, extras={"collision_overflow": over})
        assert _fit_summary(res, summary) == {"collision_overflow": over}
    assert summary.to_json()["fit"] == {"persons_with_capped_stages": 2,
                                        "persons_with_collision_overflow": 2}  # fmt: skip


def test_serialised_fit_program_equals_the_traced_one(model, batch, tmp_path):
    """With an export folder (the command line sets one next to its compile cache), ``fit``
    serialises its program on first use and later processes deserialise it instead of tracing
    (:mod:`jsmplx._export`). The oracle is the traced program: results must be bit-for-bit
    equal, written from a fresh export and from the file read back (the in-process copy
    dropped); a corrupt file is replaced, not trusted; other options get another file. As in
    the command line, JAX's persistent compilation cache is on beside the export folder (the
    program read back compiles from it)."""
    from jax.experimental.compilation_cache import compilation_cache

    from jsmplx import _export

    kw = dict(prior=BodyPrior(kind="l2"), options=OPTS)
    sizes = np.tile([1000.0, 800.0], (2, 1))
    ref = fit(model, batch[:2], sizes, **kw)
    old_cache = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "xla"))
        compilation_cache.reset_cache()
        _export.set_cache_dir(tmp_path)
        _export._LOADED.clear()  # an earlier test of this process may have loaded it
        first = fit(model, batch[:2], sizes, **kw)
        (path,) = tmp_path.glob("fit-*.jaxexport")
        _export._LOADED.clear()
        again = fit(model, batch[:2], sizes, **kw)  # from the file
        _export._LOADED.clear()
        path.write_bytes(b"not a program")
        repaired = fit(model, batch[:2], sizes, **kw)
        assert path.stat().st_size > 10_000  # exported again and rewritten
        other = fit(model, batch[:2], sizes, prior=BodyPrior(kind="l2"),
                    options=dataclasses.replace(OPTS, max_iters=9))  # fmt: skip
        assert len(list(tmp_path.glob("fit-*.jaxexport"))) == 2
    finally:
        _export.set_cache_dir(None)
        _export._LOADED.clear()
        jax.config.update("jax_compilation_cache_dir", old_cache)
        compilation_cache.reset_cache()
    for out in (first, again, repaired):
        for key in ("joints", "var_body", "loss", "hypothesis", "stage_steps"):
            np.testing.assert_array_equal(out[key], ref[key], err_msg=key)
    assert other["stage_steps"].max() <= 9


def test_serialised_program_falls_back_only_for_its_own_failures(
    model, batch, tmp_path, monkeypatch
):
    """A failure to export the program falls back to the traced one (same result as with no
    export folder); an error raised by the fit itself, when the exported program runs, is
    raised to the caller instead of being run a second time on the traced path."""
    from jsmplx import _export

    kw = dict(prior=BodyPrior(kind="l2"), options=OPTS)
    sizes = np.tile([1000.0, 800.0], (2, 1))
    ref = fit(model, batch[:2], sizes, **kw)

    def no_export(*a, **k):
        raise ValueError("export not supported here")

    class Failing:
        def call(self, *args):
            raise RuntimeError("out of memory while running the fit")

    traced_calls = []
    real_fit_persons = jsmplx._fit.fit_persons
    try:
        _export.set_cache_dir(tmp_path)
        _export._LOADED.clear()
        with monkeypatch.context() as m:
            m.setattr(jax.export, "export", no_export)
            fallback = fit(model, batch[:2], sizes, **kw)
        assert not list(tmp_path.glob("fit-*.jaxexport"))
        with monkeypatch.context() as m:
            m.setattr(_export, "_program", lambda *a: (Failing(), ([], [])))
            m.setattr(jsmplx._fit, "fit_persons",
                      lambda *a: traced_calls.append(1) or real_fit_persons(*a))  # fmt: skip
            with pytest.raises(RuntimeError, match="out of memory"):
                fit(model, batch[:2], sizes, **kw)
    finally:
        _export.set_cache_dir(None)
        _export._LOADED.clear()
    assert traced_calls == []
    for key in ("joints", "var_body", "loss", "hypothesis"):
        np.testing.assert_array_equal(fallback[key], ref[key], err_msg=key)


def test_curvature_scale_is_jacobi_scaling_of_the_stage_objective(model, batch):
    """``curvature_scale``: ``sqrt(m / |H_ii|)`` with ``H_ii`` the Hessian diagonal of the stage
    objective, here checked against central differences of its gradient, ``m`` the median of
    the scaled variables' ``|H_ii|``; hands and eyes keep 1. Under ``vmap`` per row."""
    from jsmplx._fit import _UNSCALED, curvature_scale
    from jsmplx._solver import _ravel

    problem = make_problem(model, BodyPrior(kind="l2"))
    data, _ = prepare_frames(batch, np.tile([1000.0, 800.0], (3, 1)), dtype=np.float64)
    rng = np.random.default_rng(5)
    v = jsmplx.FitVariables(
        transl=jnp.asarray([0.1, -0.2, 12.0]), global_orient=jnp.asarray([np.pi, 0.1, 0.0]),
        body=jnp.asarray(rng.normal(size=63) * 0.1), betas=jnp.asarray(rng.normal(size=10)),
        expression=jnp.asarray(rng.normal(size=10)), jaw_pose=jnp.asarray(rng.normal(size=3)),
        leye_pose=jnp.zeros(3), reye_pose=jnp.zeros(3),
        left_hand_pose=jnp.asarray(rng.normal(size=6)),
        right_hand_pose=jnp.asarray(rng.normal(size=6)))  # fmt: skip
    w = stage(default_schedule(jnp.float64), 4)
    d0 = jax.tree_util.tree_map(lambda x: x[0], data)
    f = lambda y, d=d0: objective(y, d, w, problem)[0]  # noqa: E731
    flat, unravel = _ravel(v)
    grad = jax.jit(jax.grad(lambda x: f(unravel(x))))
    h = 1e-5
    eye = np.eye(flat.shape[0])
    hii = np.array([(grad(flat + h * e) - grad(flat - h * e))[i] / (2 * h)
                    for i, e in enumerate(eye)])  # fmt: skip
    fixed = np.concatenate([np.full(getattr(v, k.name).size, k.name in _UNSCALED)
                            for k in dataclasses.fields(v)])  # fmt: skip
    m = np.median(np.abs(hii[~fixed]))
    expect = np.where(fixed, 1.0, np.sqrt(m / np.maximum(np.abs(hii), 1e-6 * m)))
    scale = jax.jit(lambda y, d: curvature_scale(lambda q: f(q, d), y))
    got = _ravel(scale(v, d0))[0]
    np.testing.assert_allclose(got, expect, rtol=1e-4)
    assert np.ptp(np.log10(expect[~fixed])) > 2  # the objective is badly scaled
    # per row under vmap: row 0 of the batch is the call above
    rows = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), v)
    batched = jax.jit(jax.vmap(scale))(rows, data)
    np.testing.assert_allclose(_ravel(jax.tree_util.tree_map(lambda x: x[0], batched))[0],
                               got, rtol=1e-12)  # fmt: skip


def test_carried_memory_changes_only_the_stages_after_the_first(batched_result):
    """``FitOptions(carry_memory=True)`` (the default) against ``False``: the camera stage and
    stage 1 start from the identity in both (same losses up to round-off); from stage 2 on each
    stage starts from the pairs of the one before, so its iterates differ; no stage increases
    its loss. (That a row fitted alone equals the same row in the batch with the memory
    carried is ``test_vmap_batch_equals_per_row``'s check: ``OPTS`` carries it.)"""
    problem, data, orient, res = batched_result
    opts = OPTS
    assert opts.carry_memory
    ref = fit_rows(problem, default_schedule(), data, orient,
                   dataclasses.replace(OPTS, carry_memory=False))  # fmt: skip
    a, b = np.asarray(res.stage_losses), np.asarray(ref.stage_losses)
    np.testing.assert_allclose(a[:, :2], b[:, :2], rtol=1e-9)  # camera + stage 1
    assert np.all(np.abs(a[:, 2:] - b[:, 2:]) > 1e-9 * np.abs(b[:, 2:]))
    assert np.all(a <= np.asarray(res.stage_start) * (1 + 1e-6))
    assert np.all(np.asarray(ref.stage_losses) <= np.asarray(ref.stage_start) * (1 + 1e-6))


def test_pipelined_stages_equal_one_solve_per_stage(model):
    """``FitOptions(pipeline_stages=True)`` (the default) against ``False`` on rows that meet
    their stages' tolerance at different iterations: each row's stages run the same
    iterations (counts equal) to the same losses, terms and joints (float64, up to
    round-off): only the lockstep of the ``vmap`` changes."""
    problem = make_problem(model, BodyPrior(kind="l2"))
    targets = _targets(model, 4, seed=3, noise=2.0)
    data, _ = prepare_frames(targets, np.tile([1000.0, 800.0], (4, 1)), dtype=np.float64)
    orient = jnp.asarray(np.tile(initial_orientations(False), (4, 1)), jnp.float64)
    opts = dataclasses.replace(OPTS, max_iters=40, rtol=1e-2)
    assert opts.pipeline_stages and FitOptions().pipeline_stages
    res = fit_rows(problem, default_schedule(), data, orient, opts)
    ref = fit_rows(problem, default_schedule(), data, orient,
                   dataclasses.replace(opts, pipeline_stages=False))  # fmt: skip
    steps = np.asarray(ref.stage_steps)
    np.testing.assert_array_equal(np.asarray(res.stage_steps), steps)
    np.testing.assert_array_equal(np.asarray(res.stage_capped), np.asarray(ref.stage_capped))
    np.testing.assert_allclose(np.asarray(res.stage_losses), np.asarray(ref.stage_losses),
                               rtol=1e-9)  # fmt: skip
    np.testing.assert_allclose(np.asarray(res.joints), np.asarray(ref.joints), atol=1e-9)
    for k, v in res.terms.items():
        np.testing.assert_allclose(np.asarray(v), np.asarray(ref.terms[k]), rtol=1e-9,
                                   atol=1e-12, err_msg=k)  # fmt: skip
    # the rows meet a stage's tolerance at different iterations (where the lockstep differs)
    assert not np.asarray(ref.stage_capped)[:, 1:].all()
    assert np.ptp(steps[:, 1:], axis=0).max() > 10


def test_preconditioned_stages_from_the_pruning_stage(batched_result):
    """``FitOptions(precondition=3)``: stages 1–3 are the unscaled ones (the same losses up to
    round-off), stages 4–5 run in scaled variables (other iterates), no stage increases its
    loss, and the scaled stages end lower than the unscaled ones at this small budget."""
    problem, data, orient, ref = batched_result
    res = fit_rows(problem, default_schedule(), data, orient,
                   dataclasses.replace(OPTS, precondition=3))  # fmt: skip
    a, b = np.asarray(res.stage_losses), np.asarray(ref.stage_losses)
    np.testing.assert_allclose(a[:, :4], b[:, :4], rtol=1e-9)  # camera + stages 1-3
    assert np.all(a <= np.asarray(res.stage_start) * (1 + 1e-6))
    assert np.all(np.isfinite(a))
    assert np.all(a[:, -1] < b[:, -1]), (a[:, -1], b[:, -1])
    with pytest.raises(ValueError, match="precondition must be None or a stage index"):
        FitOptions(precondition=-1)
