"""Serialised fit programs (``jax.export``), so that a later process skips tracing.

JAX's persistent compilation cache skips the XLA compilation of a program a second process
asks for again, but not the tracing and lowering of the Python code that produces it: about
6 s for the fit program on the 2-core CPU, a large part of a small job. With a folder set by
:func:`set_cache_dir` (the command line sets ``$JSMPLX_CACHE/export`` next to its compile
cache), :func:`call_fit_program` serialises the exported fit program of one call shape and
later processes deserialise it (milliseconds) instead of tracing it again.

A file is named by a SHA-256 digest of everything the program depends on: the source of every
``jsmplx`` module, the JAX and jaxlib versions, the backend, device kind and count, the JAX
settings that change a traced program (x64, default matmul precision), the backend choices
of :mod:`jsmplx._backend` (collision batching, which ``JSMPLX_COLLISION_BATCHING`` can
override), the fit options, the tree structure of the inputs with their static fields (model
counts, collision capacities, prior kind, …) and the shapes and dtypes of the array inputs.
Array values are inputs of the program, not part of it. A failure to export, write or read falls
back to the traced program (a file that cannot be read is replaced); an error of the fit
itself is raised.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
import tempfile
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jaxlib
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import _backend

__all__ = ["set_cache_dir", "cache_dir", "call_fit_program", "replicate", "source_digest"]

_DIR: pathlib.Path | None = None
_LOADED: dict[str, Any] = {}  # digest -> deserialised program, for this process


def set_cache_dir(path: str | os.PathLike[str] | None) -> None:
    """Keep serialised fit programs in ``path`` (``None``: do not serialise)."""
    global _DIR
    _DIR = None if path is None else pathlib.Path(path)


def cache_dir() -> pathlib.Path | None:
    """The folder of serialised fit programs, or ``None`` when off."""
    return _DIR


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 of the source of every module of the installed ``jsmplx`` package."""
    root = pathlib.Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _result_tree(res: Any) -> dict[str, Any]:
    """A :class:`jsmplx._fit.FitResult` as nested dicts (serialisable output tree)."""
    out = {k: getattr(res, k) for k in type(res).__dataclass_fields__}
    var = res.variables
    out["variables"] = {k: getattr(var, k) for k in type(var).__dataclass_fields__}
    return out


def _result_from_tree(tree: dict[str, Any]) -> Any:
    from ._fit import FitResult
    from ._objective import FitVariables

    rest = {k: v for k, v in tree.items() if k != "variables"}
    return FitResult(variables=FitVariables(**tree["variables"]), **rest)


def replicate(tree: Any, devices: Sequence[Any]) -> Any:
    """The array leaves of ``tree`` (a fit's model, prior, schedule and hypotheses: 218 MB for
    the embedded body with collision) copied to every device of ``devices`` once, for all the
    chunks of a fit. Passed unreplicated, they were copied again at every call of the sharded
    program: about 0.1 s a call on two host devices (RESULTS.md, "Shared inputs copied once
    per fit"). One device: ``tree`` unchanged."""
    if len(devices) < 2:
        return tree
    rep = NamedSharding(Mesh(np.asarray(devices), ("batch",)), PartitionSpec())
    shared, static = eqx.partition(tree, eqx.is_array)
    return eqx.combine(jax.device_put(shared, rep), static)


def call_fit_program(
    problem: Any, schedule: Any, data: Any, hyp: Any, opts: Any, devices: Sequence[Any]
) -> Any:
    """:func:`jsmplx._fit.fit_persons` of one chunk per device (``shard_map`` over the devices
    when there are several, :func:`jsmplx._fit._over_devices`), through a serialised program
    when :func:`cache_dir` is set: loaded from the folder when present, else exported, written
    atomically, then called. The result is the same :class:`jsmplx._fit.FitResult` (the same
    compiled computation). Only a failure to build, export, write or read the program falls
    back to the traced one; an error of the fit itself (out of memory, for example) is raised,
    not run a second time."""
    from ._fit import _fit_persons_sharded, fit_persons

    mesh = Mesh(np.asarray(devices), ("batch",)) if len(devices) > 1 else None
    if mesh is not None:
        data = jax.device_put(data, NamedSharding(mesh, PartitionSpec("batch")))
    if _DIR is not None:
        try:
            exp, args = _program(problem, schedule, data, hyp, opts, devices, mesh)
        except Exception:  # noqa: BLE001 - serialisation is an optimisation: trace instead
            exp = None
        if exp is not None:
            return _result_from_tree(exp.call(*args))
    if mesh is not None:
        return _fit_persons_sharded(problem, schedule, data, hyp, opts, mesh)
    return fit_persons(problem, schedule, data, hyp, opts)


def _program(
    problem: Any, schedule: Any, data: Any, hyp: Any, opts: Any, devices: Sequence[Any],
    mesh: Mesh | None,
) -> tuple[Any, tuple[list[Any], list[Any]]]:  # fmt: skip
    """The exported fit program of this call shape (from this process, the folder, or a new
    export written there) and its flat arguments ``(shared leaves, data leaves)``."""
    from ._fit import _over_devices, fit_persons

    shared, static = eqx.partition((problem, schedule, hyp), eqx.is_array)
    s_leaves, s_tree = jax.tree_util.tree_flatten(shared)
    d_leaves, d_tree = jax.tree_util.tree_flatten(data)
    s_static, s_static_tree = jax.tree_util.tree_flatten(static)
    dev = devices[0]
    h = hashlib.sha256()
    for part in (
        source_digest(), jax.__version__, jaxlib.__version__, dev.platform,
        jax.config.jax_enable_x64, jax.config.jax_default_matmul_precision,
        repr(_backend.backend_choices()),
        getattr(dev, "device_kind", ""), len(devices), repr(opts), repr(s_tree),
        repr(s_static_tree), repr(s_static), repr(d_tree),
        [(tuple(np.shape(x)), str(x.dtype)) for x in s_leaves + d_leaves],
    ):  # fmt: skip
        h.update(repr(part).encode())
        h.update(b"\0")
    digest = h.hexdigest()
    path = _DIR / f"fit-{digest[:32]}.jaxexport"  # type: ignore[operator]

    def body(s: list[Any], d: list[Any]) -> dict[str, Any]:
        pr, sc, hy = eqx.combine(jax.tree_util.tree_unflatten(s_tree, s), static)
        return _result_tree(fit_persons(pr, sc, jax.tree_util.tree_unflatten(d_tree, d), hy, opts))

    if mesh is None:
        fn, rep, dyn = body, None, None
    else:
        fn = _over_devices(body, mesh)
        rep = NamedSharding(mesh, PartitionSpec())
        dyn = NamedSharding(mesh, PartitionSpec("batch"))
    # the shared leaves come replicated from jsmplx._fit.fit (:func:`replicate`); others are put
    args = ([x if rep is None or getattr(x, "sharding", None) == rep else jax.device_put(x, rep)
             for x in s_leaves], d_leaves)  # fmt: skip
    exp = _LOADED.get(digest)
    if exp is None and path.is_file():
        try:
            exp = jax.export.deserialize(bytearray(path.read_bytes()))
        except Exception:  # noqa: BLE001 - unreadable (truncated, other version): redo
            exp = None
    if exp is None:
        jitted = jax.jit(fn) if mesh is None else jax.jit(fn, in_shardings=(rep, dyn))
        specs = tuple([jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=sh) for x in leaves]
                      for leaves, sh in zip(args, (rep, dyn), strict=True))  # fmt: skip
        exp = jax.export.export(jitted)(*specs)
        _write_atomic(path, bytes(exp.serialize()))
    _LOADED[digest] = exp
    return exp, args


def _write_atomic(path: pathlib.Path, blob: bytes) -> None:
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".jaxexport")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except OSError:  # a read-only cache: the program still runs, it is traced again next time
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
