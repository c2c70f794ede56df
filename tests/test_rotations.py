"""Rotation conversions: proper rotations from 6D, round trips (incl. near π), safe gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsmplx._rotations import (
    matrix_to_axis_angle,
    matrix_to_quaternion,
    quaternion_to_axis_angle,
    rodrigues,
    sixd_to_matrix,
)


def _random_axis_angle(rng: np.random.Generator, n: int, max_angle: float = np.pi) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))


def _rotvec_matrix_np(r: np.ndarray) -> np.ndarray:
    """Independent Rodrigues via the matrix exponential of the skew matrix (scipy)."""
    from scipy.linalg import expm

    out = []
    for v in r:
        k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        out.append(expm(k))
    return np.stack(out)


def test_sixd_gives_proper_rotations() -> None:
    x = jax.random.normal(jax.random.PRNGKey(0), (500, 6), jnp.float64) * 3
    r = sixd_to_matrix(x)
    eye = np.broadcast_to(np.eye(3), r.shape)
    np.testing.assert_allclose(r @ jnp.swapaxes(r, -1, -2), eye, atol=1e-12)
    np.testing.assert_allclose(jnp.linalg.det(r), 1.0, atol=1e-12)
    # first column is the normalised a = x[0, 2, 4] (3×2 row-major reading)
    a = np.asarray(x)[:, 0::2]
    np.testing.assert_allclose(r[:, :, 0], a / np.linalg.norm(a, axis=1, keepdims=True), atol=1e-12)


def test_sixd_of_matrix_columns_is_identity_map() -> None:
    rng = np.random.default_rng(1)
    r = _rotvec_matrix_np(_random_axis_angle(rng, 50))
    six = r[:, :, :2].reshape(50, 6)  # row-major 3×2 of the first two columns
    np.testing.assert_allclose(sixd_to_matrix(jnp.asarray(six)), r, atol=1e-12)


def test_rodrigues_matches_matrix_exponential() -> None:
    rng = np.random.default_rng(2)
    aa = np.concatenate([_random_axis_angle(rng, 100), 1e-5 * rng.normal(size=(5, 3))])
    np.testing.assert_allclose(rodrigues(jnp.asarray(aa)), _rotvec_matrix_np(aa), atol=1e-12)


@pytest.mark.parametrize("max_angle", [np.pi - 1e-3, np.pi])
def test_matrix_axis_angle_round_trip(max_angle: float) -> None:
    rng = np.random.default_rng(3)
    aa = _random_axis_angle(rng, 400, max_angle)
    # plus angles right at / next to π and near 0, and axis-aligned cases (the four-case switch)
    extra = []
    for axis in np.eye(3):
        for ang in (np.pi, np.pi - 1e-7, np.pi - 1e-4, 1e-9, 0.0, 2.0):
            extra.append(axis * ang)
            extra.append(-axis * ang)
    aa = np.concatenate([aa, np.array(extra)])
    r = rodrigues(jnp.asarray(aa))
    back = matrix_to_axis_angle(r)
    assert np.all(np.linalg.norm(np.asarray(back), axis=1) <= np.pi + 1e-9)
    np.testing.assert_allclose(rodrigues(back), r, atol=1e-6)
    # away from π the vector itself is recovered
    ok = np.linalg.norm(aa, axis=1) < np.pi - 1e-2
    np.testing.assert_allclose(np.asarray(back)[ok], aa[ok], atol=1e-8)


def test_quaternion_is_unit_and_consistent() -> None:
    rng = np.random.default_rng(4)
    r = rodrigues(jnp.asarray(_random_axis_angle(rng, 200)))
    q = matrix_to_quaternion(r)
    np.testing.assert_allclose(jnp.linalg.norm(q, axis=-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(rodrigues(quaternion_to_axis_angle(q)), r, atol=1e-8)


def test_rotations_match_golden_decoder_outputs(golden) -> None:
    """torchgeometry's matrix → axis-angle of the reference = ours, on the golden matrices."""
    d = np.load(golden / "vposer_cases.npz")
    for v in (1, 2):
        mat = jnp.asarray(d[f"v{v}_pose_body_matrot"], jnp.float64).reshape(16, 21, 3, 3)
        aa = matrix_to_axis_angle(mat)
        np.testing.assert_allclose(aa, d[f"v{v}_pose_body"], atol=2e-5)


def test_rodrigues_grad_finite_at_zero() -> None:
    f = lambda r: jnp.sum(rodrigues(r) * jnp.arange(9.0).reshape(3, 3))
    g = jax.grad(f)(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    # d/dr of R = I + [r]_x at 0: the derivative of Σ W∘[r]_x
    w = np.arange(9.0).reshape(3, 3)
    expected = np.array([w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]])
    np.testing.assert_allclose(g, expected, atol=1e-12)
    jac = jax.jacfwd(rodrigues)(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(jac)))


def test_rodrigues_grad_matches_finite_differences() -> None:
    rng = np.random.default_rng(5)
    w = jnp.asarray(rng.normal(size=(3, 3)))
    f = lambda r: jnp.sum(rodrigues(r) * w)
    for r0 in [rng.normal(size=3), 1e-5 * rng.normal(size=3), np.array([0.0, 0.0, 3.0])]:
        r0 = jnp.asarray(r0, jnp.float64)
        g = jax.grad(f)(r0)
        eps = 1e-6
        fd = np.array(
            [(f(r0 + eps * e) - f(r0 - eps * e)) / (2 * eps) for e in jnp.eye(3, dtype=jnp.float64)]
        )
        np.testing.assert_allclose(g, fd, atol=1e-7)


def test_matrix_to_axis_angle_grad_finite() -> None:
    f = lambda r: jnp.sum(matrix_to_axis_angle(rodrigues(r)))
    for r0 in [jnp.zeros(3), jnp.array([0.3, -0.2, 0.1]), jnp.array([0.0, 0.0, np.pi - 1e-3])]:
        g = jax.grad(f)(r0.astype(jnp.float64))
        assert np.all(np.isfinite(np.asarray(g)))


def test_vmap_and_jit_agree() -> None:
    x = jax.random.normal(jax.random.PRNGKey(7), (8, 6), jnp.float64)
    np.testing.assert_allclose(jax.vmap(sixd_to_matrix)(x), sixd_to_matrix(x), atol=1e-14)
    r = sixd_to_matrix(x)
    np.testing.assert_allclose(
        jax.jit(matrix_to_axis_angle)(r), matrix_to_axis_angle(r), atol=1e-12
    )


def test_host_quaternion_helpers_equal_scipy_bit_for_bit() -> None:
    # the search's starting orientations and the archetype poses were made with
    # scipy.spatial.transform.Rotation; the numpy helpers that replace it must give the same
    # float64 values, including angles near 0 (Taylor branches), π (sign choice) and w = 0
    from scipy.spatial.transform import Rotation

    from jsmplx._fit import HYPOTHESES, _pi_about, make_hypotheses
    from jsmplx._rotations import (
        host_axis_angle,
        host_euler_zyx,
        host_quaternion,
        host_quaternion_product,
    )

    rng = np.random.default_rng(7)
    v = _random_axis_angle(rng, 4000, np.pi)
    v[:200] *= 1e-5
    v[200:210] = [np.pi, 0, 0]
    w = _random_axis_angle(rng, 4000, np.pi)
    np.testing.assert_array_equal(host_quaternion(v), Rotation.from_rotvec(v).as_quat())
    both = host_axis_angle(host_quaternion_product(host_quaternion(v), host_quaternion(w)))
    want = (Rotation.from_rotvec(v) * Rotation.from_rotvec(w)).as_rotvec()
    np.testing.assert_array_equal(both, want)
    e = rng.uniform(-180, 180, size=(4000, 3))
    e[:20] = 0.0
    e[20:40, 1] = 90.0
    want = Rotation.from_euler("ZYX", e[:, ::-1], degrees=True).as_rotvec()
    np.testing.assert_array_equal(host_euler_zyx(e), want)
    base = Rotation.from_rotvec(_pi_about(0))
    turn = lambda t: Rotation.from_rotvec([0.0, t, 0.0])  # noqa: E731
    tilt = lambda a: Rotation.from_rotvec([a, 0.0, 0.0])  # noqa: E731
    want = [(base * turn(t) * tilt(a)).as_rotvec() for _, t, a, _ in HYPOTHESES]

    class _Prior:  # make_hypotheses reads only the model's dtype and the prior's kind / dim
        kind, dim = "l2", 63  # a prior on the 63-D pose itself

    class _Problem:
        model = type("M", (), {"v_template": np.zeros(3)})()
        prior = _Prior()

    got = make_hypotheses(_Problem(), len(HYPOTHESES), np.float64)  # type: ignore[arg-type]
    np.testing.assert_array_equal(np.asarray(got.orient), np.stack(want))
