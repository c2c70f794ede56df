"""Priors of the SMPLify-X objective: GMM against numpy, angle-prior signs, weight conventions."""

from __future__ import annotations

import os
import pickle
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsmplx import priors
from jsmplx._posegen import JOINT_LIMITS_DEG, JOINT_NAMES, sample_body_poses


def _np_gmm(raw: dict, x: np.ndarray, dim: int) -> float:
    """Direct numpy max-mixture NLL of REFERENCE §6, on the ``dim``-D marginal."""
    vals = []
    dets = [np.linalg.det(c[:dim, :dim]) for c in raw["covars"]]
    for mu, cov, w, det in zip(raw["means"], raw["covars"], raw["weights"], dets, strict=True):
        d = x - mu[:dim]
        quad = d @ np.linalg.solve(cov[:dim, :dim], d)
        norm = (2 * np.pi) ** (dim / 2) * np.sqrt(det) / np.sqrt(min(dets))
        vals.append(0.5 * quad - np.log(w / norm))
    return min(vals)


@pytest.mark.parametrize("dim", [63, 69])
def test_gmm_prior_matches_numpy(dim: int) -> None:
    gmm, raw = priors.make_random_gmm(8, 69, seed=1, marginal=dim)
    rng = np.random.default_rng(0)
    xs = rng.normal(scale=0.4, size=(10, dim))
    got = jax.vmap(priors.gmm_prior, (None, 0, None))(gmm, jnp.asarray(xs), 2.0)
    want = np.array([_np_gmm(raw, x, dim) for x in xs]) * 4.0
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-3)
    g = jax.grad(priors.gmm_prior, argnums=1)(gmm, jnp.asarray(xs[0]), 1.0)
    assert np.all(np.isfinite(np.asarray(g)))


def test_load_gmm_dict_layout(tmp_path) -> None:
    _, raw = priors.make_random_gmm(8, 69, seed=2)
    path = tmp_path / "gmm_08.pkl"
    path.write_bytes(pickle.dumps(raw, protocol=2))
    gmm = priors.load_gmm(path)
    assert gmm.means.shape == (8, 63) and gmm.precisions.shape == (8, 63, 63)
    x = np.linspace(-0.5, 0.5, 63)
    np.testing.assert_allclose(
        priors.gmm_prior(gmm, jnp.asarray(x), 1.0), _np_gmm(raw, x, 63), rtol=2e-5
    )


class GMM:  # pickled under a fake sklearn module name below
    pass


@pytest.mark.parametrize("protocol", [1, 2])
def test_load_gmm_sklearn_object_without_sklearn(tmp_path, protocol) -> None:
    """An old sklearn ``GMM`` pickle (NEWOBJ or copy_reg._reconstructor) loads without sklearn."""
    _, raw = priors.make_random_gmm(4, 69, seed=3)
    obj = GMM()
    obj.means_, obj.covars_, obj.weights_ = raw["means"], raw["covars"], raw["weights"]
    obj.n_components = 4
    data = pickle.dumps(obj, protocol=protocol)
    here = f"c{GMM.__module__}\nGMM\n".encode()
    assert here in data
    data = data.replace(here, b"csklearn.mixture.gmm\nGMM\n")
    path = tmp_path / "gmm.pkl"
    path.write_bytes(data)
    gmm = priors.load_gmm(path, dim=None)
    assert gmm.means.shape == (4, 69)
    assert "sklearn" not in sys.modules
    x = np.full(69, 0.1)
    np.testing.assert_allclose(
        priors.gmm_prior(gmm, jnp.asarray(x), 1.0), _np_gmm(raw, x, 69), rtol=2e-5
    )


class _Payload:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (os.system, (f"touch {self.marker}",))


def test_load_gmm_refuses_other_globals(tmp_path) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "gmm_08.pkl"
    path.write_bytes(pickle.dumps({"means": _Payload(str(marker))}, protocol=2))
    with pytest.raises(priors.UnsafeGMMError, match="refuses to load global"):
        priors.load_gmm(path)
    assert not marker.exists()


def test_angle_prior_sign_conventions() -> None:
    w = 3.17 * 4.78
    zero = jnp.zeros(63)
    np.testing.assert_allclose(priors.angle_prior(zero, w), 4 * w)
    names = {i: n for i, n in enumerate(JOINT_NAMES)}
    # index → (joint, axis) matches the documented meaning
    assert [(names[i // 3], "xyz"[i % 3]) for i in priors.ANGLE_PRIOR_INDICES] == [
        ("left_elbow", "y"),
        ("right_elbow", "y"),
        ("left_knee", "x"),
        ("right_knee", "x"),
    ]
    natural = {52: -1.0, 55: 1.0, 9: 1.2, 12: 1.2}  # flexed elbows and knees
    for idx, angle in natural.items():
        bent = zero.at[idx].set(angle)
        hyper = zero.at[idx].set(-angle)
        assert priors.angle_prior(bent, w) < 4 * w < priors.angle_prior(hyper, w)
        # the gradient pushes a hyper-extended joint back toward natural flexion
        g = jax.grad(priors.angle_prior)(hyper, w)
        assert np.sign(g[idx]) == -np.sign(angle)  # descent (−g) moves θ toward natural flexion
    # the joint limits of the pose generator bend the way the prior prefers
    for idx, sign in zip(priors.ANGLE_PRIOR_INDICES, priors.ANGLE_PRIOR_SIGNS, strict=True):
        lo, hi = JOINT_LIMITS_DEG[idx // 3, idx % 3]
        assert (hi if sign > 0 else -lo) <= 0.0
    poses = sample_body_poses(2000, 0, plausibility=0.3)
    s = np.asarray(priors.ANGLE_PRIOR_SIGNS)
    assert np.all(poses[:, list(priors.ANGLE_PRIOR_INDICES)] * s < 0.045)  # measured max 0.030


def test_l2_priors_and_weight_conventions() -> None:
    z = jnp.arange(32.0) / 10
    np.testing.assert_allclose(priors.vposer_latent_prior(z, 3.0), 9.0 * np.sum(np.asarray(z) ** 2))
    b = jnp.ones(10)
    np.testing.assert_allclose(priors.l2_prior(b, 5.0), 250.0)
    jaw = jnp.array([0.1, 0.01, -0.02])
    wts = jnp.array([4040.0, 40400.0, 40400.0])
    np.testing.assert_allclose(
        priors.jaw_prior(jaw, wts), np.sum((np.asarray(wts) * np.asarray(jaw)) ** 2), rtol=1e-12
    )
    # pure and transformable
    zs = jnp.stack([z, 2 * z])
    np.testing.assert_allclose(
        jax.vmap(priors.vposer_latent_prior, (0, None))(zs, 2.0),
        [priors.vposer_latent_prior(z, 2.0), priors.vposer_latent_prior(2 * z, 2.0)],
    )
    np.testing.assert_allclose(jax.jit(priors.l2_prior)(b, 5.0), 250.0)
    g = jax.grad(priors.vposer_latent_prior)(z, 2.0)
    np.testing.assert_allclose(g, 8.0 * np.asarray(z))


def test_pose_generator_is_seeded_and_within_limits() -> None:
    from scipy.spatial.transform import Rotation

    from jsmplx._posegen import sample_body_euler

    a = sample_body_poses(300, 7, plausibility=0.2)
    np.testing.assert_array_equal(a, sample_body_poses(300, 7, plausibility=0.2))
    assert a.shape == (300, 63) and not np.allclose(a, sample_body_poses(300, 8, plausibility=0.2))
    euler = sample_body_euler(300, 7, plausibility=0.2)
    rz = Rotation.from_euler("ZYX", euler.reshape(-1, 3)[:, ::-1], degrees=True)
    np.testing.assert_allclose(rz.as_rotvec(), a.reshape(-1, 3), atol=1e-12)
    assert np.all(euler >= JOINT_LIMITS_DEG[..., 0] - 1e-6)
    assert np.all(euler <= JOINT_LIMITS_DEG[..., 1] + 1e-6)
    # higher plausibility → poses closer to the archetypes → smaller spread
    spread = [np.std(sample_body_poses(2000, 0, plausibility=p)) for p in (1.0, 0.0)]
    assert spread[0] < spread[1]
