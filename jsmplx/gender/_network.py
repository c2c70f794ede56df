"""The gender classifier of the SMPLify-X supplementary §9.2: a ResNet-18 and a linear head.

Hand-written (no Flax) as a frozen pytree: a 7×7/2 stem convolution, batch norm, ReLU and a
3×3/2 max pool, four stages of two basic residual blocks (widths ``w, 2w, 4w, 8w``; the first
block of stages 2–4 halves the resolution and projects the shortcut by a 1×1/2 convolution and
batch norm), a global average pool and a fully connected layer to the two logits of
``CLASSES``. ``w = 64`` is torchvision's ResNet-18 (He et al. 2016, Table 1); smaller widths make
the narrow net the shipped demo classifier uses. Images are NHWC; convolution kernels keep
torch's ``(out, in, kh, kw)`` layout so torchvision weights load unchanged.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ..vposer._network import BN_EPS, BN_MOMENTUM, BatchNorm, Linear

__all__ = [
    "CLASSES",
    "INPUT_SIZE",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Conv2d",
    "BasicBlock",
    "ResNetParams",
    "init",
    "features",
    "logits",
    "probabilities",
    "logits_train",
    "preprocess",
]

#: Output classes, in logit order.
CLASSES: tuple[str, str] = ("male", "female")
#: Side of the square network input (pixels), as in §9.2.
INPUT_SIZE = 224
#: Per-channel normalisation of torchvision's ImageNet models (RGB in [0, 1]).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Conv2d(eqx.Module):
    """Bias-free 2-D convolution, torch layout ``(out, in, kh, kw)``; NHWC in and out."""

    weight: Float[Array, "out cin kh kw"]
    stride: int = eqx.field(static=True)
    padding: int = eqx.field(static=True)

    def __call__(self, x: Float[Array, "b h w cin"]) -> Float[Array, "b h2 w2 out"]:
        p = self.padding
        return jax.lax.conv_general_dilated(
            x,
            self.weight.astype(x.dtype),
            window_strides=(self.stride, self.stride),
            padding=((p, p), (p, p)),
            dimension_numbers=("NHWC", "OIHW", "NHWC"),
        )


class BasicBlock(eqx.Module):
    """``relu(bn2(conv2(relu(bn1(conv1 x)))) + shortcut(x))``, shortcut = identity or 1×1 proj."""

    conv1: Conv2d
    bn1: BatchNorm
    conv2: Conv2d
    bn2: BatchNorm
    down_conv: Conv2d | None
    down_bn: BatchNorm | None


class ResNetParams(eqx.Module):
    """Weights of the classifier; ``layers[i][j]`` is block ``j`` of torchvision's
    ``layer{i+1}``."""

    conv1: Conv2d
    bn1: BatchNorm
    layers: tuple[tuple[BasicBlock, BasicBlock], ...]
    fc: Linear

    @property
    def width(self) -> int:
        """Channels of the stem (64 for the standard ResNet-18)."""
        return int(self.conv1.weight.shape[0])


def _max_pool(x: Float[Array, "b h w c"]) -> Float[Array, "b h2 w2 c"]:
    """3×3 max pool, stride 2, padding 1 (padding never wins: it is −∞)."""
    return jax.lax.reduce_window(
        x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), ((0, 0), (1, 1), (1, 1), (0, 0))
    )


def _bn_train(bn: BatchNorm, x: Float[Array, "b h w c"]) -> tuple[Array, BatchNorm]:
    """Train-mode batch norm over (batch, height, width), running statistics updated as torch
    does (momentum 0.1, unbiased variance)."""
    n = x.shape[0] * x.shape[1] * x.shape[2]
    mean = jnp.mean(x, axis=(0, 1, 2))
    var = jnp.mean(jnp.square(x - mean), axis=(0, 1, 2))
    y = (x - mean) * jax.lax.rsqrt(var + BN_EPS) * bn.weight + bn.bias
    unbiased = var * (n / max(n - 1, 1))
    new = BatchNorm(
        bn.weight,
        bn.bias,
        (1 - BN_MOMENTUM) * bn.running_mean + BN_MOMENTUM * jax.lax.stop_gradient(mean),
        (1 - BN_MOMENTUM) * bn.running_var + BN_MOMENTUM * jax.lax.stop_gradient(unbiased),
    )
    return y, new


def _norm(bn: BatchNorm, x: Array, train: bool) -> tuple[Array, BatchNorm]:
    return _bn_train(bn, x) if train else (bn(x), bn)


def _block(blk: BasicBlock, x: Array, train: bool) -> tuple[Array, BasicBlock]:
    h, bn1 = _norm(blk.bn1, blk.conv1(x), train)
    h, bn2 = _norm(blk.bn2, blk.conv2(jax.nn.relu(h)), train)
    short, dbn = x, blk.down_bn
    if blk.down_conv is not None and blk.down_bn is not None:
        short, dbn = _norm(blk.down_bn, blk.down_conv(x), train)
    new = BasicBlock(blk.conv1, bn1, blk.conv2, bn2, blk.down_conv, dbn)
    return jax.nn.relu(h + short), new


def _backbone_stages(
    params: ResNetParams, x: Float[Array, "b h w 3"], train: bool
) -> tuple[Float[Array, "b f"], tuple[Array, ...], ResNetParams]:
    """Pooled features, the output map of each of the four residual stages (strides 4, 8,
    16, 32) and the parameters with updated batch-norm running statistics."""
    h, bn1 = _norm(params.bn1, params.conv1(x), train)
    h = _max_pool(jax.nn.relu(h))
    layers, maps = [], []
    for stage in params.layers:
        blocks = []
        for blk in stage:
            h, nb = _block(blk, h, train)
            blocks.append(nb)
        layers.append(tuple(blocks))
        maps.append(h)
    pooled = jnp.mean(h, axis=(1, 2))
    new = ResNetParams(params.conv1, bn1, tuple(layers), params.fc)
    return pooled, tuple(maps), new


def _backbone(
    params: ResNetParams, x: Float[Array, "b h w 3"], train: bool
) -> tuple[Float[Array, "b f"], ResNetParams]:
    pooled, _, new = _backbone_stages(params, x, train)
    return pooled, new


def features(params: ResNetParams, images: Float[Array, "b h w 3"]) -> Float[Array, "b f"]:
    """Eval-mode backbone (running batch-norm statistics): pooled features ``(b, 8w)``.

    ``images`` are normalised NHWC (see :func:`preprocess`); any size that survives the five
    stride-2 steps works, 224×224 is the §9.2 input.
    """
    return _backbone(params, images, train=False)[0]


def logits(params: ResNetParams, images: Float[Array, "b h w 3"]) -> Float[Array, "b 2"]:
    """Eval-mode class logits (order :data:`CLASSES`): the linear head on :func:`features`."""
    return params.fc(features(params, images))


def probabilities(params: ResNetParams, images: Float[Array, "b h w 3"]) -> Float[Array, "b 2"]:
    """Softmax of :func:`logits`: ``p(male), p(female)`` per image (§9.2)."""
    return jax.nn.softmax(logits(params, images), axis=-1)


def logits_train(
    params: ResNetParams, images: Float[Array, "b h w 3"]
) -> tuple[Float[Array, "b 2"], ResNetParams]:
    """Train-mode logits (batch statistics) and the parameters with updated running stats."""
    pooled, new = _backbone(params, images, train=True)
    return params.fc(pooled), new


def preprocess(images: np.ndarray | Array) -> Float[Array, "b h w 3"]:
    """uint8 RGB images ``(b, h, w, 3)`` → float32 normalised by the ImageNet mean and std."""
    x = jnp.asarray(images, jnp.float32) / 255.0
    return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def _bn(c: int) -> BatchNorm:
    return BatchNorm(jnp.ones(c), jnp.zeros(c), jnp.zeros(c), jnp.ones(c))


def _conv(key: PRNGKeyArray, cout: int, cin: int, k: int, stride: int, pad: int) -> Conv2d:
    """He-normal (fan-out) initialisation, torchvision's choice for ResNet convolutions."""
    std = np.sqrt(2.0 / (cout * k * k))
    return Conv2d(std * jax.random.normal(key, (cout, cin, k, k)), stride, pad)


def init_head(key: PRNGKeyArray, features_dim: int, num_classes: int = len(CLASSES)) -> Linear:
    """torch's default linear initialisation: uniform in ±1/√fan_in for weights and bias."""
    kw, kb = jax.random.split(key)
    bound = 1.0 / np.sqrt(features_dim)
    w = jax.random.uniform(kw, (num_classes, features_dim), minval=-bound, maxval=bound)
    b = jax.random.uniform(kb, (num_classes,), minval=-bound, maxval=bound)
    return Linear(w, b)


def init(key: PRNGKeyArray, width: int = 64, num_classes: int = len(CLASSES)) -> ResNetParams:
    """Random ResNet-18 of stem width ``width`` (64: the standard net), ``num_classes`` logits."""
    keys = iter(jax.random.split(key, 32))
    conv1 = _conv(next(keys), width, 3, 7, 2, 3)
    layers = []
    cin = width
    for i in range(4):
        cout = width * 2**i
        blocks = []
        for j in range(2):
            stride = 2 if (i > 0 and j == 0) else 1
            src = cin if j == 0 else cout
            down = stride != 1 or src != cout
            blocks.append(
                BasicBlock(
                    _conv(next(keys), cout, src, 3, stride, 1),
                    _bn(cout),
                    _conv(next(keys), cout, cout, 3, 1, 1),
                    _bn(cout),
                    _conv(next(keys), cout, src, 1, stride, 0) if down else None,
                    _bn(cout) if down else None,
                )
            )
        layers.append(tuple(blocks))
        cin = cout
    return ResNetParams(
        conv1, _bn(width), tuple(layers), init_head(next(keys), 8 * width, num_classes)
    )
