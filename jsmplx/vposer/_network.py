"""The VPoser variational auto-encoder of body poses (v1 2019 and v2 V02_05), in eval mode.

Parameters are a frozen pytree (:class:`VPoserParams`); :func:`encode` maps a 63-D axis-angle
body pose to the Gaussian ``q(z | pose)`` and :func:`decode` maps a latent to 21 joint rotations
through the 6D representation (REFERENCE §5). Batch norm uses its running statistics, dropout is
off. A train-mode forward pass (batch statistics, dropout) is here too, for ``_train``.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Float, PRNGKeyArray

from .._rotations import matrix_to_axis_angle, rodrigues, sixd_to_matrix

__all__ = [
    "Linear",
    "BatchNorm",
    "VPoserParams",
    "DecoderWeights",
    "decoder_weights",
    "encode",
    "decode",
    "init",
    "leaky_slope",
]

NUM_JOINTS = 21
BN_EPS = 1e-5
BN_MOMENTUM = 0.1
DROPOUT = 0.1


def _times_transpose(x: Array, w: Array) -> Array:
    # x Wᵀ as one contraction of W's second axis, with no transpose in the program (whose
    # reverse-mode transpose would be kept and copied at every evaluation)
    dt = jnp.result_type(x, w)
    return jax.lax.dot_general(x.astype(dt), w.astype(dt), (((x.ndim - 1,), (1,)), ((), ())))


class Linear(eqx.Module):
    """Affine layer ``y = x Wᵀ + b`` with torch's ``(out, in)`` weight layout."""

    weight: Float[Array, "out in"]
    bias: Float[Array, " out"]

    def __call__(self, x: Float[Array, "... in"]) -> Float[Array, "... out"]:
        return _times_transpose(x, self.weight) + self.bias


class BatchNorm(eqx.Module):
    """1-D batch norm; ``__call__`` is eval mode: ``(x − μ_run) / √(σ²_run + ε) · γ + β``."""

    weight: Float[Array, " n"]
    bias: Float[Array, " n"]
    running_mean: Float[Array, " n"]
    running_var: Float[Array, " n"]

    def __call__(self, x: Float[Array, "... n"]) -> Float[Array, "... n"]:
        inv = jax.lax.rsqrt(self.running_var + BN_EPS)
        return (x - self.running_mean) * (inv * self.weight) + self.bias

    def train_step(self, x: Float[Array, "b n"]) -> tuple[Float[Array, "b n"], BatchNorm]:
        """Train mode on a batch: normalise by the batch statistics (biased variance) and
        return the layer with running statistics updated as torch does (momentum 0.1,
        unbiased variance)."""
        b = x.shape[0]
        mean = jnp.mean(x, axis=0)
        var = jnp.mean(jnp.square(x - mean), axis=0)
        y = (x - mean) * jax.lax.rsqrt(var + BN_EPS) * self.weight + self.bias
        unbiased = var * (b / max(b - 1, 1))
        m = BN_MOMENTUM
        new = eqx.tree_at(
            lambda s: (s.running_mean, s.running_var),
            self,
            (
                (1 - m) * self.running_mean + m * jax.lax.stop_gradient(mean),
                (1 - m) * self.running_var + m * jax.lax.stop_gradient(unbiased),
            ),
        )
        return y, new


class VPoserParams(eqx.Module):
    """VPoser weights. ``version`` (static) is 1 (2019 snapshots) or 2 (V02_05).

    v1: BN(63) → fc1 → LeakyReLU(0.2) → BN(512) → Dropout → fc2 → LeakyReLU(0.2) → mu / logvar;
    decoder dec_fc1 → LeakyReLU(0.2) → Dropout → dec_fc2 → LeakyReLU(0.2) → dec_out(126).
    v2: BN(63) → fc1 → LeakyReLU(0.01) → BN(512) → Dropout → fc2 → fc3 (no activation between)
    → mu / logvar; decoder as v1 with slope 0.01. ``enc_fc3`` is ``None`` for v1.
    """

    enc_bn1: BatchNorm
    enc_fc1: Linear
    enc_bn2: BatchNorm
    enc_fc2: Linear
    enc_fc3: Linear | None
    enc_mu: Linear
    enc_logvar: Linear
    dec_fc1: Linear
    dec_fc2: Linear
    dec_out: Linear
    version: int = eqx.field(static=True, default=2)

    @property
    def latent_dim(self) -> int:
        return int(self.enc_mu.weight.shape[0])


def leaky_slope(version: int) -> float:
    """Negative slope of the LeakyReLUs: 0.2 in v1, torch's default 0.01 in v2."""
    return 0.2 if version == 1 else 0.01


def _leaky(x: Array, slope: float) -> Array:
    return jnp.where(x >= 0, x, slope * x)


def _softplus(x: Array) -> Array:
    # torch.nn.functional.softplus (beta 1, linear above threshold 20)
    return jnp.where(x > 20.0, x, jnp.logaddexp(x, 0.0))


@jax.jit
def encode(
    params: VPoserParams, pose: Float[Array, "*batch 63"]
) -> tuple[Float[Array, "*batch latent"], Float[Array, "*batch latent"]]:
    """Encoder of VPoser in eval mode: ``q(z | θ) = N(mean, std²)`` of a 63-D body pose.

    ``pose`` is the axis-angle body pose (joints 1–21, flattened); leading batch dimensions are
    allowed. ``std = softplus(logvar-layer output)`` as human_body_prior computes it (the layer
    is named logvar but its output is passed through softplus, not ``exp(½·)``). Jitted;
    ``params.version`` is static (part of the pytree structure).
    """
    s = leaky_slope(params.version)
    h = params.enc_bn1(pose)
    h = _leaky(params.enc_fc1(h), s)
    h = params.enc_bn2(h)
    h = params.enc_fc2(h)
    if params.version == 1:
        h = _leaky(h, s)
    else:
        h = params.enc_fc3(h)  # v2: second linear directly after the first
    return params.enc_mu(h), _softplus(params.enc_logvar(h))


class DecoderWeights(eqx.Module):
    """The decoder's three weight matrices transposed to ``(in, out)``, beside the ``(out,
    in)`` originals of :class:`VPoserParams` (:func:`decoder_weights`)."""

    fc1: Float[Array, "latent hidden"]
    fc2: Float[Array, "hidden hidden"]
    out: Float[Array, "hidden 126"]


def decoder_weights(params: VPoserParams) -> DecoderWeights:
    """The decoder weights in ``(in, out)`` layout, for :func:`decode` (``weights=``).

    With only torch's ``(out, in)`` layout, one of the two products of a layer's value and
    gradient (``x Wᵀ`` forward, ``g W`` backward) contracts the weight's minor axis. On
    XLA:CPU that product ran 1.3–10× slower than the other one for the few rows a fit
    evaluates (benchmarks/RESULTS.md, "VPoser decoder in two layouts"). With both layouts
    each product reads a matrix in the order it needs. The transposes are copied once,
    behind an optimisation barrier, so that XLA cannot fold them back into the products:
    call this outside the solver's loop, once per compiled fit. Traceable; differentiable
    (the transposes are a linear function of ``params``)."""
    ws = tuple(jnp.transpose(w.weight) for w in (params.dec_fc1, params.dec_fc2, params.dec_out))
    return DecoderWeights(*jax.lax.optimization_barrier(ws))


@jax.custom_jvp
def _affine(x: Array, weight: Array, weight_t: Array, bias: Array) -> Array:
    # x Wᵀ + b, computed as x · weight_t (weight_t = Wᵀ, the caller's contract)
    return x @ weight_t + bias


def _affine_jvp(primals: tuple, tangents: tuple) -> tuple[Array, Array]:
    # The tangent is written with W, not weight_t: reverse mode transposes it into g · W,
    # the product that reads W in its stored order. weight_t's tangent is left out (it stands
    # for Wᵀ, so W's tangent already carries the whole derivative).
    x, weight, weight_t, bias = primals
    dx, dw, _, db = tangents
    out = _affine.fun(x, weight, weight_t, bias)
    parts = []
    if not isinstance(dx, SymbolicZero):
        parts.append(_times_transpose(dx, weight))
    if not isinstance(dw, SymbolicZero):
        parts.append(_times_transpose(x, dw))
    if not isinstance(db, SymbolicZero):
        parts.append(jnp.broadcast_to(db, out.shape))
    tan = functools.reduce(jnp.add, parts) if parts else jnp.zeros_like(out)
    return out, tan


_affine.defjvp(_affine_jvp, symbolic_zeros=True)


def decode_sixd(
    params: VPoserParams,
    z: Float[Array, "*batch latent"],
    weights: DecoderWeights | None = None,
) -> Float[Array, "*batch 21 6"]:
    """Decoder MLP up to its 126 outputs, grouped as 6 consecutive numbers per joint
    (``weights``: :func:`decoder_weights` of ``params``, or ``None``)."""
    s = leaky_slope(params.version)
    w_t = (None,) * 3 if weights is None else (weights.fc1, weights.fc2, weights.out)

    def layer(lin: Linear, t: Array | None, x: Array) -> Array:
        return lin(x) if t is None else _affine(x, lin.weight, t, lin.bias)

    h = _leaky(layer(params.dec_fc1, w_t[0], z), s)
    h = _leaky(layer(params.dec_fc2, w_t[1], h), s)
    out = layer(params.dec_out, w_t[2], h)
    return out.reshape(*out.shape[:-1], NUM_JOINTS, 6)


@jax.jit
def decode(
    params: VPoserParams,
    z: Float[Array, "*batch latent"],
    weights: DecoderWeights | None = None,
) -> tuple[Float[Array, "*batch 21 3"], Float[Array, "*batch 21 3 3"]]:
    """Decoder of VPoser in eval mode: latent → (axis-angle (21, 3), rotations (21, 3, 3)).

    The 126 outputs are read per joint as a 3×2 matrix (row-major) and orthonormalised by
    Gram–Schmidt (6D representation, :func:`jsmplx._rotations.sixd_to_matrix`); axis-angle is
    recovered by the quaternion four-case method as torchgeometry does. Leading batch
    dimensions are allowed. Jitted; ``params.version`` is static. ``weights``: the
    :func:`decoder_weights` of ``params`` (the same function, value and derivatives, also
    with respect to ``params``; faster inside a solver's loop), or ``None``.
    """
    rot = sixd_to_matrix(decode_sixd(params, z, weights))
    return matrix_to_axis_angle(rot), rot


# ---------------------------------------------------------------------------------------------
# train mode


def _dropout(x: Array, key: PRNGKeyArray | None) -> Array:
    if key is None:
        return x
    keep = jax.random.bernoulli(key, 1.0 - DROPOUT, x.shape)
    return jnp.where(keep, x / (1.0 - DROPOUT), 0.0)


def encode_train(
    params: VPoserParams, pose: Float[Array, "b 63"], key: PRNGKeyArray
) -> tuple[tuple[Float[Array, "b latent"], Float[Array, "b latent"]], VPoserParams]:
    """Encoder in train mode (batch-norm batch statistics, dropout 0.1); also returns the
    parameters with updated batch-norm running statistics."""
    s = leaky_slope(params.version)
    h, bn1 = params.enc_bn1.train_step(pose)
    h = _leaky(params.enc_fc1(h), s)
    h, bn2 = params.enc_bn2.train_step(h)
    h = _dropout(h, key)
    h = params.enc_fc2(h)
    h = _leaky(h, s) if params.version == 1 else params.enc_fc3(h)
    new = eqx.tree_at(lambda p: (p.enc_bn1, p.enc_bn2), params, (bn1, bn2))
    return (params.enc_mu(h), _softplus(params.enc_logvar(h))), new


def decode_train(
    params: VPoserParams, z: Float[Array, "b latent"], key: PRNGKeyArray
) -> Float[Array, "b 21 3 3"]:
    """Decoder in train mode (dropout 0.1 after the first layer), rotation matrices out."""
    s = leaky_slope(params.version)
    h = _dropout(_leaky(params.dec_fc1(z), s), key)
    h = _leaky(params.dec_fc2(h), s)
    out = params.dec_out(h)
    return sixd_to_matrix(out.reshape(*out.shape[:-1], NUM_JOINTS, 6))


# ---------------------------------------------------------------------------------------------
# initialisation


def _linear_init(key: PRNGKeyArray, n_in: int, n_out: int, dtype: jnp.dtype) -> Linear:
    # torch.nn.Linear default: U(−1/√in, 1/√in) for weight and bias
    kw, kb = jax.random.split(key)
    bound = 1.0 / math.sqrt(n_in)
    w = jax.random.uniform(kw, (n_out, n_in), dtype, -bound, bound)
    b = jax.random.uniform(kb, (n_out,), dtype, -bound, bound)
    return Linear(w, b)


def _bn_init(n: int, dtype: jnp.dtype) -> BatchNorm:
    return BatchNorm(
        jnp.ones(n, dtype), jnp.zeros(n, dtype), jnp.zeros(n, dtype), jnp.ones(n, dtype)
    )


@functools.partial(jax.jit, static_argnames=("version", "latent_dim", "hidden", "dtype"))
def init(
    key: PRNGKeyArray,
    version: int = 2,
    *,
    latent_dim: int = 32,
    hidden: int = 512,
    dtype: jnp.dtype = jnp.float32,
) -> VPoserParams:
    """Random VPoser parameters as torch initialises them (uniform ±1/√fan_in, identity BN)."""
    if version not in (1, 2):
        raise ValueError(f"VPoser version must be 1 or 2, got {version}")
    n_in = NUM_JOINTS * 3
    k = jax.random.split(key, 8)
    return VPoserParams(
        enc_bn1=_bn_init(n_in, dtype),
        enc_fc1=_linear_init(k[0], n_in, hidden, dtype),
        enc_bn2=_bn_init(hidden, dtype),
        enc_fc2=_linear_init(k[1], hidden, hidden, dtype),
        enc_fc3=_linear_init(k[2], hidden, hidden, dtype) if version == 2 else None,
        enc_mu=_linear_init(k[3], hidden, latent_dim, dtype),
        enc_logvar=_linear_init(k[4], hidden, latent_dim, dtype),
        dec_fc1=_linear_init(k[5], latent_dim, hidden, dtype),
        dec_fc2=_linear_init(k[6], hidden, hidden, dtype),
        dec_out=_linear_init(k[7], hidden, NUM_JOINTS * 6, dtype),
        version=version,
    )


def pose_to_matrot(pose: Float[Array, "*batch 63"]) -> Float[Array, "*batch 21 3 3"]:
    """63-D axis-angle body pose → 21 rotation matrices (Rodrigues)."""
    return rodrigues(pose.reshape(*pose.shape[:-1], NUM_JOINTS, 3))
