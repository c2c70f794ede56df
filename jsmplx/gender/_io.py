"""Loading and saving classifier weights: torchvision ResNet-18 ``.pth`` files and our ``.npz``.

Both use torchvision's ``resnet18`` state-dict key names (``conv1``, ``bn1``,
``layer{1..4}.{0,1}.{conv1,bn1,conv2,bn2,downsample.0,downsample.1}``, ``fc``; batch norms
carry ``weight``, ``bias``, ``running_mean``, ``running_var`` and ``num_batches_tracked``). The
``.pth`` is read by the torch-free reader of :mod:`jsmplx.vposer` (no torch import, no code run
from the pickle). Loading runs eagerly in numpy, never under ``jit``.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._write import atomic_write_bytes
from ..vposer._checkpoint import read_torch_checkpoint
from ..vposer._network import BatchNorm, Linear
from ._network import CLASSES, BasicBlock, Conv2d, ResNetParams, init_head

__all__ = ["from_state_dict", "to_state_dict", "replace_head", "read_torchvision_state_dict",
           "load", "save", "load_imagenet", "demo_path", "load_demo"]  # fmt: skip

_BN_FIELDS = ("weight", "bias", "running_mean", "running_var")


def _strip(sd: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Drop ``module.`` / ``model.`` prefixes (DataParallel, wrappers); keep arrays only."""
    out = {}
    for k, v in sd.items():
        for pre in ("module.", "model."):
            if k.startswith(pre):
                k = k[len(pre) :]
        out[k] = np.asarray(v)
    return out


def from_state_dict(
    state_dict: Mapping[str, Any], *, dtype: Any = jnp.float32, source: str = "state dict"
) -> ResNetParams:
    """:class:`ResNetParams` from a torchvision ``resnet18``-layout state dict (numpy arrays).

    The width is read from ``conv1.weight``; ``fc`` may have any number of outputs (1000 for
    ImageNet weights: replace it with :func:`jsmplx.gender.replace_head`). Raises ``ValueError``
    naming ``source`` and the key when one is missing or has the wrong shape.
    """
    sd = _strip(state_dict)

    def arr(key: str, shape: tuple[int, ...] | None = None) -> jnp.ndarray:
        if key not in sd:
            raise ValueError(f"{source}: not a ResNet-18 state dict (no '{key}')")
        a = sd[key]
        if shape is not None and a.shape != shape:
            raise ValueError(f"{source}: '{key}' has shape {a.shape}, expected {shape}")
        return jnp.asarray(a, dtype=dtype)

    def bn(prefix: str, c: int) -> BatchNorm:
        return BatchNorm(*(arr(f"{prefix}.{f}", (c,)) for f in _BN_FIELDS))

    w0 = arr("conv1.weight")
    width = int(w0.shape[0])
    arr("conv1.weight", (width, 3, 7, 7))
    layers = []
    cin = width
    for i in range(4):
        cout = width * 2**i
        blocks = []
        for j in range(2):
            p = f"layer{i + 1}.{j}"
            stride = 2 if (i > 0 and j == 0) else 1
            src = cin if j == 0 else cout
            down = f"{p}.downsample.0.weight" in sd
            blocks.append(
                BasicBlock(
                    Conv2d(arr(f"{p}.conv1.weight", (cout, src, 3, 3)), stride, 1),
                    bn(f"{p}.bn1", cout),
                    Conv2d(arr(f"{p}.conv2.weight", (cout, cout, 3, 3)), 1, 1),
                    bn(f"{p}.bn2", cout),
                    Conv2d(arr(f"{p}.downsample.0.weight", (cout, src, 1, 1)), stride, 0)
                    if down
                    else None,
                    bn(f"{p}.downsample.1", cout) if down else None,
                )
            )
        layers.append(tuple(blocks))
        cin = cout
    fc_w = arr("fc.weight")
    if fc_w.ndim != 2 or fc_w.shape[1] != 8 * width:
        raise ValueError(f"{source}: 'fc.weight' has shape {fc_w.shape}, expected (k, {8 * width})")
    fc = Linear(fc_w, arr("fc.bias", (fc_w.shape[0],)))
    return ResNetParams(Conv2d(w0, 2, 3), bn("bn1", width), tuple(layers), fc)


def to_state_dict(params: ResNetParams) -> dict[str, np.ndarray]:
    """The torchvision-layout state dict of ``params`` (``num_batches_tracked`` set to 0)."""
    sd: dict[str, np.ndarray] = {"conv1.weight": np.asarray(params.conv1.weight)}

    def put_bn(prefix: str, b: BatchNorm) -> None:
        for f in _BN_FIELDS:
            sd[f"{prefix}.{f}"] = np.asarray(getattr(b, f))
        sd[f"{prefix}.num_batches_tracked"] = np.array(0, np.int64)

    put_bn("bn1", params.bn1)
    for i, stage in enumerate(params.layers):
        for j, blk in enumerate(stage):
            p = f"layer{i + 1}.{j}"
            sd[f"{p}.conv1.weight"] = np.asarray(blk.conv1.weight)
            put_bn(f"{p}.bn1", blk.bn1)
            sd[f"{p}.conv2.weight"] = np.asarray(blk.conv2.weight)
            put_bn(f"{p}.bn2", blk.bn2)
            if blk.down_conv is not None and blk.down_bn is not None:
                sd[f"{p}.downsample.0.weight"] = np.asarray(blk.down_conv.weight)
                put_bn(f"{p}.downsample.1", blk.down_bn)
    sd["fc.weight"] = np.asarray(params.fc.weight)
    sd["fc.bias"] = np.asarray(params.fc.bias)
    return sd


def replace_head(
    params: ResNetParams, key: jax.Array, num_classes: int = len(CLASSES)
) -> ResNetParams:
    """``params`` with a freshly initialised linear head of ``num_classes`` outputs (§9.2: the
    ImageNet classifier is replaced by a two-way one)."""
    return ResNetParams(params.conv1, params.bn1, params.layers,
                        init_head(key, 8 * params.width, num_classes))  # fmt: skip


def read_torchvision_state_dict(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The state dict of a torchvision-layout ``.pth`` (``torch.save`` zip or legacy format, a
    bare state dict or one under ``"state_dict"``) as numpy arrays, read without torch by
    :func:`jsmplx.vposer.read_torch_checkpoint` (only tensor globals are resolved)."""
    p = pathlib.Path(path)
    obj = read_torch_checkpoint(p)
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise ValueError(f"{p.name}: checkpoint holds {type(obj).__name__}, not a state dict")
    return _strip(obj)


def load_imagenet(path: str | os.PathLike[str], key: jax.Array | None = None) -> ResNetParams:
    """ImageNet ResNet-18 weights from a torchvision ``.pth`` (e.g. ``resnet18-f37072fd.pth``),
    read without torch, with a new two-way head (``key``, default ``PRNGKey(0)``)."""
    p = pathlib.Path(path)
    params = from_state_dict(read_torchvision_state_dict(p), source=p.name)
    return replace_head(params, jax.random.PRNGKey(0) if key is None else key)


def save(path: str | os.PathLike[str], params: ResNetParams, **meta: Any) -> None:
    """Write ``params`` as ``.npz`` with torchvision key names, plus ``classes`` and ``meta``
    (numbers or strings), atomically."""
    import io

    arrays = {k: v.astype(np.float32) if v.dtype.kind == "f" else v
              for k, v in to_state_dict(params).items()}  # fmt: skip
    arrays["classes"] = np.array(CLASSES)
    for k, v in meta.items():
        arrays[f"meta.{k}"] = np.asarray(v)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(pathlib.Path(path), buf.getvalue())


def load(path: str | os.PathLike[str], dtype: Any = jnp.float32) -> ResNetParams:
    """A two-way classifier from our ``.npz`` (:func:`save`) or a torchvision-layout ``.pth``
    whose head has two outputs (a fine-tuned checkpoint). For ImageNet weights (1000 outputs)
    use :func:`load_imagenet`."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no classifier weights at this path")
    if p.suffix == ".npz":
        with np.load(p, allow_pickle=False) as z:
            sd: Mapping[str, Any] = {k: z[k] for k in z.files if k != "classes"
                                     and not k.startswith("meta.")}  # fmt: skip
    else:
        sd = read_torchvision_state_dict(p)
    params = from_state_dict(sd, dtype=dtype, source=p.name)
    if params.fc.weight.shape[0] != len(CLASSES):
        raise ValueError(
            f"{p.name}: head has {params.fc.weight.shape[0]} outputs, expected {len(CLASSES)} "
            "(for ImageNet weights use jsmplx.gender.load_imagenet)"
        )
    return params


def demo_path() -> pathlib.Path:
    """The shipped demo classifier (trained on rendered procedural bodies only)."""
    return pathlib.Path(__file__).resolve().parent.parent / "data" / "gender_demo.npz"


def load_demo() -> ResNetParams:
    """Load :func:`demo_path` (a narrow ResNet-18; see benchmarks/train_demo_gender.py)."""
    return load(demo_path())
