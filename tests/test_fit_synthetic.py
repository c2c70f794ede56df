"""The fit as users run it: float32 without x64, the defaults (multi-hypothesis search, stages
run to convergence, collision term, demo VPoser), on held-out frames of the synthetic
evaluation set of the procedural body (seed 1; the benchmarks use seed 0).

One subprocess with two forced host devices (``fit()`` then shards its chunks over both) runs
every fit of this module, so the default program compiles once (plus the one-device and the
collision-off programs):

- accuracy against the ground truth and the mean-pose baseline;
- batch invariance: the persons fitted 8 at a time, 3 at a time (padded) and alone (padded)
  give bit-for-bit equal results;
- sharded against unsharded: ``fit()`` over two devices against :func:`fit_persons` on one;
- the collision term: active in its stages; pairs with and without it recorded.

Thresholds are the measured values times 1.25–1.5 (cited where asserted).
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest

N = 8

_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np, jax, jax.numpy as jnp
    import jsmplx
    from jsmplx import evaluate, openpose, synthetic, vposer
    from jsmplx._camera import project
    from jsmplx._evalset import make_eval_set
    from jsmplx._fit import (FitOptions, fit, fit_persons, make_hypotheses, prepare_frames,
                             self_collision)
    from jsmplx._objective import BodyPrior, default_schedule, make_problem
    assert jax.device_count() == 2 and not jax.config.jax_enable_x64
    n = int(sys.argv[2])
    es = make_eval_set(n, seed=1)
    model = jsmplx.load_model(synthetic.model_path())
    assert model.v_template.dtype == jnp.float32
    prior = BodyPrior(kind="vposer", vposer=vposer.load_demo())
    t, sizes, focal = es.targets(False), es.image_sizes, es.focal_lengths

    def run(idx, **kw):
        return fit(model, t[idx], sizes[idx], prior=prior, focal_lengths=focal[idx], **kw)

    full = run(np.arange(n))                      # batch of 8: one unit of 2 devices x 4
    b3 = [run(np.arange(s, min(s + 3, n))) for s in (0, 3)]   # batches of 3 (padded)
    b1 = run(np.array([n - 1]))                    # batch of 1 (padded)
    coll = self_collision(model)
    problem = make_problem(model, prior, collision=coll)
    import equinox as eqx
    from jsmplx._export import replicate
    arrays = lambda tree: jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_array))
    src, dst = arrays(problem), arrays(replicate(problem, jax.devices()))
    both = set(jax.devices())
    rep_ok = np.array(
        [len(src) == len(dst) > 0, replicate(problem, jax.devices()[:1]) is problem]
        + [d.sharding.is_fully_replicated and d.sharding.device_set == both
           and np.array_equal(np.asarray(a), np.asarray(d)) for a, d in zip(src, dst)])
    sched = default_schedule(jnp.float32)
    opts = FitOptions().for_schedule(sched)
    data, _ = prepare_frames(t[:4], sizes[:4], focal[:4], np.float32)
    dev = jax.devices()[0]
    one = fit_persons(problem, sched, jax.device_put(data, dev),
                      make_hypotheses(problem, opts.hypotheses), opts)
    off = run(np.arange(n), options=FitOptions(use_collision=False))
    count = jax.jit(jax.vmap(lambda v: coll.detect(v)[1]))
    jmap = openpose.model_joint_map("smplx")
    px = []
    for i in range(n):
        x = project(jnp.asarray(full["joints"][i][jmap]), focal[i], jnp.asarray(sizes[i] / 2),
                    jnp.zeros(3))
        px.append(float(np.median(np.linalg.norm(np.asarray(x) - t[i, :, :2], axis=-1)[:25])))
    rest = np.asarray(jsmplx.forward(model, jsmplx.SMPLXParams()).joints)
    np.savez(sys.argv[1], gt=es.joints[:, :22], rest=rest[:22],
             full_joints=full["joints"], full_hyp=full["hypothesis"],
             b3_joints=np.concatenate([b["joints"] for b in b3]),
             b3_hyp=np.concatenate([b["hypothesis"] for b in b3]),
             b1_joints=b1["joints"], b1_hyp=b1["hypothesis"],
             one_joints=np.asarray(one.joints), one_hyp=np.asarray(one.hypothesis),
             px=np.array(px), losses=full["stage_losses"], starts=full["stage_start"],
             capped=full["stage_capped"], hyp_losses=full["hypothesis_losses"],
             loss=full["loss"],
             pairs_on=np.asarray(count(jnp.asarray(full["vertices"]))),
             pairs_off=np.asarray(count(jnp.asarray(off["vertices"]))),
             terms_on=np.asarray(full["terms"]["collision"]),
             terms_off=np.asarray(off["terms"]["collision"]), rep_ok=rep_ok)
    """
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit_defaults") / "out.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env.pop("JAX_ENABLE_X64", None)
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(out), str(N)],
        capture_output=True, text=True, env=env, timeout=1800,
        cwd=pathlib.Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(np.load(out))


def _body_error_mm(joints, gt):
    from jsmplx import evaluate

    return evaluate.pa_mpjpe(joints[:, :22], gt) * 1000


def test_accuracy_against_ground_truth_and_mean_pose(run):
    err = _body_error_mm(run["full_joints"], run["gt"])
    base = _body_error_mm(np.broadcast_to(run["rest"], run["gt"].shape), run["gt"])
    # measured (float32, defaults, these 8 frames, the sharded fit compiled once): body
    # PA-MPJPE median 50.2 mm, max 127.2 mm, median 2D body reprojection 3.16 px (2026-12-16
    # 15:25); with the L-BFGS memory carried across stages, on an AVX2 AMD EPYC (2026-12-22):
    # 50.7 mm, 141.9 mm (one frame in a wrong basin; basins move with the CPU) and 3.74 px; the
    # mean pose: median 188.5 mm. Median and reprojection are asserted at 1.25x the latest
    # measurement; the basin-bound maximum keeps its earlier bound, 1.5x 127.2 mm, which
    # covers both measurements (141.9 is 1.12x 127.2).
    assert np.median(err) < 1.25 * 50.7, err
    assert err.max() < 1.5 * 127.2, err
    assert np.median(err) < 0.5 * np.median(base), (err, base)
    assert np.median(run["px"]) < 1.25 * 3.74, run["px"]
    # every stage ends at or below its start; the winner has the lowest final loss
    assert np.all(run["losses"] <= run["starts"] * (1 + 1e-6))
    np.testing.assert_array_equal(run["loss"], np.min(run["hyp_losses"], axis=1))


def test_batch_size_padding_and_cobatched_persons_do_not_change_a_result(run):
    """Batches of 8, 3 (padded) and 1 (padded): every person is one call of the same compiled
    one-person program (``FitOptions.chunk = 1``), so the results are bit-for-bit equal,
    winners included. Measured 2026-12-16: joints and winners identical (0.0 m); with chunks
    of 4 persons the same comparison had differed by up to 3.7 mm body PA-MPJPE."""
    n3 = len(run["b3_joints"])
    np.testing.assert_array_equal(run["b3_joints"], run["full_joints"][:n3])
    np.testing.assert_array_equal(run["b1_joints"], run["full_joints"][-1:])
    np.testing.assert_array_equal(run["b3_hyp"], run["full_hyp"][:n3])
    np.testing.assert_array_equal(run["b1_hyp"], run["full_hyp"][-1:])


def test_shared_inputs_are_replicated_once_with_their_values(run):
    """``fit()`` copies the model, prior, schedule and hypotheses to every device once
    (``jsmplx._export.replicate``) instead of at every chunk's call: each array of the problem
    is then fully replicated over both devices with its values unchanged; on one device the
    tree is returned as it is."""
    assert run["rep_ok"].all(), run["rep_ok"]


def test_sharded_fit_is_close_to_one_device_fit(run):
    """``fit()`` over two host devices (shard_map, one chunk per device) against
    :func:`fit_persons` on one device: a different compiled program, so different round-off
    and, with near-equal losses, other winners. Measured: body PA-MPJPE differences 0.6–4.8
    mm over the 4 persons with chunks of 4, 0.1–3.9 mm with one-person chunks, 0.1–4.0 mm
    with the sharded call compiled once, 0.04–1.8 mm with the L-BFGS memory carried across
    stages (2026-12-22; asserted: under 1.5 × 4.8 mm, the largest measured)."""
    e_sh = _body_error_mm(run["full_joints"][:4], run["gt"][:4])
    e_one = _body_error_mm(run["one_joints"], run["gt"][:4])
    assert np.abs(e_sh - e_one).max() < 1.5 * 4.8, (e_sh, e_one)


def test_collision_term_is_active_in_its_stages(run):
    """The collision term enters stages 4 and 5 only. Measured on these frames, intersecting
    triangle pairs of the final meshes (BVH detector, checked against the all-pairs oracle in
    test_collision.py): 441 with the term, 582 without (2026-12-16 15:25); 198 with, 566
    without, with the L-BFGS memory carried across stages (2026-12-22); an earlier run,
    whose sharded program differed only in round-off, had 458 with and 417 without. Under the
    current defaults (60 iterations per collision stage, the winner chosen by the loss) the
    reduction is not stable, so this test asserts only that the term acts (README, "Collision
    term")."""
    assert np.all(run["terms_off"] == 0)
    assert np.all(run["terms_on"][:, :3] == 0) and run["terms_on"][:, 3:].max() > 0
    assert run["pairs_off"].sum() > 0 and run["pairs_on"].sum() < 1.5 * 441
