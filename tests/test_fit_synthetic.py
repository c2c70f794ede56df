"""Fitting the procedural body to exact synthetic 2D keypoints: recovered 3D joints.

Tolerances come from measurements on this body (benchmarks/RESULTS.md, "Fit accuracy against
the iteration budget", `python -m benchmarks.budget`): with exact 2D keypoints, 30 L-BFGS
iterations per stage and the demo VPoser prior, the body PA-MPJPE of 8 frames was 42–209 mm
(median 65 mm) against 117–190 mm (median 166 mm) for the mean pose; the large values are
monocular depth ambiguities of limbs under a 5000 px focal length. The test (4 other frames,
30 iterations to stay fast) asserts a median under 90 mm, a clear gain over the mean pose, and a
2D fit within pixels (median 4.8 px measured).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import jsmplx
from jsmplx import evaluate, openpose, synthetic, vposer
from jsmplx._camera import project
from jsmplx._fit import FitOptions, fit
from jsmplx._objective import BodyPrior

N = 4


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    return synthetic.make_frames(N, seed=3, render=False)


@pytest.fixture(scope="module")
def fitted(frames):
    model = jsmplx.load_model(synthetic.model_path(), num_pca_comps=12, dtype=jnp.float64)
    targets, sizes, focal = [], [], []
    for fr in frames:
        targets.append(openpose.person_targets(fr.keypoints["people"][0]))
        sizes.append(fr.ground_truth["image_size"])
        focal.append(float(fr.ground_truth["focal_length"]))
    targets = np.stack(targets)
    prior = BodyPrior(kind="vposer", vposer=vposer.load_demo(dtype=jnp.float64))
    opts = FitOptions(max_iters=30, camera_iters=30, use_collision=False)
    out = fit(model, targets, np.stack(sizes), prior=prior, focal_lengths=np.array(focal),
              options=opts)  # fmt: skip
    return model, targets, np.array(focal), np.stack(sizes), out


def test_recovers_body_joints(frames, fitted):
    model, _, _, _, out = fitted
    gt = np.stack([fr.ground_truth["joints"][0][:127] for fr in frames])
    body = slice(0, 22)
    err = evaluate.pa_mpjpe(out["joints"][:, body], gt[:, body])
    rest = np.asarray(jsmplx.forward(model, jsmplx.SMPLXParams()).joints)[body]
    base = evaluate.pa_mpjpe(np.broadcast_to(rest, gt[:, body].shape), gt[:, body])
    assert np.median(err) < 0.090, err
    assert np.median(err) < 0.6 * np.median(base), (err, base)


def test_reprojection_and_stage_losses(fitted):
    model, targets, focal, sizes, out = fitted
    jmap = openpose.model_joint_map("smplx")
    for i in range(N):
        x = np.asarray(project(jnp.asarray(out["joints"][i][jmap]), focal[i],
                               jnp.asarray(sizes[i] / 2.0), jnp.zeros(3)))  # fmt: skip
        r = np.linalg.norm(x - targets[i, :, :2], axis=-1)
        assert np.median(r[:25]) < 12.0, r[:25]
    assert np.all(out["stage_losses"] <= out["stage_start"] * (1 + 1e-9))


def test_collision_term_reduces_self_intersections():
    """With the collision term (stages 3–5) the fits of frames whose unconstrained fit
    self-intersects keep fewer intersecting triangle pairs, counted by the BVH detector
    (itself checked against the all-pairs oracle in test_collision.py). Measured on these 8
    frames at 30 iterations (float32 model, x64 solver): 1079 pairs in total without the
    term, 861 with it (one frame from 218 to 6)."""
    import jax

    from jsmplx._evalset import make_eval_set
    from jsmplx._fit import self_collision

    es = make_eval_set(8, seed=0)
    model = jsmplx.load_model(synthetic.model_path(), dtype=jnp.float32)
    prior = BodyPrior(kind="vposer", vposer=vposer.load_demo())
    sc = self_collision(model)
    count = jax.jit(jax.vmap(lambda v: sc.detect(v)[1]))
    pairs, terms = {}, {}
    for on in (False, True):
        opts = FitOptions(max_iters=30, collision_iters=30, use_collision=on)
        out = fit(model, es.targets(False), es.image_sizes, prior=prior,
                  focal_lengths=es.focal_lengths, options=opts, batch_size=8)  # fmt: skip
        pairs[on] = np.asarray(count(jnp.asarray(out["vertices"])))
        terms[on] = np.asarray(out["terms"]["collision"])
    assert pairs[False].sum() > 0, "no self-intersection to remove: the test needs other frames"
    assert np.all(terms[False] == 0) and terms[True][:, 3:].max() > 0, terms
    assert pairs[True].sum() < pairs[False].sum(), pairs
