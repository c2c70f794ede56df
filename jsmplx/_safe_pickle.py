"""A restricted unpickler for the body-model files of the SMPL family.

Old ``.pkl`` model files hold ``chumpy.Ch`` arrays and scipy sparse matrices pickled with
protocol 2. This reader resolves only the few globals such files name (REFERENCE §1) to plain
array shims, never imports chumpy, and refuses every other global before anything runs.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.sparse
from numpy._core import multiarray as _multiarray

__all__ = ["UnsafePickleError", "load_array_pickle", "to_plain"]


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle names a global that is not an array type of numpy, scipy or chumpy."""


class _ChumpyArray:
    """Stand-in for ``chumpy.ch.Ch``: keeps the pickled state; the array is ``state['x']``."""

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def to_numpy(self) -> np.ndarray:
        state = self.state
        if isinstance(state, Mapping) and "x" in state:
            return np.asarray(state["x"])
        raise pickle.UnpicklingError("chumpy array without an 'x' field")


class _CscMatrix:
    """Stand-in for ``scipy.sparse.csc_matrix``: rebuilt from data/indices/indptr/shape."""

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def to_scipy(self) -> scipy.sparse.csc_matrix:
        return self._rebuild(scipy.sparse.csc_matrix)

    def _rebuild(self, cls: Any) -> Any:
        s = self.state
        if not isinstance(s, Mapping) or not {"data", "indices", "indptr"} <= set(s):
            raise pickle.UnpicklingError("sparse matrix without data/indices/indptr")
        shape = s.get("_shape", s.get("shape"))
        arrays = (np.asarray(s["data"]), np.asarray(s["indices"]), np.asarray(s["indptr"]))
        return cls(arrays, shape=tuple(int(n) for n in shape))


class _CsrMatrix(_CscMatrix):
    """Stand-in for ``scipy.sparse.csr_matrix``."""

    def to_scipy(self) -> scipy.sparse.csr_matrix:  # type: ignore[override]
        return self._rebuild(scipy.sparse.csr_matrix)


def _reconstructor(cls: type, base: type, state: Any) -> Any:
    """Safe ``copy_reg._reconstructor``: only for our shims on ``object``."""
    if cls not in (_ChumpyArray, _CscMatrix, _CsrMatrix) or base is not object:
        raise UnsafePickleError(f"refuses copy_reg._reconstructor for {cls!r}")
    return object.__new__(cls)


def _codecs_encode(text: str, encoding: str = "utf-8") -> bytes:
    if encoding not in ("latin1", "latin-1", "utf-8", "utf8"):
        raise UnsafePickleError(f"refuses _codecs.encode with encoding {encoding!r}")
    return text.encode(encoding)


_ALLOWED: dict[tuple[str, str], Any] = {
    ("chumpy.ch", "Ch"): _ChumpyArray,
    ("chumpy", "Ch"): _ChumpyArray,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    ("scipy.sparse.csc", "csc_matrix"): _CscMatrix,
    ("scipy.sparse._csc", "csc_matrix"): _CscMatrix,
    ("scipy.sparse.csr", "csr_matrix"): _CsrMatrix,
    ("scipy.sparse._csr", "csr_matrix"): _CsrMatrix,
    ("__builtin__", "set"): set,
    ("builtins", "set"): set,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("_codecs", "encode"): _codecs_encode,
    ("copy_reg", "_reconstructor"): _reconstructor,
    ("copyreg", "_reconstructor"): _reconstructor,
}


class _ArrayUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, source: str) -> None:
        super().__init__(file, encoding="latin1")
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key not in _ALLOWED:
            raise UnsafePickleError(
                f"{self._source}: refuses to load global '{module}.{name}' "
                "(only numpy, scipy.sparse and chumpy array types are allowed)"
            )
        return _ALLOWED[key]

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: persistent ids are not allowed in model files")


def to_plain(obj: Any) -> Any:
    """Replace array shims by numpy arrays / scipy matrices, recursively in dicts and lists."""
    if isinstance(obj, _ChumpyArray):
        return obj.to_numpy()
    if isinstance(obj, _CscMatrix):
        return obj.to_scipy()
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_plain(v) for v in obj)
    return obj


def load_array_pickle(data: bytes, source: str) -> Any:
    """Unpickle ``data`` allowing only array globals; ``source`` names the file in errors.

    Chumpy arrays become ``numpy.ndarray`` and sparse matrices ``scipy.sparse`` matrices.
    Any other global raises :class:`UnsafePickleError` before it can be called.
    """
    return to_plain(_ArrayUnpickler(io.BytesIO(data), source).load())
