"""Choices that depend on the device the programs run on, in one place.

Each choice is taken from ``jax.default_backend()`` (``"cpu"``, ``"gpu"`` / ``"cuda"`` /
``"rocm"``, ``"tpu"``) when it is first needed, so the same code is fast on every backend:

* how the per-mesh collision detection is batched over the rows of a fit: ``"map"`` (one mesh
  after the other, :func:`jax.lax.map`) or ``"vmap"`` (all meshes at once). On XLA:CPU the
  batched gathers of a vmapped traversal are slower than a loop (benchmarks/RESULTS.md,
  "Collision"); an accelerator runs the batched form in parallel;
* how many intersecting triangle pairs are kept per mesh;
* the default number of persons per compiled batch (a CPU is saturated by a few rows, an
  accelerator needs hundreds to fill).

The environment variable ``JSMPLX_COLLISION_BATCHING`` (``map`` or ``vmap``) overrides the
first choice, for benchmarks that compare both forms on one device.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = [
    "BackendChoices",
    "backend_choices",
    "collision_batching",
    "collision_capacity",
    "default_batch_size",
]

_ACCELERATORS = ("gpu", "cuda", "rocm", "tpu")


@dataclass(frozen=True)
class BackendChoices:
    """The backend-specific settings of one backend (see the module docstring)."""

    backend: str
    collision_batching: str
    collision_capacity: int
    batch_size: int


_CPU = BackendChoices("cpu", "map", 2048, 8)
_ACCEL = BackendChoices("gpu", "vmap", 2048, 256)


def backend_choices(backend: str | None = None) -> BackendChoices:
    """The settings for ``backend`` (default: ``jax.default_backend()``); unknown platforms get
    the CPU settings. ``JSMPLX_COLLISION_BATCHING`` overrides the batching form."""
    if backend is None:
        import jax

        backend = jax.default_backend()
    name = backend.lower()
    base = _ACCEL if name in _ACCELERATORS else _CPU
    choices = BackendChoices(
        name, base.collision_batching, base.collision_capacity, base.batch_size
    )
    override = os.environ.get("JSMPLX_COLLISION_BATCHING", "").strip().lower()
    if override:
        if override not in ("map", "vmap"):
            raise ValueError(f"JSMPLX_COLLISION_BATCHING={override!r}: expected 'map' or 'vmap'")
        choices = BackendChoices(name, override, choices.collision_capacity, choices.batch_size)
    return choices


def collision_batching(backend: str | None = None) -> str:
    """``"map"`` or ``"vmap"``: how detection is batched over the rows of a fit."""
    return backend_choices(backend).collision_batching


def collision_capacity(backend: str | None = None) -> int:
    """Intersecting triangle pairs kept per mesh and detection (the reference keeps up to 128
    per triangle; a fitted body rarely has more than a few hundred pairs in all)."""
    return backend_choices(backend).collision_capacity


def default_batch_size(backend: str | None = None) -> int:
    """Persons per compiled batch when neither the command line nor a config file sets it."""
    return backend_choices(backend).batch_size
