"""Training VPoser on AMASS-style pose files (SMPLify-X supplementary §8).

The objective of the seed trainer (human_body_prior v1): ``c1·KL(q(z|θ) ‖ N(0, I))`` +
``c2·‖R(θ) − R̂‖²`` (reconstruction on rotation matrices) + ``c3·‖R̂R̂ᵀ − I‖²`` (orthogonality)
+ ``c4·|det R̂ − 1|`` + ``c5·½‖w‖²`` (weight L2, torch's Adam ``weight_decay``), with
c1..c5 = 0.005, 0.995, 1, 1, 0.0005; Adam at 5e-4, 1e-4, 5e-5 for a configurable number of
epochs each; 5 % of the frames held out for validation and the best-validation snapshot kept.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
import os
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ._network import (
    VPoserParams,
    decode_sixd,
    decode_train,
    encode,
    encode_train,
    init,
    pose_to_matrot,
)

__all__ = ["TrainConfig", "TrainResult", "vposer_losses", "evaluate", "train", "load_amass_poses"]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters; defaults are those of the SMPLify-X supplementary §8 (REFERENCE §5)."""

    version: int = 2
    latent_dim: int = 32
    hidden: int = 512
    batch_size: int = 512
    learning_rates: tuple[float, ...] = (5e-4, 1e-4, 5e-5)
    epochs_per_lr: int = 60
    c1: float = 0.005  # KL
    c2: float | None = None  # reconstruction; None → 1 − c1
    c3: float = 1.0  # orthogonality of decoded rotations
    c4: float = 1.0  # det R = 1
    c5: float = 0.0005  # weight L2
    val_fraction: float = 0.05
    adam_b1: float = 0.9
    seed: int = 0

    @property
    def rec_weight(self) -> float:
        return 1.0 - self.c1 if self.c2 is None else self.c2

    @property
    def num_epochs(self) -> int:
        return self.epochs_per_lr * len(self.learning_rates)


class TrainResult(NamedTuple):
    """Best-validation parameters, their validation loss and epoch, and per-epoch history."""

    params: VPoserParams
    best_val_loss: float
    best_epoch: int
    history: list[dict[str, float]]


def _is_trainable(path: tuple[Any, ...]) -> bool:
    name = getattr(path[-1], "name", "")
    return name not in ("running_mean", "running_var")


def _weight_sq(params: VPoserParams) -> Array:
    leaves = jax.tree_util.tree_leaves_with_path(params)
    return sum(jnp.sum(jnp.square(x)) for p, x in leaves if _is_trainable(p))


def _det3(r: Float[Array, "... 3 3"]) -> Float[Array, ...]:
    """Determinant of 3×3 matrices by the rule of Sarrus (cheaper to compile than LU)."""
    return jnp.sum(r[..., 0, :] * jnp.cross(r[..., 1, :], r[..., 2, :]), axis=-1)


def _kl_std_normal(mean: Array, std: Array) -> Array:
    """``KL(N(μ, σ²) ‖ N(0, 1))`` per latent dimension."""
    return 0.5 * (jnp.square(std) + jnp.square(mean) - 1.0) - jnp.log(std)


def _loss_terms(
    target: Float[Array, "b 21 3 3"],
    rec: Float[Array, "b 21 3 3"],
    mean: Array,
    std: Array,
    params: VPoserParams,
    config: TrainConfig,
) -> dict[str, Array]:
    eye = jnp.eye(3, dtype=rec.dtype)
    rrt = rec @ jnp.swapaxes(rec, -1, -2)
    terms = {
        "kl": config.c1 * jnp.mean(jnp.sum(_kl_std_normal(mean, std), axis=-1)),
        "rec": config.rec_weight * jnp.mean(jnp.sum(jnp.square(target - rec), axis=(-3, -2, -1))),
        "ortho": config.c3 * jnp.mean(jnp.sum(jnp.square(rrt - eye), axis=(-3, -2, -1))),
        "det": config.c4 * jnp.mean(jnp.sum(jnp.abs(_det3(rec) - 1.0), axis=-1)),
        "l2": config.c5 * 0.5 * _weight_sq(params),
    }
    terms["total"] = sum(terms.values())
    return terms


def vposer_losses(
    params: VPoserParams, pose: Float[Array, "b 63"], key: PRNGKeyArray, config: TrainConfig
) -> tuple[Array, tuple[dict[str, Array], VPoserParams]]:
    """Training objective on a batch in train mode (supplementary §8).

    Encode (batch-norm batch statistics, dropout), sample ``z = μ + σ·ε`` (reparameterisation),
    decode to rotation matrices, and sum the five terms of the module docstring. Returns the
    total, the terms, and the parameters with updated batch-norm running statistics.
    """
    k_enc, k_eps, k_dec = jax.random.split(key, 3)
    (mean, std), updated = encode_train(params, pose, k_enc)
    z = mean + std * jax.random.normal(k_eps, mean.shape, mean.dtype)
    rec = decode_train(params, z, k_dec)
    terms = _loss_terms(pose_to_matrot(pose), rec, mean, std, params, config)
    return terms["total"], (terms, updated)


@eqx.filter_jit
def _eval_terms(
    params: VPoserParams, pose: Float[Array, "b 63"], key: PRNGKeyArray, config: TrainConfig
) -> dict[str, Array]:
    """The objective in eval mode (running statistics, no dropout), one latent sample."""
    from .._rotations import sixd_to_matrix

    mean, std = encode(params, pose)
    z = mean + std * jax.random.normal(key, mean.shape, mean.dtype)
    rec = sixd_to_matrix(decode_sixd(params, z))
    return _loss_terms(pose_to_matrot(pose), rec, mean, std, params, config)


def evaluate(
    params: VPoserParams,
    poses: np.ndarray,
    config: TrainConfig,
    *,
    key: PRNGKeyArray | None = None,
    batch_size: int = 4096,
) -> dict[str, float]:
    """Mean eval-mode loss terms over ``poses`` (N, 63), with a fixed latent-noise key."""
    key = jax.random.PRNGKey(1234) if key is None else key
    sums: dict[str, float] = {}
    n = len(poses)
    for i, start in enumerate(range(0, n, batch_size)):
        chunk = jnp.asarray(poses[start : start + batch_size], dtype=params.enc_mu.weight.dtype)
        terms = _eval_terms(params, chunk, jax.random.fold_in(key, i), config)
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(chunk)
    return {k: v / max(n, 1) for k, v in sums.items()}


def _copy_running(dst: VPoserParams, src: VPoserParams) -> VPoserParams:
    def get(p: VPoserParams) -> tuple[Array, ...]:
        return (
            p.enc_bn1.running_mean,
            p.enc_bn1.running_var,
            p.enc_bn2.running_mean,
            p.enc_bn2.running_var,
        )

    return eqx.tree_at(get, dst, get(src))


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="vposer train", unit="epoch")


def train(
    poses: Float[np.ndarray, "n 63"],
    config: TrainConfig = TrainConfig(),
    *,
    out: str | os.PathLike[str] | None = None,
    init_params: VPoserParams | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train VPoser on axis-angle body poses ``(N, 63)`` (supplementary §8).

    A random ``config.val_fraction`` of the frames is held out for validation (at least one
    batch's worth is kept for training); every epoch is followed by an eval-mode validation
    pass, and the parameters with the lowest validation total are kept (and written to ``out``
    as our ``.npz`` each time they improve). The learning rate steps through
    ``config.learning_rates``, ``config.epochs_per_lr`` epochs each. Runs eagerly (one jitted
    step per batch); shapes are static per run.
    """
    from ._io import save

    poses = np.asarray(poses, dtype=np.float32).reshape(-1, 63)
    rng = np.random.default_rng(config.seed)
    perm = rng.permutation(len(poses))
    n_val = max(1, int(round(config.val_fraction * len(poses))))
    val, tr = poses[perm[:n_val]], poses[perm[n_val:]]
    bs = min(config.batch_size, len(tr))
    steps = len(tr) // bs
    if steps < 1:
        raise ValueError("not enough training frames for one batch")

    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    params = (
        init_params
        if init_params is not None
        else init(k_init, config.version, latent_dim=config.latent_dim, hidden=config.hidden)
    )
    boundaries = {
        steps * config.epochs_per_lr * (i + 1): config.learning_rates[i + 1]
        / config.learning_rates[i]
        for i in range(len(config.learning_rates) - 1)
    }
    import optax  # here: training only (0.15 s of every start-up otherwise)

    schedule = optax.piecewise_constant_schedule(config.learning_rates[0], boundaries)
    opt = optax.adam(schedule, b1=config.adam_b1)
    opt_state = opt.init(eqx.filter(params, eqx.is_inexact_array))

    @eqx.filter_jit
    def step(p: VPoserParams, s: Any, x: Array, k: PRNGKeyArray) -> tuple[Any, ...]:
        (_, (terms, updated)), grads = jax.value_and_grad(vposer_losses, has_aux=True)(
            p, x, k, config
        )
        updates, s = opt.update(grads, s, p)
        p = _copy_running(optax.apply_updates(p, updates), updated)
        return p, s, terms

    history: list[dict[str, float]] = []
    best = (math.inf, -1, params)
    bar = _progress(config.num_epochs, progress)
    t0 = time.perf_counter()
    for epoch in range(config.num_epochs):
        order = rng.permutation(len(tr))[: steps * bs].reshape(steps, bs)
        sums: dict[str, float] = {}
        for b in range(steps):
            key, k = jax.random.split(key)
            params, opt_state, terms = step(params, opt_state, jnp.asarray(tr[order[b]]), k)
            for name, v in terms.items():
                sums[name] = sums.get(name, 0.0) + float(v)
        train_terms = {f"train_{k}": v / steps for k, v in sums.items()}
        val_terms = {f"val_{k}": v for k, v in evaluate(params, val, config).items()}
        rec = {"epoch": float(epoch), "lr": float(schedule((epoch + 1) * steps - 1))}
        rec.update(train_terms)
        rec.update(val_terms)
        rec["time_s"] = time.perf_counter() - t0
        history.append(rec)
        if rec["val_total"] < best[0]:
            best = (rec["val_total"], epoch, params)
            if out is not None:
                save(out, params, epoch=epoch, val_loss=rec["val_total"])
        msg = f"epoch {epoch}: train {rec['train_total']:.4f} val {rec['val_total']:.4f}"
        if bar is not None:
            bar.set_postfix(train=f"{rec['train_total']:.4f}", val=f"{rec['val_total']:.4f}")
            bar.update(1)
        if log is not None:
            log(msg)
    if bar is not None:
        bar.close()
    return TrainResult(best[2], float(best[0]), int(best[1]), history)


def load_amass_poses(
    data_dir: str | os.PathLike[str],
    *,
    holdout: Sequence[str] = (),
    frame_stride: int = 1,
) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Body poses (columns 3:66 of ``poses``, joints 1–21) of every ``*.npz`` under ``data_dir``.

    Files whose path relative to ``data_dir`` matches one of the ``holdout`` glob patterns
    (``fnmatch``, ``*`` crosses folders; e.g. ``"CMU/*"``, ``"*/subject_07/*"``) go to the
    held-out set instead of training. Files without a ``poses`` array (AMASS ``shape.npz``) are
    skipped. Returns ``(train, heldout, train_files, heldout_files)``.
    """
    root = pathlib.Path(data_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"training data folder {root} does not exist")
    train_parts: list[np.ndarray] = []
    held_parts: list[np.ndarray] = []
    train_files: list[str] = []
    held_files: list[str] = []
    for f in sorted(root.rglob("*.npz")):
        rel = f.relative_to(root).as_posix()
        with np.load(f, allow_pickle=False) as d:
            if "poses" not in d:
                continue
            p = np.asarray(d["poses"], dtype=np.float32)
        if p.ndim != 2 or p.shape[1] < 66:
            raise ValueError(f"{rel}: 'poses' must be (frames, ≥66), got {p.shape}")
        body = p[::frame_stride, 3:66]
        if any(fnmatch.fnmatch(rel, pat) for pat in holdout):
            held_parts.append(body)
            held_files.append(rel)
        else:
            train_parts.append(body)
            train_files.append(rel)
    if not train_parts:
        raise FileNotFoundError(f"no training .npz with a 'poses' array under {root}")
    empty = np.zeros((0, 63), np.float32)
    return (
        np.concatenate(train_parts),
        np.concatenate(held_parts) if held_parts else empty,
        train_files,
        held_files,
    )
