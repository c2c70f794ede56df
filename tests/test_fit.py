"""The fitting engine on the golden-format model: exactness under vmap and sharding, stage
losses, NaN safety, the vertex-subset path, weights from the reference YAML keys."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap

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
    schedule_from_config,
)
from jsmplx._rotations import rodrigues
from jsmplx._subset import forward_joints, joints_model

OPTS = FitOptions(max_iters=8, camera_iters=8, use_collision=False)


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


def test_orientation_flip_rows(model, batch):
    b = batch.copy()
    # squeeze the shoulders together: under 25 px, the flipped orientation is tried too
    mid = (b[0, 2, :2] + b[0, 5, :2]) / 2
    b[0, 2, :2] = mid - [5, 0]
    b[0, 5, :2] = mid + [5, 0]
    out = fit(model, b[:2], np.array([1000.0, 800.0]), prior=BodyPrior(kind="l2"), options=OPTS)
    assert out["flipped"].shape == (2,) and not out["flipped"][1]
    flip = rodrigues(jnp.asarray(initial_orientations(True)))
    base = rodrigues(jnp.asarray(initial_orientations(False)))
    np.testing.assert_allclose(base.T @ flip, np.diag([-1.0, 1.0, -1.0]), atol=1e-6)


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
        "jaw_pose_prior_weights": [[4040.0, 40400.0, 40400.0]] * 2 + [[574.0, 5740.0, 5740.0]]
        + [[47.8, 478.0, 478.0]] * 2,
        "hand_joints_weights": [0.0, 0.0, 0.0, 0.1, 2.0],
        "face_joints_weights": [0.0, 0.0, 0.0, 0.0, 2.0],
        "coll_loss_weights": [0.0, 0.0, 0.0, 0.01, 1.0],
    }
    a = schedule_from_config(cfg)
    b = default_schedule()
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(x, y)


_SHARD_SCRIPT = textwrap.dedent(
    """
    import json, sys, numpy as np, jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)  # equal up to round-off: compare in float64
    import jsmplx
    from jsmplx._fit import FitOptions, fit_rows, initial_orientations, prepare_frames
    from jsmplx._objective import BodyPrior, default_schedule, make_problem
    assert jax.device_count() == 2, jax.devices()
    golden, tfile = sys.argv[1], sys.argv[2]
    meta = json.load(open(golden + "/smplx_cases.json"))
    m = jsmplx.load_model(golden + "/model.npz", vertex_ids=meta["vertex_ids"], dtype=jnp.float64)
    t = np.load(tfile)
    problem = make_problem(m, BodyPrior(kind="l2"))
    data, _ = prepare_frames(t, np.tile([1000.0, 800.0], (2, 1)), dtype=np.float64)
    orient = jnp.asarray(np.tile(initial_orientations(False), (2, 1)))
    opts = FitOptions(max_iters=4, camera_iters=4, use_collision=False)
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("batch",))
    sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    ds, os_ = jax.device_put((data, orient), sh)
    a = fit_rows(problem, default_schedule(), ds, os_, opts)
    assert len(a.joints.sharding.device_set) == 2
    one = jax.devices()[0]
    b = fit_rows(problem, default_schedule(), jax.device_put(data, one),
                 jax.device_put(orient, one), opts)  # fmt: skip
    print(json.dumps(float(np.abs(np.asarray(a.joints) - np.asarray(b.joints)).max())))
    """
)


def test_sharded_over_two_host_devices_equals_unsharded(model, batch, golden, tmp_path):
    tfile = tmp_path / "t.npy"
    np.save(tfile, batch[:2])
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run(
        [sys.executable, "-c", _SHARD_SCRIPT, str(golden), str(tfile)],
        capture_output=True, text=True, env=env, timeout=600,
        cwd=pathlib.Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert float(proc.stdout.strip().splitlines()[-1]) <= 1e-9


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
