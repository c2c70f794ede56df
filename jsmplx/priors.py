"""Prior terms of the SMPLify-X objective (REFERENCE §6), each a pure function of its inputs.

Weight conventions follow the reference: the L2 priors (VPoser latent, shape, expression, hand
PCA) and the GMM pose prior take their λ *squared*; the jaw prior weights each axis inside the
square, ``Σ (λ_k·jaw_k)²``; the angle (bending) prior is *linear* in its weight, which SMPLify-X
sets to ``3.17 · λ_body`` (:data:`ANGLE_PRIOR_SCALE`). All functions take unbatched inputs and
return a scalar; batch them with ``jax.vmap``.
"""

from __future__ import annotations

import os
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._safe_pickle import AttributeShim, UnsafePickleError, restricted_load

__all__ = [
    "ANGLE_PRIOR_SCALE",
    "ANGLE_PRIOR_INDICES",
    "ANGLE_PRIOR_SIGNS",
    "vposer_latent_prior",
    "l2_prior",
    "jaw_prior",
    "angle_prior",
    "GMMPrior",
    "UnsafeGMMError",
    "make_gmm",
    "make_random_gmm",
    "load_gmm",
    "gmm_prior",
]

ANGLE_PRIOR_SCALE = 3.17
"""SMPLify-X's bending-prior weight is ``ANGLE_PRIOR_SCALE · λ_body`` (linear)."""

ANGLE_PRIOR_INDICES = (52, 55, 9, 12)
"""Body-pose (63-D) entries: left-elbow y, right-elbow y, left-knee x, right-knee x."""

ANGLE_PRIOR_SIGNS = (1.0, -1.0, -1.0, -1.0)
"""Sign ``s`` of each entry: ``exp(s·θ)`` grows when the joint bends the unnatural way."""


def vposer_latent_prior(z: Float[Array, " latent"], weight: float | Array) -> Float[Array, ""]:
    """VPoser latent prior ``λ_body² ‖z‖²`` (SMPLify-X Eq. (1), pose-prior term).

    ``weight`` is λ_body (404, 404, 57.4, 4.78, 4.78 over the five stages); it enters squared.
    """
    return jnp.square(weight) * jnp.sum(jnp.square(z))


def l2_prior(x: Float[Array, ...], weight: float | Array) -> Float[Array, ""]:
    """Plain L2 prior ``λ² ‖x‖²`` used for shape β, expression ψ and hand-PCA coefficients.

    ``weight`` is the stage's λ_shape / λ_expr / λ_hand; it enters squared.
    """
    return jnp.square(weight) * jnp.sum(jnp.square(x))


def jaw_prior(jaw: Float[Array, " 3"], weights: Float[Array, " 3"]) -> Float[Array, ""]:
    """Jaw prior ``Σ_k (λ_jaw,k · jaw_k)²`` with one weight per axis (x, y, z).

    SMPLify-X uses e.g. (4040, 40400, 40400) in the first stages: opening (x) is cheap, sideways
    motion is expensive.
    """
    return jnp.sum(jnp.square(jnp.asarray(weights) * jaw))


def angle_prior(body_pose: Float[Array, " 63"], weight: float | Array) -> Float[Array, ""]:
    """Bending (angle) prior ``λ_angle Σ_i exp(s_i θ_i)²`` on elbows and knees.

    ``θ`` = body-pose entries 52, 55, 9, 12 (left-elbow y, right-elbow y, left-knee x,
    right-knee x) with signs +1, −1, −1, −1: natural flexion (left elbow −y, right elbow +y,
    knees +x) makes ``s·θ`` negative and the term small; hyper-extension grows it exponentially.
    ``weight`` is linear; SMPLify-X passes ``3.17 · λ_body``.
    """
    theta = body_pose[jnp.asarray(ANGLE_PRIOR_INDICES)]
    signs = jnp.asarray(ANGLE_PRIOR_SIGNS, dtype=theta.dtype)
    return weight * jnp.sum(jnp.square(jnp.exp(signs * theta)))


# ---------------------------------------------------------------------------------------------
# Gaussian-mixture pose prior (SMPLify)


class GMMPrior(eqx.Module):
    """Max-mixture pose prior: per component the mean, precision ``Σ⁻¹`` and the constant
    ``c_k = −log(w_k / ((2π)^(D/2) √det Σ_k / √min_j det Σ_j))``, so the negative
    log-likelihood of component k is ``½ (θ−μ_k)ᵀ Σ_k⁻¹ (θ−μ_k) + c_k``."""

    means: Float[Array, "K D"]
    precisions: Float[Array, "K D D"]
    constants: Float[Array, " K"]


def make_gmm(
    means: np.ndarray, covars: np.ndarray, weights: np.ndarray, dim: int | None = 63
) -> GMMPrior:
    """Build a :class:`GMMPrior` from mixture parameters, marginalised to the first ``dim``
    coordinates (mean entries and the top-left covariance block — the Gaussian marginal).

    ``dim=63`` turns SMPL's 69-D ``gmm_08.pkl`` into a prior on the SMPL-X body pose;
    ``dim=None`` keeps the full dimension. The normalising constant uses the dimension
    evaluated, ``(2π)^(D/2)``: for the full 69-D file this is REFERENCE §6 verbatim; for the
    63-D marginal it is the marginal's own normaliser (a constant 3·log 2π below the 69-D
    one, which changes neither the chosen component nor any gradient). Computed in float64
    numpy, stored as float32.
    """
    means = np.asarray(means, np.float64)
    covars = np.asarray(covars, np.float64)
    weights = np.asarray(weights, np.float64).reshape(-1)
    k, d_full = means.shape
    if covars.shape != (k, d_full, d_full) or weights.shape != (k,):
        raise ValueError(
            f"GMM shapes disagree: means {means.shape}, covars {covars.shape}, "
            f"weights {weights.shape}"
        )
    d = d_full if dim is None else int(dim)
    if d > d_full:
        raise ValueError(f"cannot marginalise a {d_full}-D GMM to {d} dimensions")
    mu = means[:, :d]
    cov = covars[:, :d, :d]
    prec = np.linalg.inv(cov)
    _, logdet = np.linalg.slogdet(cov)
    half_logdet = 0.5 * logdet  # log √det Σ_k
    # c_k = −log w_k + (D/2) log 2π + log √det Σ_k − log √min det
    const = -np.log(weights) + 0.5 * d * np.log(2 * np.pi) + half_logdet - half_logdet.min()
    return GMMPrior(
        jnp.asarray(mu, jnp.float32),
        jnp.asarray(prec, jnp.float32),
        jnp.asarray(const, jnp.float32),
    )


def make_random_gmm(
    num_components: int = 8, dim: int = 69, seed: int = 0, marginal: int | None = 63
) -> tuple[GMMPrior, dict[str, np.ndarray]]:
    """A random well-conditioned GMM in the ``gmm_08.pkl`` layout, for tests; returns the prior
    and the raw ``{'means', 'covars', 'weights'}`` dict."""
    rng = np.random.default_rng(seed)
    means = rng.normal(scale=0.3, size=(num_components, dim))
    a = rng.normal(scale=0.2, size=(num_components, dim, dim))
    covars = a @ np.swapaxes(a, -1, -2) / dim + 0.05 * np.eye(dim)
    weights = rng.random(num_components) + 0.1
    weights /= weights.sum()
    raw = {"means": means, "covars": covars, "weights": weights}
    return make_gmm(means, covars, weights, marginal), raw


def gmm_prior(
    gmm: GMMPrior, body_pose: Float[Array, " D"], weight: float | Array
) -> Float[Array, ""]:
    """Max-mixture GMM pose prior ``λ² min_k [½ (θ−μ_k)ᵀ Σ_k⁻¹ (θ−μ_k) + c_k]`` (SMPLify, Bogo
    et al. 2016, Eq. 4, REFERENCE §6). ``weight`` is λ_body and enters squared."""
    diff = body_pose[None, :] - gmm.means
    quad = jnp.einsum("ki,kij,kj->k", diff, gmm.precisions, diff)
    return jnp.square(weight) * jnp.min(0.5 * quad + gmm.constants)


class UnsafeGMMError(UnsafePickleError):
    """The GMM pickle names a global outside numpy arrays and the sklearn mixture classes."""


def _sklearn_mixture(module: str, name: str) -> Any:
    """Old sklearn mixture objects become inert attribute holders (sklearn is never imported)."""
    if module.startswith("sklearn.mixture") and name in ("GMM", "GaussianMixture"):
        return AttributeShim
    return None


def load_gmm(path: str | os.PathLike[str], dim: int | None = 63) -> GMMPrior:
    """Load SMPLify's ``gmm_08.pkl`` (a dict ``means``/``covars``/``weights``, or an old sklearn
    GMM object with ``means_``/``covars_``/``weights_`` or ``covariances_``) through a
    restricted unpickler, marginalised to ``dim`` coordinates (:func:`make_gmm`)."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        obj = restricted_load(
            f.read(), os.path.basename(path), resolve=_sklearn_mixture, error=UnsafeGMMError
        )
    attrs = obj if isinstance(obj, dict) else getattr(obj, "__dict__", {})

    def pick(*names: str) -> np.ndarray:
        for n in names:
            if n in attrs:
                return np.asarray(attrs[n])
        raise ValueError(f"{os.path.basename(path)}: GMM without any of {names}")

    means = pick("means", "means_")
    covars = pick("covars", "covars_", "covariances_")
    weights = pick("weights", "weights_")
    return make_gmm(means, covars, weights, dim)
