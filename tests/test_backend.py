"""Backend-specific choices (jsmplx._backend) and the accelerator benchmark's CPU check.

The two detection forms that the backend chooses between must find the same colliding pairs
(the ``lax.map`` form is the oracle of the ``vmap`` form), and ``benchmarks/gpu.py --quick``
must run end to end on the CPU.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmplx
from jsmplx import collision as C
from jsmplx._fit import SelfCollision
from jsmplx.collision._demo_body import demo_body

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_choices_follow_the_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("JSMPLX_COLLISION_BATCHING", raising=False)
    cpu, gpu = jsmplx.backend_choices("cpu"), jsmplx.backend_choices("cuda")
    assert (cpu.collision_batching, cpu.batch_size) == ("map", 8)
    assert (gpu.collision_batching, gpu.batch_size) == ("vmap", 256)
    assert jsmplx.backend_choices().backend == jax.default_backend()
    monkeypatch.setenv("JSMPLX_COLLISION_BATCHING", "vmap")
    assert jsmplx.backend_choices("cpu").collision_batching == "vmap"
    monkeypatch.setenv("JSMPLX_COLLISION_BATCHING", "loop")
    with pytest.raises(ValueError, match="JSMPLX_COLLISION_BATCHING"):
        jsmplx.backend_choices()


def test_cpu_device_count_is_a_power_of_two_that_divides_the_cpu_batch() -> None:
    counts = [jsmplx.cpu_device_count(c) for c in (0, 1, 2, 3, 4, 6, 8, 12, 16, 64)]
    assert counts == [1, 1, 2, 2, 4, 4, 8, 8, 8, 8]
    assert all(jsmplx.backend_choices("cpu").batch_size % n == 0 for n in counts)
    assert 1 <= jsmplx.cpu_device_count() <= max(1, os.cpu_count() or 1)


@pytest.mark.parametrize("fixed_tree", [False, True])
def test_vmap_detection_equals_map(monkeypatch: pytest.MonkeyPatch, fixed_tree: bool) -> None:
    v, f, parts = demo_body(arm_flex=2.2, torso_subdiv=2, head_subdiv=1, limb_subdiv=1)
    v0 = demo_body(arm_flex=0.0, torso_subdiv=2, head_subdiv=1, limb_subdiv=1)[0]
    parents = np.asarray(C.SMPLX_PARENTS)
    sc = SelfCollision(
        faces=jnp.asarray(f, jnp.int32),
        face_parts=jnp.asarray(parts, jnp.int32),
        part_parents=jnp.asarray(parents, jnp.int32),
        tree=C.leaf_tree(f, v0, parts, parents) if fixed_tree else None,
        max_collisions=512,
        max_pairs=4096,
        max_candidates=2048,
    )
    rng = np.random.default_rng(0)
    verts = jnp.asarray(v[None] + 0.01 * rng.standard_normal((3, *v.shape)), jnp.float32)
    out = {}
    for form in ("map", "vmap"):
        monkeypatch.setenv("JSMPLX_COLLISION_BATCHING", form)
        out[form] = jax.jit(jax.vmap(sc.detect))(verts)  # traced anew: the form is read then
    pairs_m, count_m, over_m = (np.asarray(x) for x in out["map"])
    pairs_v, count_v, over_v = (np.asarray(x) for x in out["vmap"])
    assert count_m.min() > 0 and not over_m.any()  # the flexed arm touches the torso
    np.testing.assert_array_equal(count_v, count_m)
    np.testing.assert_array_equal(over_v, over_m)
    for b in range(3):
        n = int(count_m[b])
        assert {tuple(p) for p in pairs_v[b, :n]} == {tuple(p) for p in pairs_m[b, :n]}


def test_gpu_benchmark_quick_runs_on_cpu() -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("JAX_ENABLE_X64", None)
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.gpu", "--quick", "--no-record", "--batching", "vmap"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [ln for ln in proc.stdout.splitlines() if ln.startswith("| ")]
    assert any(r.startswith("| collision (vmap) | 2 |") for r in rows), proc.stdout
