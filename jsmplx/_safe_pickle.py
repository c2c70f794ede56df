"""Restricted unpicklers for the array pickles of the ecosystem (models, GMM, segmentation).

Old ``.pkl`` model files hold ``chumpy.Ch`` arrays and scipy sparse matrices pickled with
protocol 2; SMPLify's ``gmm_08.pkl`` may be an old sklearn object; the reference's part
segmentation is a dict of arrays. One reader serves them all: it resolves only numpy array
globals plus, per file kind, a few class names mapped to inert attribute holders (never
importing chumpy or sklearn), and refuses every other global before anything runs.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy._core import multiarray as _multiarray

__all__ = [
    "UnsafePickleError",
    "AttributeShim",
    "ARRAY_GLOBALS",
    "MODEL_GLOBALS",
    "restricted_load",
    "load_array_pickle",
    "to_plain",
]


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle names a global outside the allowed array types."""


class AttributeShim:
    """Inert stand-in for a pickled class: keeps the pickled state, runs nothing."""

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        self.state = state
        if isinstance(state, dict):
            self.__dict__.update({k: v for k, v in state.items() if isinstance(k, str)})


class _ChumpyArray(AttributeShim):
    """``chumpy.ch.Ch``: the array is ``state['x']``."""

    def to_numpy(self) -> np.ndarray:
        if isinstance(self.state, Mapping) and "x" in self.state:
            return np.asarray(self.state["x"])
        raise pickle.UnpicklingError("chumpy array without an 'x' field")


class _SparseMatrix(AttributeShim):
    """``scipy.sparse`` CSC / CSR matrix, rebuilt from data / indices / indptr / shape."""

    kind: str = "csc_matrix"

    def to_scipy(self) -> Any:
        import scipy.sparse  # here: importing it costs every process 0.1 s

        s = self.state
        if not isinstance(s, Mapping) or not {"data", "indices", "indptr"} <= set(s):
            raise pickle.UnpicklingError("sparse matrix without data/indices/indptr")
        shape = tuple(int(n) for n in s.get("_shape", s.get("shape")))
        arrays = (np.asarray(s["data"]), np.asarray(s["indices"]), np.asarray(s["indptr"]))
        return getattr(scipy.sparse, self.kind)(arrays, shape=shape)


class _CsrMatrix(_SparseMatrix):
    kind = "csr_matrix"


def _reconstructor(cls: type, base: type, state: Any) -> Any:
    """Safe ``copy_reg._reconstructor``: only for shims on ``object`` and numpy arrays."""
    if isinstance(cls, type) and issubclass(cls, AttributeShim) and base is object:
        return object.__new__(cls)
    if cls in (np.ndarray, np.dtype, set) and base in (object, np.ndarray, set):
        return base.__new__(cls) if base is object else base.__new__(cls, state)
    raise UnsafePickleError(f"refuses copy_reg._reconstructor for {cls!r}")


def _codecs_encode(text: str, encoding: str = "utf-8") -> bytes:
    if encoding.lower().replace("-", "") not in ("latin1", "utf8", "iso88591"):
        raise UnsafePickleError(f"refuses _codecs.encode with encoding {encoding!r}")
    return text.encode(encoding)


#: Globals that plain numpy arrays (and sets, bytes in protocol 2) need.
ARRAY_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    ("__builtin__", "set"): set,
    ("builtins", "set"): set,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("_codecs", "encode"): _codecs_encode,
    ("copy_reg", "_reconstructor"): _reconstructor,
    ("copyreg", "_reconstructor"): _reconstructor,
}

#: Model files add chumpy arrays and scipy sparse matrices (REFERENCE §1).
MODEL_GLOBALS: dict[tuple[str, str], Any] = {
    **ARRAY_GLOBALS,
    ("chumpy.ch", "Ch"): _ChumpyArray,
    ("chumpy", "Ch"): _ChumpyArray,
    ("scipy.sparse.csc", "csc_matrix"): _SparseMatrix,
    ("scipy.sparse._csc", "csc_matrix"): _SparseMatrix,
    ("scipy.sparse.csr", "csr_matrix"): _CsrMatrix,
    ("scipy.sparse._csr", "csr_matrix"): _CsrMatrix,
}


class _Restricted(pickle.Unpickler):
    def __init__(
        self,
        file: io.BufferedIOBase,
        source: str,
        allowed: Mapping[tuple[str, str], Any],
        resolve: Callable[[str, str], Any] | None,
        error: type[pickle.UnpicklingError],
    ) -> None:
        super().__init__(file, encoding="latin1")
        self._source, self._allowed, self._resolve, self._error = source, allowed, resolve, error

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._allowed:
            return self._allowed[(module, name)]
        found = self._resolve(module, name) if self._resolve else None
        if found is not None:
            return found
        raise self._error(
            f"{self._source}: refuses to load global '{module}.{name}' "
            "(only array types are allowed)"
        )

    def persistent_load(self, pid: Any) -> Any:
        raise self._error(f"{self._source}: persistent ids are not allowed in this file")


def restricted_load(
    data: bytes,
    source: str,
    *,
    allowed: Mapping[tuple[str, str], Any] = ARRAY_GLOBALS,
    resolve: Callable[[str, str], Any] | None = None,
    error: type[pickle.UnpicklingError] = UnsafePickleError,
) -> Any:
    """Unpickle ``data`` resolving only ``allowed`` globals (and what ``resolve`` maps to a
    non-None object); anything else raises ``error`` naming ``source`` and the global."""
    return _Restricted(io.BytesIO(data), source, allowed, resolve, error).load()


def to_plain(obj: Any) -> Any:
    """Replace array shims by numpy arrays / scipy matrices, recursively in dicts and lists."""
    if isinstance(obj, _ChumpyArray):
        return obj.to_numpy()
    if isinstance(obj, _SparseMatrix):
        return obj.to_scipy()
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_plain(v) for v in obj)
    return obj


def load_array_pickle(data: bytes, source: str) -> Any:
    """Unpickle a body-model file: chumpy arrays become ``numpy.ndarray``, sparse matrices
    ``scipy.sparse`` matrices; any other global raises :class:`UnsafePickleError`."""
    return to_plain(restricted_load(data, source, allowed=MODEL_GLOBALS))
