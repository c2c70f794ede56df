"""Training the gender classifier as in the SMPLify-X supplementary §9.2.

Objective: the mean cross-entropy of the two-way softmax plus ``½·λ‖w‖²`` over the trained
weights (batch-norm running statistics excluded). Adam. Schedule: the head alone for
``epochs_per_lr`` (2) epochs at each of 1e-3, 1e-4, 1e-5, 1e-6 with the backbone frozen (eval
mode, so its pooled features are computed once), then the whole network (train-mode batch
norm) for 2 epochs at each of 5e-5, 1e-5, 1e-6, 1e-7. §9.2 starts from ImageNet weights; a
network without them (the shipped demo, trained on rendered bodies only) may first train the
whole network from scratch for ``scratch_epochs`` at ``scratch_lr`` (cosine-decayed over the
stage's epochs) — an addition to §9.2, off by default. That stage may also regress auxiliary
targets per crop (``aux_targets``, e.g. measurements of the body in the crop) through a
throw-away linear head, weighted by ``aux_weight``, and, given keypoints in the crops
(``aux_keypoints``), one heatmap per keypoint predicted from the maps of the residual stages
``heatmap_stages`` by throw-away 1×1 convolutions: the cross-entropy between the spatial
softmax of each map and a Gaussian of ``heatmap_sigma`` cells around the keypoint, weighted by
``heatmap_weight`` (the dense keypoint supervision of the heatmap pose estimators, e.g. Newell
et al. 2016, Xiao et al. 2018). Both are denser supervision than the one label bit, standing in
for what ImageNet pre-training gives the §9.2 backbone. A fraction of the crops
is held out; the snapshot with the best held-out loss is kept.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..vposer._network import Linear
from ._network import (
    CLASSES,
    INPUT_SIZE,
    ResNetParams,
    _backbone_stages,
    features,
    init,
    init_head,
    logits,
    logits_train,
)
from ._network import preprocess as _preprocess

__all__ = ["TrainConfig", "TrainResult", "train", "classifier_loss", "load_crop_folder",
           "evaluate", "heatmap_loss", "mirror_keypoints"]  # fmt: skip

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters; the defaults are those of §9.2 (``width`` 64 = ResNet-18)."""

    width: int = 64
    head_lrs: tuple[float, ...] = (1e-3, 1e-4, 1e-5, 1e-6)
    full_lrs: tuple[float, ...] = (5e-5, 1e-5, 1e-6, 1e-7)
    epochs_per_lr: int = 2
    scratch_lr: float = 1e-3
    scratch_epochs: int = 0
    aux_weight: float = 1.0  # weight of the auxiliary regression in the scratch stage
    heatmap_weight: float = 1.0  # weight of the keypoint heatmaps in the scratch stage
    heatmap_stages: tuple[int, ...] = (1, 2)  # residual stages (0..3: strides 4..32) supervised
    heatmap_sigma: float = 1.0  # Gaussian of the heatmap targets, in cells of the stage's map
    batch_size: int = 32
    weight_decay: float = 1e-4  # λ of the L2 term
    val_fraction: float = 0.1
    flip: bool = True  # random horizontal flips of training crops
    seed: int = 0


class TrainResult(NamedTuple):
    """Best-validation parameters, their validation loss / accuracy, per-epoch history, and
    the parameters after the last epoch."""

    params: ResNetParams
    best_val_loss: float
    best_val_accuracy: float
    history: list[dict[str, Any]]
    last_params: ResNetParams


def _l2(tree: Any) -> Array:
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    total = jnp.zeros(())
    for path, x in leaves:
        name = getattr(path[-1], "name", "")
        if name not in ("running_mean", "running_var") and jnp.issubdtype(x.dtype, jnp.floating):
            total = total + jnp.sum(jnp.square(x))
    return total


def _ce(z: Float[Array, "b 2"], labels: Int[Array, " b"]) -> Array:
    import optax  # here, not at import: training only

    return jnp.mean(optax.softmax_cross_entropy_with_integer_labels(z, labels))


def classifier_loss(
    params: ResNetParams,
    images: Float[Array, "b h w 3"],
    labels: Int[Array, " b"],
    weight_decay: float,
) -> tuple[Array, ResNetParams]:
    """§9.2 objective on a batch in train mode: cross-entropy + ``½λ‖w‖²``; also returns the
    parameters with updated batch-norm running statistics."""
    z, updated = logits_train(params, images)
    return _ce(z, labels) + 0.5 * weight_decay * _l2(params), updated


def _keep_running(dst: ResNetParams, src: ResNetParams) -> ResNetParams:
    """``dst`` with every batch norm's running statistics taken from ``src``."""

    def is_bn(x: Any) -> bool:
        return hasattr(x, "running_mean")

    def pick(d: Any, s: Any) -> Any:
        if is_bn(d):
            return type(d)(d.weight, d.bias, s.running_mean, s.running_var)
        return d

    return jax.tree_util.tree_map(pick, dst, src, is_leaf=lambda x: is_bn(x) or x is None)


@eqx.filter_jit
def _eval_batch(params: ResNetParams, x: Array, y: Array) -> tuple[Array, Array, Array]:
    z = logits(params, x)
    return _ce(z, y) * x.shape[0], jnp.sum(jnp.argmax(z, -1) == y), jax.nn.softmax(z, -1)


def evaluate(
    params: ResNetParams, images: np.ndarray, labels: np.ndarray, batch_size: int = 64
) -> dict[str, Any]:
    """Eval-mode mean cross-entropy, accuracy and class probabilities ``(N, 2)`` of uint8 crops."""
    loss, correct, probs = 0.0, 0, []
    for s in range(0, len(images), batch_size):
        x = _preprocess(images[s : s + batch_size])
        y = jnp.asarray(labels[s : s + batch_size], jnp.int32)
        a, b, p = _eval_batch(params, x, y)
        loss += float(a)
        correct += int(b)
        probs.append(np.asarray(p))
    n = max(len(images), 1)
    return {
        "loss": loss / n,
        "accuracy": correct / n,
        "probs": np.concatenate(probs) if probs else np.zeros((0, 2)),
    }


def _batches(rng: np.random.Generator, n: int, bs: int) -> np.ndarray:
    if n < bs:
        return rng.permutation(n)[None]
    steps = n // bs
    return rng.permutation(n)[: steps * bs].reshape(steps, bs)


@functools.cache
def _adam() -> Any:
    """Adam's moment scaling (optax, imported on first use: training only)."""
    import optax

    return optax.scale_by_adam()


@eqx.filter_jit
def _full_step(
    p: ResNetParams, s: Any, x: Array, y: Array, lr: Array, wd: Array
) -> tuple[ResNetParams, Any, Array]:
    """One Adam step of the whole network (train-mode batch norm); ``lr``, ``wd`` are traced,
    so every stage and run with the same shapes shares one compiled program."""
    (loss, upd), g = eqx.filter_value_and_grad(classifier_loss, has_aux=True)(p, x, y, wd)
    u, s = _adam().update(g, s, eqx.filter(p, eqx.is_inexact_array))
    u = jax.tree_util.tree_map(lambda a: -lr * a, u)
    return _keep_running(eqx.apply_updates(p, u), upd), s, loss


@eqx.filter_jit
def _head_step(
    fc: Linear, s: Any, f: Array, y: Array, lr: Array, wd: Array
) -> tuple[Linear, Any, Array]:
    """One Adam step of the linear head on fixed backbone features."""

    def loss_fn(h: Linear) -> Array:
        return _ce(h(f), y) + 0.5 * wd * (jnp.sum(h.weight**2) + jnp.sum(h.bias**2))

    loss, g = jax.value_and_grad(loss_fn)(fc)
    u, s = _adam().update(g, s, fc)
    return eqx.apply_updates(fc, jax.tree_util.tree_map(lambda a: -lr * a, u)), s, loss


def heatmap_loss(
    maps: Float[Array, "b h w k"],
    keypoints: Float[Array, "b k 3"],
    stride: float,
    sigma: float = 1.0,
) -> Array:
    """Mean keypoint-heatmap cross-entropy of a batch: for every keypoint ``(x, y, visible)``
    (input pixels) with ``visible > 0`` inside the ``h·stride × w·stride`` input, the
    cross-entropy between the spatial softmax of its map and a normalised Gaussian of
    ``sigma`` cells centred on it (cell ``(i, j)`` at input pixel ``((j + ½)·stride,
    (i + ½)·stride)``); 0 when no keypoint is visible."""
    b, h, w, k = maps.shape
    x, y, vis = keypoints[..., 0], keypoints[..., 1], keypoints[..., 2]
    ok = (vis > 0) & (x >= 0) & (y >= 0) & (x < w * stride) & (y < h * stride)
    s = sigma * stride
    gx = jnp.exp(-0.5 * jnp.square(((jnp.arange(w) + 0.5) * stride - x[..., None]) / s))
    gy = jnp.exp(-0.5 * jnp.square(((jnp.arange(h) + 0.5) * stride - y[..., None]) / s))
    t = (gy[..., :, None] * gx[..., None, :]).reshape(b, k, h * w)
    t = t / jnp.maximum(jnp.sum(t, -1, keepdims=True), 1e-12)
    logp = jax.nn.log_softmax(jnp.moveaxis(maps, -1, 1).reshape(b, k, h * w), axis=-1)
    ce = -jnp.sum(t * logp, -1)
    return jnp.sum(jnp.where(ok, ce, 0.0)) / jnp.maximum(jnp.sum(ok), 1)


def mirror_keypoints(keypoints: np.ndarray, width: int, mirror: np.ndarray) -> np.ndarray:
    """Keypoints ``(..., J, 3)`` (pixel coordinates, pixel ``i`` spanning ``[i, i + 1)``) of
    an image ``width`` pixels wide, as they are on its horizontal mirror image: ``x → width −
    x``, and keypoint ``j`` becomes ``mirror[j]`` (left and right swap)."""
    m = np.array(np.asarray(keypoints)[..., np.asarray(mirror), :], dtype=np.float32)
    m[..., 0] = width - m[..., 0]
    return m


def _aux_loss(
    model: tuple[Any, ...],
    images: Array,
    labels: Array,
    targets: Array,
    weight_decay: Array,
    aux_weight: Array,
    keypoints: Array | None = None,
    heatmap_weight: Array | float = 0.0,
    heatmap_stages: tuple[int, ...] = (),
    heatmap_sigma: float = 1.0,
) -> tuple[Array, ResNetParams]:
    """Scratch-stage objective: the §9.2 loss plus ``aux_weight`` × the mean squared error of
    the auxiliary head over the finite entries of ``targets``, plus ``heatmap_weight`` × the
    mean :func:`heatmap_loss` over ``heatmap_stages`` (``model = (params, head, heatmap
    heads)``, one 1×1 convolution per stage, with ``keypoints``)."""
    params, head = model[0], model[1]
    pooled, maps, updated = _backbone_stages(params, images, train=True)
    ok = jnp.isfinite(targets)
    err = jnp.where(ok, head(pooled) - jnp.where(ok, targets, 0.0), 0.0)
    mse = jnp.sum(err**2) / jnp.maximum(jnp.sum(ok), 1)
    ce = _ce(params.fc(pooled), labels)
    total = ce + aux_weight * mse + 0.5 * weight_decay * _l2(params)
    if keypoints is not None and heatmap_stages:
        hm = [
            heatmap_loss(model[2][i](maps[st]), keypoints, images.shape[1] / maps[st].shape[1],
                         heatmap_sigma)
            for i, st in enumerate(heatmap_stages)
        ]  # fmt: skip
        total = total + heatmap_weight * sum(hm) / len(hm)
    return total, updated


@eqx.filter_jit
def _aux_step(
    m: tuple[Any, ...],
    s: Any,
    x: Array,
    y: Array,
    t: Array,
    kp: Array | None,
    lr: Array,
    wd: Array,
    aw: Array,
    hw: Array,
    stages: tuple[int, ...],
    sigma: float,
) -> tuple[tuple[Any, ...], Any, Array]:
    """One Adam step of the whole network and the auxiliary heads (train-mode batch norm)."""
    (loss, upd), g = eqx.filter_value_and_grad(_aux_loss, has_aux=True)(
        m, x, y, t, wd, aw, kp, hw, stages, sigma
    )
    u, s = _adam().update(g, s, eqx.filter(m, eqx.is_inexact_array))
    u = jax.tree_util.tree_map(lambda a: -lr * a, u)
    new = eqx.apply_updates(m, u)
    return (_keep_running(new[0], upd), *new[1:]), s, loss


_features = eqx.filter_jit(features)


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="gender train", unit="epoch")


def train(
    images: np.ndarray,
    labels: np.ndarray,
    config: TrainConfig = TrainConfig(),
    *,
    init_params: ResNetParams | None = None,
    aux_targets: np.ndarray | None = None,
    aux_keypoints: np.ndarray | None = None,
    keypoint_mirror: Any = None,
    out: str | os.PathLike[str] | None = None,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train the classifier on uint8 crops ``(N, 224, 224, 3)`` with labels ``(N,)`` (0 male,
    1 female), following the §9.2 schedule of the module docstring.

    ``init_params`` (e.g. :func:`jsmplx.gender.load_imagenet`) start the training; otherwise a
    random ResNet-18 of ``config.width``. ``aux_targets`` ``(N, K)`` (NaN where unknown) are
    regressed in the scratch stage only; with ``config.flip`` they must not change under a
    horizontal flip of the crop. ``aux_keypoints`` ``(N, J, 3)`` (crop pixels ``x, y`` and a
    visibility, 0 where unknown) are the heatmap targets of the scratch stage; under a flip, x
    becomes ``width − x`` and keypoint ``j`` takes the place of ``keypoint_mirror[j]`` (required
    with ``config.flip``). Each epoch ends with an eval-mode pass over the held-out
    crops; the best snapshot is returned (and saved to ``out`` as it improves). Runs eagerly, one
    jitted step per batch.
    """
    from ._io import save

    images = np.asarray(images, np.uint8)
    labels = np.asarray(labels, np.int64)
    if images.ndim != 4 or images.shape[-1] != 3 or len(images) != len(labels):
        raise ValueError(f"expected crops (N, H, W, 3) and N labels, got {images.shape}, "
                         f"{labels.shape}")  # fmt: skip
    rng = np.random.default_rng(config.seed)
    perm = rng.permutation(len(images))
    n_val = max(1, int(round(config.val_fraction * len(images))))
    val_i, tr_i = perm[:n_val], perm[n_val:]
    if len(tr_i) < 2:
        raise ValueError("not enough crops to train (need at least 3)")
    x_val, y_val = images[val_i], labels[val_i]
    if aux_targets is not None:
        aux_targets = np.asarray(aux_targets, np.float32).reshape(len(images), -1)
    if aux_keypoints is not None:
        aux_keypoints = np.asarray(aux_keypoints, np.float32)
        if aux_keypoints.ndim != 3 or aux_keypoints.shape[::2] != (len(images), 3):
            raise ValueError(f"aux_keypoints must be (N, J, 3) for N = {len(images)} crops, got "
                             f"{aux_keypoints.shape}")  # fmt: skip
        if config.flip:
            if keypoint_mirror is None:
                raise ValueError("aux_keypoints with config.flip need keypoint_mirror")
            keypoint_mirror = np.asarray(keypoint_mirror, np.int64)
            if sorted(keypoint_mirror.tolist()) != list(range(aux_keypoints.shape[1])):
                raise ValueError("keypoint_mirror must be a permutation of the keypoints")
    key = jax.random.PRNGKey(config.seed)
    params = init_params if init_params is not None else init(key, config.width)
    bs = min(config.batch_size, len(tr_i))
    wd = config.weight_decay

    def batch(idx: np.ndarray) -> tuple[Array, Array, Array | None]:
        """Crops (randomly flipped), labels and, with ``aux_keypoints``, their keypoints."""
        x = images[tr_i[idx]]
        f = np.zeros(len(idx), bool)
        if config.flip:
            f = rng.random(len(idx)) < 0.5
            x = np.where(f[:, None, None, None], x[:, :, ::-1], x)
        kp = None
        if aux_keypoints is not None:
            kp = aux_keypoints[tr_i[idx]]
            if f.any():
                m = mirror_keypoints(kp, images.shape[2], keypoint_mirror)
                kp = np.where(f[:, None, None], m, kp)
            kp = jnp.asarray(kp)
        return _preprocess(x), jnp.asarray(labels[tr_i[idx]], jnp.int32), kp

    history: list[dict[str, Any]] = []
    best: list[Any] = [math.inf, 0.0, params]
    n_epochs = config.scratch_epochs + config.epochs_per_lr * (
        len(config.head_lrs) + len(config.full_lrs)
    )
    bar = _progress(n_epochs, progress)
    t0 = time.perf_counter()

    def end_epoch(stage: str, lr: float, train_loss: float) -> None:
        ev = evaluate(params, x_val, y_val)
        rec = {"epoch": len(history), "stage": stage, "lr": lr, "train_loss": train_loss,
               "val_loss": ev["loss"], "val_accuracy": ev["accuracy"],
               "time_s": time.perf_counter() - t0}  # fmt: skip
        history.append(rec)
        if ev["loss"] < best[0]:
            best[:] = [ev["loss"], ev["accuracy"], params]
            if out is not None:
                save(out, params, val_loss=ev["loss"], val_accuracy=ev["accuracy"])
        if bar is not None:
            bar.set_postfix(stage=stage, val_acc=f"{ev['accuracy']:.3f}")
            bar.update(1)
        if log is not None:
            log(f"epoch {rec['epoch']} ({stage}, lr {lr:g}): train {train_loss:.4f} "
                f"val {ev['loss']:.4f} acc {ev['accuracy']:.3f}")  # fmt: skip

    def num(v: float) -> Array:  # a traced scalar of the weights' dtype: no recompilation
        return jnp.asarray(v, params.fc.weight.dtype)

    def full_stage(lrs: tuple[float, ...], epochs_per_lr: int, stage: str) -> None:
        nonlocal params
        state = _adam().init(eqx.filter(params, eqx.is_inexact_array))
        for e in range(epochs_per_lr * len(lrs)):
            lr = lrs[e // epochs_per_lr]
            tot = 0.0
            order = _batches(rng, len(tr_i), bs)
            for idx in order:
                x, y, _ = batch(idx)
                params, state, loss = _full_step(params, state, x, y, num(lr), num(wd))
                tot += float(loss)
            end_epoch(stage, lr, tot / len(order))

    def scratch_stage() -> None:
        nonlocal params
        n_aux = 0 if aux_targets is None else aux_targets.shape[1]
        head = init_head(jax.random.fold_in(key, 1), params.fc.weight.shape[1], n_aux)
        stages = tuple(config.heatmap_stages) if aux_keypoints is not None else ()
        hm_heads = tuple(
            init_head(jax.random.fold_in(key, 2 + st), params.width * 2**st,
                      aux_keypoints.shape[1])  # fmt: skip
            for st in stages
            if aux_keypoints is not None
        )
        model: tuple[Any, ...] = (params, head, hm_heads)
        state = _adam().init(eqx.filter(model, eqx.is_inexact_array))
        epochs = config.scratch_epochs
        for e in range(epochs):
            lr = config.scratch_lr * 0.5 * (1.0 + math.cos(math.pi * e / epochs))
            tot = 0.0
            order = _batches(rng, len(tr_i), bs)
            for idx in order:
                x, y, kp = batch(idx)
                t = (jnp.asarray(aux_targets[tr_i[idx]]) if aux_targets is not None
                     else jnp.zeros((len(idx), 0)))  # fmt: skip
                model, state, loss = _aux_step(
                    model, state, x, y, t, kp, num(lr), num(wd), num(config.aux_weight),
                    num(config.heatmap_weight), stages, float(config.heatmap_sigma),
                )
                tot += float(loss)
            params = model[0]
            end_epoch("scratch", lr, tot / len(order))

    if config.scratch_epochs and (aux_targets is not None or aux_keypoints is not None):
        scratch_stage()
    elif config.scratch_epochs:
        n = config.scratch_epochs
        lrs = tuple(config.scratch_lr * 0.5 * (1.0 + math.cos(math.pi * e / n)) for e in range(n))
        full_stage(lrs, 1, "scratch")

    # Head alone: the frozen backbone in eval mode, its features computed once (of the crops
    # and of their mirror images, one of the two drawn per sample and step when flipping).
    def feats(flip: bool) -> np.ndarray:
        out = []
        for s in range(0, len(tr_i), 64):
            x = images[tr_i[s : s + 64]]
            out.append(np.asarray(_features(params, _preprocess(x[:, :, ::-1] if flip else x))))
        return np.concatenate(out)

    f_all = feats(False)
    f_flip = feats(True) if config.flip else f_all
    hstate = _adam().init(params.fc)
    fc = params.fc
    for e in range(config.epochs_per_lr * len(config.head_lrs)):
        lr = config.head_lrs[e // config.epochs_per_lr]
        tot = 0.0
        order = _batches(rng, len(tr_i), bs)
        for idx in order:
            use_flip = rng.random(len(idx)) < 0.5
            f = np.where(use_flip[:, None], f_flip[idx], f_all[idx])
            yb = jnp.asarray(labels[tr_i[idx]], jnp.int32)
            fc, hstate, loss = _head_step(fc, hstate, jnp.asarray(f), yb, num(lr), num(wd))
            tot += float(loss)
        params = ResNetParams(params.conv1, params.bn1, params.layers, fc)
        end_epoch("head", lr, tot / len(order))

    full_stage(config.full_lrs, config.epochs_per_lr, "full")
    if bar is not None:
        bar.close()
    return TrainResult(best[2], float(best[0]), float(best[1]), history, params)


def load_crop_folder(
    root: str | os.PathLike[str], size: int = INPUT_SIZE, min_side: int = 200
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Labelled person crops from ``root/male/*`` and ``root/female/*`` (png, jpg, bmp, webp).

    Each file is one person crop (as :func:`jsmplx.gender.extract_crop` makes them; any
    aspect: it is padded to a square with black, centred). Files whose smaller side is under
    ``min_side`` px are skipped (§9.1), unreadable files too; both lists are returned in
    ``skipped`` as one-line reasons. Returns ``(crops (N, size, size, 3) uint8, labels (N,),
    skipped)``, labels indexing :data:`CLASSES`.
    """
    from PIL import Image

    base = pathlib.Path(root)
    if not base.is_dir():
        raise FileNotFoundError(f"{base}: training data folder does not exist")
    xs, ys, skipped = [], [], []
    for label, name in enumerate(CLASSES):
        folder = base / name
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: missing (expected {base}/male and {base}/female)")
        for f in sorted(folder.iterdir()):
            if f.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            try:
                with Image.open(f) as im:
                    img = im.convert("RGB")
            except Exception as err:  # noqa: BLE001 - one bad file is skipped, with the reason
                skipped.append(f"{f}: not a readable image ({err})")
                continue
            w, h = img.size
            if min(w, h) < min_side:
                skipped.append(f"{f}: {w}x{h} is smaller than {min_side}x{min_side} px")
                continue
            side = max(w, h)
            sq = Image.new("RGB", (side, side))
            sq.paste(img, ((side - w) // 2, (side - h) // 2))
            xs.append(np.asarray(sq.resize((size, size), Image.Resampling.BILINEAR), np.uint8))
            ys.append(label)
    if not xs:
        raise FileNotFoundError(f"{base}: no usable crops in male/ or female/")
    return np.stack(xs), np.asarray(ys, np.int64), skipped
