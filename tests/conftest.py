"""Test configuration: float64 available for finite differences; golden data must exist."""

from __future__ import annotations

import pathlib

import jax
import pytest

jax.config.update("jax_enable_x64", True)

ROOT = pathlib.Path(__file__).resolve().parents[1]
GOLDEN = ROOT.parent / "shared" / "golden"


@pytest.fixture(scope="session")
def golden() -> pathlib.Path:
    """Folder of the PyTorch golden outputs; a missing folder is an error, never a skip."""
    if not GOLDEN.is_dir():
        raise FileNotFoundError(f"golden data folder {GOLDEN} is missing")
    return GOLDEN
