"""Test configuration: float64 available for finite differences; the golden data sets.

Two sets of outputs of the published PyTorch packages (see each folder's README):

- ``tests/golden``: the compact set (128-vertex model, 48-unit VPoser), part of the repository,
  so that a clone tests itself. A missing folder is an error, never a skip.
- ``../shared/golden``: the official-size set (2,000 vertices, 512-unit VPoser). The golden
  match tests run on it in addition when it is present, and are reported as skipped, with the
  reason, when it is not.
"""

from __future__ import annotations

import pathlib

import jax
import pytest

jax.config.update("jax_enable_x64", True)

ROOT = pathlib.Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
GOLDEN_FULL = ROOT.parent / "shared" / "golden"


@pytest.fixture(scope="session")
def golden() -> pathlib.Path:
    """The compact golden set shipped with the tests (always present)."""
    if not GOLDEN.is_dir():
        raise FileNotFoundError(f"golden data folder {GOLDEN} is missing")
    return GOLDEN


@pytest.fixture(scope="module", params=["compact", "official-size"])
def golden_set(request: pytest.FixtureRequest) -> pathlib.Path:
    """Each golden set in turn: the compact one, then the official-size one where present."""
    if request.param == "compact":
        return request.getfixturevalue("golden")
    if not GOLDEN_FULL.is_dir():
        pytest.skip(f"official-size golden set not present at {GOLDEN_FULL}")
    return GOLDEN_FULL
