"""A torch-free reader of PyTorch checkpoints (``torch.save`` output), for VPoser weights.

Both of torch's containers are plain pickles: the legacy stream (2019 VPoser v1 snapshots: magic
number, protocol, sys-info, object and storage-key pickles, then the raw storages) and the zip
archive (V02_05 Lightning checkpoints: ``<name>/data.pkl`` plus ``<name>/data/<key>`` blobs).
The reader resolves only tensor-rebuild functions, storage classes, dtypes and ``OrderedDict``
(REFERENCE §5) and refuses every other global *before* anything is called, so a crafted pickle
cannot run code. Tensors come back as ``numpy`` arrays.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import struct
import zipfile
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["UnsafeCheckpointError", "read_torch_checkpoint"]

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001


class UnsafeCheckpointError(pickle.UnpicklingError):
    """A checkpoint pickle names a global outside the tensor / storage / OrderedDict whitelist."""


def _bfloat16() -> np.dtype:
    import ml_dtypes  # shipped with jaxlib

    return np.dtype(ml_dtypes.bfloat16)


# torch storage class name -> numpy dtype (a callable for the lazily imported bfloat16)
_STORAGE_DTYPES: dict[str, Callable[[], np.dtype]] = {
    "DoubleStorage": lambda: np.dtype(np.float64),
    "FloatStorage": lambda: np.dtype(np.float32),
    "HalfStorage": lambda: np.dtype(np.float16),
    "BFloat16Storage": _bfloat16,
    "LongStorage": lambda: np.dtype(np.int64),
    "IntStorage": lambda: np.dtype(np.int32),
    "ShortStorage": lambda: np.dtype(np.int16),
    "CharStorage": lambda: np.dtype(np.int8),
    "ByteStorage": lambda: np.dtype(np.uint8),
    "BoolStorage": lambda: np.dtype(np.bool_),
    "UntypedStorage": lambda: np.dtype(np.uint8),
}

# torch dtype attribute name -> numpy dtype (dtype objects may appear in newer pickles)
_TORCH_DTYPES: dict[str, Callable[[], np.dtype]] = {
    "float64": _STORAGE_DTYPES["DoubleStorage"],
    "double": _STORAGE_DTYPES["DoubleStorage"],
    "float32": _STORAGE_DTYPES["FloatStorage"],
    "float": _STORAGE_DTYPES["FloatStorage"],
    "float16": _STORAGE_DTYPES["HalfStorage"],
    "half": _STORAGE_DTYPES["HalfStorage"],
    "bfloat16": _bfloat16,
    "int64": _STORAGE_DTYPES["LongStorage"],
    "long": _STORAGE_DTYPES["LongStorage"],
    "int32": _STORAGE_DTYPES["IntStorage"],
    "int": _STORAGE_DTYPES["IntStorage"],
    "int16": _STORAGE_DTYPES["ShortStorage"],
    "int8": _STORAGE_DTYPES["CharStorage"],
    "uint8": _STORAGE_DTYPES["ByteStorage"],
    "bool": _STORAGE_DTYPES["BoolStorage"],
}


class _StorageType:
    """Stand-in for a torch storage class: only carries the element dtype."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]()


class _TorchDtype:
    """Stand-in for a ``torch.dtype`` object (e.g. ``torch.float32``)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.dtype = _TORCH_DTYPES[name]()

    def __repr__(self) -> str:
        return f"torch.{self.name}"


class _Storage:
    """A storage referenced by key; its bytes are attached once read (legacy: after the pickle)."""

    def __init__(self, key: str, dtype: np.dtype, numel: int) -> None:
        self.key = key
        self.dtype = dtype
        self.numel = numel
        self.data: np.ndarray | None = None


class _StorageView:
    """Legacy view metadata: elements ``[offset, offset + size)`` of a root storage."""

    def __init__(self, root: _Storage, offset: int, size: int) -> None:
        self.root = root
        self.offset = offset
        self.size = size


class _LazyTensor:
    """The arguments of ``_rebuild_tensor_v2``, turned into an array by :func:`_materialise`."""

    def __init__(
        self, storage: Any, offset: int, size: tuple[int, ...], stride: tuple[int, ...]
    ) -> None:
        if not isinstance(storage, _Storage | _StorageView):
            raise UnsafeCheckpointError("tensor rebuilt from something that is not a storage")
        self.storage = storage
        self.offset = int(offset)
        self.size = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)

    def to_numpy(self) -> np.ndarray:
        st = self.storage
        base_offset = 0
        if isinstance(st, _StorageView):
            base_offset = st.offset
            st = st.root
        if st.data is None:
            raise pickle.UnpicklingError(f"storage {st.key} was never read")
        flat = st.data
        start = base_offset + self.offset
        if not self.size:
            return np.array(flat[start])
        extent = 1 + sum((n - 1) * s for n, s in zip(self.size, self.stride, strict=True))
        if min(self.size) == 0:
            return np.zeros(self.size, dtype=flat.dtype)
        if start + extent > flat.size or min(self.stride) < 0:
            raise pickle.UnpicklingError(f"tensor exceeds its storage {st.key}")
        item = flat.dtype.itemsize
        view = np.lib.stride_tricks.as_strided(
            flat[start:],
            shape=self.size,
            strides=tuple(s * item for s in self.stride),
            writeable=False,
        )
        return np.array(view)


def _rebuild_tensor_v2(
    storage: Any,
    storage_offset: int,
    size: tuple[int, ...],
    stride: tuple[int, ...],
    requires_grad: bool = False,
    backward_hooks: Any = None,
    metadata: Any = None,
) -> _LazyTensor:
    return _LazyTensor(storage, storage_offset, size, stride)


def _rebuild_parameter(data: Any, requires_grad: bool = True, backward_hooks: Any = None) -> Any:
    return data


def _rebuild_parameter_with_state(
    data: Any, requires_grad: bool, backward_hooks: Any, state: Any
) -> Any:
    return data


def _find_allowed(module: str, name: str) -> Any:
    """The whitelist: returns a harmless stand-in, or ``None`` for a refused global."""
    if module == "torch._utils":
        return {
            "_rebuild_tensor_v2": _rebuild_tensor_v2,
            "_rebuild_parameter": _rebuild_parameter,
            "_rebuild_parameter_with_state": _rebuild_parameter_with_state,
        }.get(name)
    if module in ("torch", "torch.storage") and name in _STORAGE_DTYPES:
        return _StorageType(name)
    if module == "torch" and name in _TORCH_DTYPES:
        return _TorchDtype(name)
    if (module, name) == ("collections", "OrderedDict"):
        return collections.OrderedDict
    return None


class _TorchUnpickler(pickle.Unpickler):
    """Unpickler of torch's object pickle with a whitelist and storage persistent ids."""

    def __init__(self, file: io.BufferedIOBase, source: str, byteorder: str = "little") -> None:
        super().__init__(file, encoding="utf-8")
        self._source = source
        self._byteorder = byteorder
        self.storages: dict[str, _Storage] = {}

    def find_class(self, module: str, name: str) -> Any:
        obj = _find_allowed(module, name)
        if obj is None:
            raise UnsafeCheckpointError(f"{self._source}: refuses to load global '{module}.{name}'")
        return obj

    def persistent_load(self, pid: Any) -> Any:
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise UnsafeCheckpointError(f"{self._source}: unexpected persistent id {pid!r}")
        storage_type, key, _location, numel = pid[1], str(pid[2]), pid[3], int(pid[4])
        if isinstance(storage_type, _StorageType | _TorchDtype):
            dtype = storage_type.dtype
        else:
            raise UnsafeCheckpointError(f"{self._source}: storage of unknown type {storage_type!r}")
        if self._byteorder != "little":
            dtype = dtype.newbyteorder(">")
        storage = self.storages.get(key)
        if storage is None:
            storage = self.storages[key] = _Storage(key, dtype, numel)
        view = pid[5] if len(pid) > 5 else None
        if view is not None:  # legacy: (view_key, offset, view_size)
            _view_key, offset, size = view
            return _StorageView(storage, int(offset), int(size))
        return storage


def _materialise(obj: Any) -> Any:
    """Replace every lazy tensor by its array, recursively in dicts, lists and tuples."""
    if isinstance(obj, _LazyTensor):
        return obj.to_numpy()
    if isinstance(obj, _TorchDtype):
        return obj.dtype
    if isinstance(obj, collections.OrderedDict):
        return collections.OrderedDict((k, _materialise(v)) for k, v in obj.items())
    if isinstance(obj, dict):
        return {k: _materialise(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_materialise(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_materialise(v) for v in obj)
    return obj


def _read_zip(path: str, source: str) -> Any:
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        pkl = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
        if not pkl:
            raise pickle.UnpicklingError(f"{source}: zip archive without <name>/data.pkl")
        prefix = pkl[0][: -len("data.pkl")]
        byteorder = "little"
        if prefix + "byteorder" in names:
            byteorder = zf.read(prefix + "byteorder").decode().strip()
        unpickler = _TorchUnpickler(io.BytesIO(zf.read(pkl[0])), source, byteorder)
        obj = unpickler.load()
        for key, st in unpickler.storages.items():
            raw = zf.read(f"{prefix}data/{key}")
            need = st.numel * st.dtype.itemsize
            if len(raw) < need:
                raise pickle.UnpicklingError(f"{source}: storage {key} is truncated")
            st.data = np.frombuffer(raw[:need], dtype=st.dtype)
    return _materialise(obj)


def _read_legacy(path: str, source: str) -> Any:
    with open(path, "rb") as f:
        magic = _TorchUnpickler(f, source).load()
        if magic != _LEGACY_MAGIC:
            raise pickle.UnpicklingError(f"{source}: not a torch checkpoint (bad magic number)")
        protocol = _TorchUnpickler(f, source).load()
        if protocol != _LEGACY_PROTOCOL:
            raise pickle.UnpicklingError(f"{source}: unsupported protocol version {protocol}")
        sys_info = _TorchUnpickler(f, source).load()
        little = bool(sys_info.get("little_endian", True)) if isinstance(sys_info, dict) else True
        unpickler = _TorchUnpickler(f, source, "little" if little else "big")
        obj = unpickler.load()
        keys = _TorchUnpickler(f, source).load()
        if not isinstance(keys, list):
            raise pickle.UnpicklingError(f"{source}: malformed storage key list")
        for key in keys:
            st = unpickler.storages.get(str(key))
            if st is None:
                raise pickle.UnpicklingError(f"{source}: storage {key} is not referenced")
            header = f.read(8)
            if len(header) != 8:
                raise pickle.UnpicklingError(f"{source}: storage {key} is truncated")
            (numel,) = struct.unpack("<q" if little else ">q", header)
            nbytes = numel * st.dtype.itemsize
            raw = f.read(nbytes)
            if len(raw) != nbytes:
                raise pickle.UnpicklingError(f"{source}: storage {key} is truncated")
            st.data = np.frombuffer(raw, dtype=st.dtype)
            st.numel = numel
    return _materialise(obj)


def read_torch_checkpoint(path: str | os.PathLike[str]) -> Any:
    """Read a ``torch.save`` file (zip or legacy format) without torch; tensors become arrays.

    Raises :class:`UnsafeCheckpointError` (a ``pickle.UnpicklingError``) naming the file and
    the global when the pickle names anything outside the whitelist; nothing it names is called.
    """
    path = os.fspath(path)
    source = os.path.basename(path)
    if zipfile.is_zipfile(path):
        return _read_zip(path, source)
    return _read_legacy(path, source)
