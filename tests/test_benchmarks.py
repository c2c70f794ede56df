"""Parsers of the benchmark scripts (what a recorded command line means)."""

from __future__ import annotations

import pytest

import jsmplx
from benchmarks.convergence import _parse_config


def test_convergence_config_fields():
    default_iters = jsmplx.FitOptions().max_iters
    assert _parse_config("60:30") == (60, 30, 2, None, default_iters)
    assert _parse_config("1000:100:4") == (1000, 100, 4, None, default_iters)
    assert _parse_config("60:30:2:p3") == (60, 30, 2, 3, default_iters)
    assert _parse_config("60:30:2:m100") == (60, 30, 2, None, 100)
    assert _parse_config("60:30:m100:p0") == (60, 30, 2, 0, 100)
    for bad in ("60", "60:30:2:1", "60:p3:30", "60:30:p3:p4", "60:30:mx"):
        with pytest.raises(ValueError):
            _parse_config(bad)
