"""Choices that depend on the device the programs run on, in one place.

Each choice is taken from ``jax.default_backend()`` (``"cpu"``, ``"gpu"`` / ``"cuda"`` /
``"rocm"``, ``"tpu"``) when it is first needed, so the same code is fast on every backend:

* how the per-mesh collision detection is batched over the rows of a fit: ``"map"`` (one mesh
  after the other, :func:`jax.lax.map`) or ``"vmap"`` (all meshes at once). On XLA:CPU the
  batched gathers of a vmapped traversal are slower than a loop (benchmarks/RESULTS.md,
  "Collision"); an accelerator runs the batched form in parallel;
* how many intersecting triangle pairs are kept per mesh;
* the default number of persons per compiled batch (a CPU is saturated by a few rows, an
  accelerator needs hundreds to fill);
* how many host devices the command line splits a CPU into (:func:`cpu_device_count`): a
  one-person fit program does not keep several cores busy, so ``jsmplx fit`` splits the CPU
  into XLA:CPU host devices and :func:`jsmplx._fit.fit` runs one person per device at once.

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
    "cpu_device_count",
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


# Pair capacity: 256 on every backend, the value of every fit measured in benchmarks/RESULTS.md.
# The command line had 2048 until 2026-12-22: the penalty is evaluated on every slot, so its fits
# took 1.5-1.7x as long per person as jsmplx.fit's with 256 ("Shared inputs copied once per fit,
# and the command line's pair capacity"), while at most max_vertices = 512 distinct corner
# vertices are posed for the penalty, so the extra slots held few pairs that were kept.
_CPU = BackendChoices("cpu", "map", 256, 8)
_ACCEL = BackendChoices("gpu", "vmap", 256, 256)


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
    per triangle; a fitted body rarely has more than a few hundred pairs in all): the default
    of :func:`jsmplx.self_collision`, so ``jsmplx fit`` and :func:`jsmplx.fit` fit the same
    problem."""
    return backend_choices(backend).collision_capacity


def default_batch_size(backend: str | None = None) -> int:
    """Persons per compiled batch when neither the command line nor a config file sets it."""
    return backend_choices(backend).batch_size


def cpu_device_count(cores: int | None = None) -> int:
    """Host devices for ``jsmplx fit`` on a CPU: the largest power of two ≤ min(cores, 8).

    ``cores`` defaults to the cores this process may run on. A one-person fit program keeps
    about one core busy, so each device fits its own person at the same time. Measured on the
    2-core CPU (benchmarks/RESULTS.md, "Hypotheses: time per person (time only)"), seconds per
    person with the default search and collision, two runs: 1.29 / 1.13 on one device,
    0.66 / 0.58 on two, 0.60 / 0.62 on four (two devices per core: no gain beyond the noise).
    A power of two divides the CPU default batch of 8 persons, so no device fits padding."""
    if cores is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):  # not on Linux
            cores = os.cpu_count() or 1
    n = 1
    while n * 2 <= min(max(1, int(cores)), 8):
        n *= 2
    return n
