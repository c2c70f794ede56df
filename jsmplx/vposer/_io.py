"""Loading and saving VPoser weights: torch checkpoints (v1 ``.pt``, v2 ``.ckpt``), our ``.npz``.

The architecture is chosen from the state-dict keys (``bodyprior_*`` → v1, ``encoder_net.*`` →
v2, REFERENCE §5). Loading runs eagerly in numpy and never under ``jit``.
"""

from __future__ import annotations

import os
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np

from ._checkpoint import read_torch_checkpoint
from ._network import BatchNorm, Linear, VPoserParams

__all__ = ["load", "save", "from_state_dict", "demo_path", "load_demo"]

_V1_LINEAR = {
    "enc_fc1": "bodyprior_enc_fc1",
    "enc_fc2": "bodyprior_enc_fc2",
    "enc_mu": "bodyprior_enc_mu",
    "enc_logvar": "bodyprior_enc_logvar",
    "dec_fc1": "bodyprior_dec_fc1",
    "dec_fc2": "bodyprior_dec_fc2",
    "dec_out": "bodyprior_dec_out",
}
_V1_BN = {"enc_bn1": "bodyprior_enc_bn1", "enc_bn2": "bodyprior_enc_bn2"}
_V2_LINEAR = {
    "enc_fc1": "encoder_net.2",
    "enc_fc2": "encoder_net.6",
    "enc_fc3": "encoder_net.7",
    "enc_mu": "encoder_net.8.mu",
    "enc_logvar": "encoder_net.8.logvar",
    "dec_fc1": "decoder_net.0",
    "dec_fc2": "decoder_net.3",
    "dec_out": "decoder_net.5",
}
_V2_BN = {"enc_bn1": "encoder_net.1", "enc_bn2": "encoder_net.4"}
_BN_FIELDS = ("weight", "bias", "running_mean", "running_var")


def _strip_prefix(sd: Mapping[str, Any]) -> dict[str, Any]:
    """Drop Lightning / DataParallel prefixes (``vp_model.``, ``module.``) from v2 keys."""
    out: dict[str, Any] = {}
    for k, v in sd.items():
        m = re.search(r"(encoder_net\..*|decoder_net\..*|bodyprior_.*)$", k)
        if m:
            out[m.group(1)] = v
    return out


def from_state_dict(state_dict: Mapping[str, Any], dtype: Any = jnp.float32) -> VPoserParams:
    """Build :class:`VPoserParams` from a torch-style state dict (numpy arrays) of v1 or v2."""
    sd = _strip_prefix(state_dict)
    if "bodyprior_enc_bn1.weight" in sd:
        version, linear, bn = 1, _V1_LINEAR, _V1_BN
    elif "encoder_net.1.weight" in sd:
        version, linear, bn = 2, _V2_LINEAR, _V2_BN
    else:
        raise ValueError(
            "not a VPoser state dict: expected 'bodyprior_enc_bn1.*' (v1) or "
            "'encoder_net.1.*' (v2) keys"
        )

    def arr(key: str) -> jnp.ndarray:
        if key not in sd:
            raise ValueError(f"VPoser v{version} state dict lacks '{key}'")
        return jnp.asarray(np.asarray(sd[key]), dtype=dtype)

    fields: dict[str, Any] = {}
    for name, key in linear.items():
        fields[name] = Linear(arr(f"{key}.weight"), arr(f"{key}.bias"))
    for name, key in bn.items():
        fields[name] = BatchNorm(*(arr(f"{key}.{f}") for f in _BN_FIELDS))
    fields.setdefault("enc_fc3", None)
    return VPoserParams(**fields, version=version)


def _natural_key(p: pathlib.Path) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def _resolve(path: pathlib.Path) -> pathlib.Path:
    """A file as given; for a folder, the checkpoint in it or in its ``snapshots/``."""
    if path.is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(f"no VPoser checkpoint at {path}")
    for folder in (path, path / "snapshots"):
        for pattern in ("*.ckpt", "*.pt", "*.pth", "*.npz"):
            found = sorted(folder.glob(pattern), key=_natural_key)
            if found:
                return found[-1]  # highest epoch number when several
    raise FileNotFoundError(
        f"no VPoser checkpoint (*.ckpt, *.pt, *.npz) in {path} or {path / 'snapshots'}"
    )


def load(path: str | os.PathLike[str], dtype: Any = jnp.float32) -> VPoserParams:
    """Load VPoser weights from a v1 snapshot (``.pt``, torch legacy format), a v2 Lightning
    checkpoint (``.ckpt``, torch zip format), our ``.npz`` (:func:`save`), or a folder holding
    one (``vposer_v1_0/``, ``V02_05/``, or their ``snapshots/``; the naturally last file wins).

    Needs no torch: the reader resolves only tensor/storage/OrderedDict globals and raises
    :class:`~jsmplx.vposer.UnsafeCheckpointError` for anything else.
    """
    file = _resolve(pathlib.Path(path))
    if file.suffix == ".npz":
        return _load_npz(file, dtype)
    obj = read_torch_checkpoint(file)
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise ValueError(f"{file.name}: checkpoint holds {type(obj).__name__}, not a state dict")
    return from_state_dict(obj, dtype)


def save(path: str | os.PathLike[str], params: VPoserParams, **metadata: Any) -> None:
    """Write ``params`` to an ``.npz`` of our own: ``version`` plus ``<layer>.<field>`` arrays
    (torch layouts); extra keyword arguments are stored as ``meta.<name>`` entries."""
    out: dict[str, np.ndarray] = {"version": np.asarray(params.version)}
    for name in _V2_LINEAR:
        layer = getattr(params, name)
        if layer is not None:
            out[f"{name}.weight"] = np.asarray(layer.weight)
            out[f"{name}.bias"] = np.asarray(layer.bias)
    for name in _V2_BN:
        layer = getattr(params, name)
        for f in _BN_FIELDS:
            out[f"{name}.{f}"] = np.asarray(getattr(layer, f))
    for k, v in metadata.items():
        out[f"meta.{k}"] = np.asarray(v)
    np.savez(path, **out)


def _load_npz(file: pathlib.Path, dtype: Any) -> VPoserParams:
    with np.load(file, allow_pickle=False) as d:
        if "version" not in d:
            raise ValueError(f"{file.name}: not a jsmplx VPoser .npz (no 'version')")
        version = int(d["version"])

        def arr(key: str) -> jnp.ndarray:
            return jnp.asarray(d[key], dtype=dtype)

        fields: dict[str, Any] = {}
        for name in _V2_LINEAR:
            if name == "enc_fc3" and version == 1:
                fields[name] = None
                continue
            fields[name] = Linear(arr(f"{name}.weight"), arr(f"{name}.bias"))
        for name in _V2_BN:
            fields[name] = BatchNorm(*(arr(f"{name}.{f}") for f in _BN_FIELDS))
    return VPoserParams(**fields, version=version)


def demo_path() -> pathlib.Path:
    """Path of the shipped demonstration prior (``jsmplx/data/vposer_demo.npz``).

    It was trained on synthetic joint-limit-aware poses (``benchmarks/train_demo_vposer.py``),
    not on AMASS: a demonstration prior, not a substitute for the published V02_05.
    """
    return pathlib.Path(__file__).resolve().parents[1] / "data" / "vposer_demo.npz"


def load_demo(dtype: Any = jnp.float32) -> VPoserParams:
    """Load the shipped demonstration prior (see :func:`demo_path`)."""
    return load(demo_path(), dtype)
