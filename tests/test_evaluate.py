"""Evaluation metrics (similarity Procrustes, PA-MPJPE, v2v, Table A.1 parts) and the
weight-sensitivity sweep as one ``vmap`` (it must equal a loop of separate fits)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmplx
from jsmplx import evaluate as ev
from jsmplx import openpose
from jsmplx._camera import project
from jsmplx._fit import FitOptions, fit_rows, initial_orientations, prepare_frames
from jsmplx._objective import BodyPrior, default_schedule, make_problem
from jsmplx._sweep import perturbed_schedules, sweep_rows


def _similarity(rng: np.random.Generator) -> tuple[float, np.ndarray, np.ndarray]:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))  # a rotation, not a reflection
    return float(rng.uniform(0.3, 3.0)), q, rng.normal(size=3)


def test_procrustes_recovers_a_known_similarity_exactly() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 3))
    s, r, t = _similarity(rng)
    y = s * x @ r.T + t
    sim = ev.procrustes(x, y)
    np.testing.assert_allclose(sim.scale, s, rtol=1e-12)
    np.testing.assert_allclose(sim.rotation, r, atol=1e-12)
    np.testing.assert_allclose(sim.translation, t, atol=1e-12)
    np.testing.assert_allclose(ev.procrustes_align(x, y), y, atol=1e-12)
    # the inverse direction, batched, and a weighted estimate from a subset
    xb = np.stack([x, 2 * x])
    yb = np.stack([y, y])
    inv = ev.procrustes(yb, xb)
    np.testing.assert_allclose(inv.scale, [1 / s, 2 / s], rtol=1e-12)
    w = (rng.random(40) > 0.5).astype(float)
    noisy = y + (1 - w)[:, None] * rng.normal(size=y.shape)  # only the weighted points are exact
    np.testing.assert_allclose(ev.procrustes(x, noisy, w).apply(x), y, atol=1e-10)


def test_procrustes_never_reflects() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(30, 3))
    y = x * [-1.0, 1.0, 1.0]  # a mirror image: the best rotation is not the mirror
    sim = ev.procrustes(x, y)
    np.testing.assert_allclose(np.linalg.det(sim.rotation), 1.0, atol=1e-12)
    assert ev.pa_mpjpe(x, y) > 0.66  # measured 0.996 (unit-variance points)


def test_pa_mpjpe_and_v2v_zero_for_transformed_copies() -> None:
    rng = np.random.default_rng(2)
    j = rng.normal(size=(3, 127, 3))
    v = rng.normal(size=(3, 500, 3))
    sims = [_similarity(rng) for _ in range(3)]
    jt = np.stack([s * a @ r.T + t for a, (s, r, t) in zip(j, sims, strict=True)])
    vt = np.stack([s * a @ r.T + t for a, (s, r, t) in zip(v, sims, strict=True)])
    np.testing.assert_allclose(ev.pa_mpjpe(jt, j), 0.0, atol=1e-12)
    np.testing.assert_allclose(ev.v2v(vt, v), 0.0, atol=1e-12)
    assert np.all(ev.mpjpe(jt, j) > 0.1)
    res = ev.evaluate_parts(jt, j, vt, v)
    for row in res.values():
        for val in row.values():
            np.testing.assert_allclose(val, 0.0, atol=1e-11)
    # a known error after an exact similarity: every joint moved by 1 cm, the others exact
    shifted = j[0].copy()
    shifted[ev.part_joint_indices()["face"]] += [0.0, 0.0, 0.01]
    tab = ev.evaluate_parts(shifted, j[0], kind="smplx")
    assert tab["body"]["mpjpe_body"] == pytest.approx(0.0, abs=1e-12)
    assert tab["body"]["mpjpe_face"] == pytest.approx(0.01, rel=1e-12)
    # the alignment absorbs part of it: measured 5.6 mm of the 10 mm
    assert 0.0037 < tab["body_hands_face"]["mpjpe_face"] < 0.0084


def test_part_indices_follow_the_openpose_map() -> None:
    p = ev.part_joint_indices("smplx")
    # BODY_25: nose 55, neck 12, shoulders 17/16, wrists 21/20, heels 62/65 (REFERENCE §4)
    assert p["body"].size == 25 and {55, 12, 17, 16, 21, 20, 62, 65} <= set(p["body"].tolist())
    lh = set(p["left_hand"].tolist())
    assert lh == {20, *range(25, 40), *range(66, 71)}
    assert set(p["right_hand"].tolist()) == {21, *range(40, 55), *range(71, 76)}
    assert np.array_equal(p["face"], np.arange(76, 127))
    assert np.array_equal(ev.part_joint_indices("smplx", True)["face"], np.arange(76, 144))
    assert set(p["all"].tolist()) == set(p["body"]) | lh | set(p["right_hand"]) | set(p["face"])
    # SMPL+H: hands shifted by the 3 missing face joints, no face; SMPL: no hands
    h = ev.part_joint_indices("smplh")
    assert set(h["left_hand"].tolist()) == {20, *range(22, 37), *range(52 + 11, 52 + 16)}
    assert h["face"].size == 0 and ev.part_joint_indices("smpl")["hands"].size == 0
    assert ev.infer_layout(127) == ("smplx", False) and ev.infer_layout(73) == ("smplh", False)
    for kind, n in (("smplx", 127), ("smplh", 73), ("smpl", 45)):
        assert ev.part_joint_indices(kind)["all"].max() < n


def test_format_table_rows() -> None:
    rng = np.random.default_rng(3)
    j = rng.normal(size=(2, 127, 3))
    tab = ev.mean_table(ev.evaluate_parts(j + 0.01 * rng.normal(size=j.shape), j))
    text = ev.format_table({"jsmplx": tab}, metrics=("mpjpe_body", "mpjpe_hands"))
    assert text.splitlines()[0].startswith("| method | mpjpe_body (body)")
    assert text.splitlines()[2].startswith("| jsmplx | ")


def test_mean_table_statistics_against_numpy() -> None:
    rng = np.random.default_rng(4)
    j = rng.normal(size=(5, 127, 3))
    res = ev.evaluate_parts(j + 0.02 * rng.normal(size=j.shape), j)
    res["body"]["mpjpe_body"] = np.array([1.0, 2.0, np.nan, 10.0, 3.0])
    mean = ev.mean_table(res, scale=1.0)
    med = ev.mean_table(res, statistic="median", scale=1.0)
    assert mean["body"]["mpjpe_body"] == pytest.approx(4.0)  # the NaN row is left out
    assert med["body"]["mpjpe_body"] == pytest.approx(2.5)
    hands = np.asarray(res["body"]["mpjpe_hands"])
    assert med["body"]["mpjpe_hands"] == pytest.approx(float(np.median(hands)))
    with pytest.raises(ValueError, match="statistic"):
        ev.mean_table(res, statistic="mode")


@pytest.fixture(scope="module")
def tiny_problem(golden):
    meta = json.loads((golden / "smplx_cases.json").read_text())
    m = jsmplx.load_model(golden / "model.npz", vertex_ids=meta["vertex_ids"], dtype=jnp.float64)
    rng = np.random.default_rng(0)
    p = jsmplx.SMPLXParams(
        global_orient=jnp.asarray(initial_orientations(False) + rng.normal(size=3) * 0.1),
        body_pose=jnp.asarray(rng.normal(size=63) * 0.1),
        betas=jnp.asarray(rng.normal(size=10) * 0.5),
        transl=jnp.asarray([0.1, -0.2, 12.0]),
    )
    j = jsmplx.forward(m, p).joints[openpose.model_joint_map("smplx")]
    x = np.asarray(project(j, 5000.0, jnp.array([500.0, 400.0]), jnp.zeros(3)))
    t = np.concatenate([x, np.ones((118, 1))], 1)[None]
    data, _ = prepare_frames(t, np.array([[1000.0, 800.0]]), dtype=np.float64)
    orient = jnp.asarray(initial_orientations(False)[None])
    return make_problem(m, BodyPrior(kind="l2")), data, orient


def test_sweep_as_vmap_equals_a_loop_of_fits(tiny_problem) -> None:
    problem, data, orient = tiny_problem
    base = jax.tree_util.tree_map(lambda x: x[:2], default_schedule(jnp.float64))
    sweep = perturbed_schedules(base, factors=(0.25,), leaves=("body",))
    assert sweep.labels == (("base", 0.0), ("body", 0.25))
    np.testing.assert_allclose(sweep.schedules.body[1], 1.25 * base.body)
    np.testing.assert_array_equal(sweep.schedules.shape[1], base.shape)
    # optimistix's L-BFGS compiles in half the time of the default solver; the sweep does not
    # depend on the method
    opts = FitOptions(max_iters=3, camera_iters=3, use_collision=False, method="optx_lbfgs")
    both = sweep_rows(problem, sweep.schedules, data, orient, opts)
    assert both.joints.shape[:2] == (2, 1)
    for k in range(2):
        s = jax.tree_util.tree_map(lambda x, k=k: x[k], sweep.schedules)
        one = fit_rows(problem, s, data, orient, opts)
        np.testing.assert_allclose(both.joints[k], one.joints, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(both.loss[k], one.loss, rtol=1e-9)
    assert not np.allclose(both.loss[0], both.loss[1])  # the weight change reached the fit


def test_eval_set_is_deterministic_and_exact() -> None:
    from jsmplx._evalset import NoiseOptions, make_eval_set

    noise = NoiseOptions(drop=0.2, wrong=0.2)
    a = make_eval_set(2, seed=3, focal_lengths=(1000.0, 5000.0), noise=noise)
    b = make_eval_set(2, seed=3, focal_lengths=(1000.0, 5000.0), noise=noise)
    np.testing.assert_array_equal(a.targets_noisy, b.targets_noisy)
    np.testing.assert_array_equal(a.focal_lengths, [1000.0, 5000.0])
    jm = openpose.model_joint_map("smplx")
    for i in range(2):
        j = a.joints[i, jm]
        xy = a.focal_lengths[i] * j[:, :2] / j[:, 2:] + a.image_sizes[i] / 2
        seen = a.targets_exact[i, :, 2] > 0
        np.testing.assert_allclose(a.targets_exact[i, seen, :2], xy[seen], atol=1e-6)
    kept = a.targets_noisy[..., 2] > 0
    assert abs(kept.mean() - 0.8) < 0.04  # 20 % dropped: measured 78.4 % kept of 236
    moved = np.linalg.norm(a.targets_noisy[..., :2] - a.targets_exact[..., :2], axis=-1)
    # the wrong-confidence points, 0.2 / 0.8 of the kept ones: measured 28.6 %
    assert abs((moved[kept] > 20).mean() - 0.25) < 0.06
    assert np.all(a.targets_noisy[kept & (moved > 20), 2] >= 0.7)
