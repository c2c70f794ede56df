"""Parsers of the benchmark scripts (what a recorded command line means)."""

from __future__ import annotations

import pytest

import jsmplx
from benchmarks.convergence import _parse_config
from benchmarks.hypotheses import _option_value


def test_convergence_config_fields():
    d = jsmplx.FitOptions()
    it, cm = d.max_iters, d.carry_memory
    assert _parse_config("60:30") == (60, 30, 2, None, it, cm)
    assert _parse_config("1000:100:4") == (1000, 100, 4, None, it, cm)
    assert _parse_config("60:30:2:p3") == (60, 30, 2, 3, it, cm)
    assert _parse_config("60:30:2:m100") == (60, 30, 2, None, 100, cm)
    assert _parse_config("60:30:m100:p0") == (60, 30, 2, 0, 100, cm)
    assert _parse_config("60:30:2:c0") == (60, 30, 2, None, it, False)
    assert _parse_config("60:30:c1:m100") == (60, 30, 2, None, 100, True)
    for bad in ("60", "60:30:2:1", "60:p3:30", "60:30:p3:p4", "60:30:mx", "60:30:c0:c1",
                "60:c0:30", "60:30:c2", "60:30:c"):
        with pytest.raises(ValueError):
            _parse_config(bad)


def test_hypotheses_baseline_option():
    """``--baseline-option NAME=VALUE``: a FitOptions field and its value (bool, int, float,
    none); an unknown field stops the benchmark with its name."""
    assert _option_value("pipeline_stages=false") == ("pipeline_stages", False)
    assert _option_value("carry_memory=True") == ("carry_memory", True)
    assert _option_value("max_iters=100") == ("max_iters", 100)
    assert _option_value("rtol=5e-3") == ("rtol", 0.005)
    assert _option_value("precondition=none") == ("precondition", None)
    with pytest.raises(SystemExit, match="'pipeline' is not a FitOptions field"):
        _option_value("pipeline=false")


_FAULTS_SCRIPT = """
import sys, numpy as np
from benchmarks.forward import page_faults
n = 64 * 2**20
np._core.multiarray._set_madvise_hugepage(False)
print(*page_faults(lambda: np.ones(n // 8).sum(), calls=3))
"""


def test_page_faults_counts_fresh_pages():
    """A call that touches a fresh 64 MB block each time (above glibc's mmap threshold, so the
    kernel hands out zeroed pages again at every call) shows one fault per 4 KB page, unless
    huge pages back the block (glibc's hugetlb tunable, or the kernel's THP mode
    "always": fewer). numpy's own huge-page advice is switched off for the check. Measured in
    a fresh interpreter: in a test worker after 20 minutes of other tests the block once came
    from memory the process had already touched (0 faults in ``make test``; not reproduced on
    its own), so the allocator's history must not be the test's."""
    import os
    import pathlib
    import subprocess
    import sys

    from benchmarks._common import malloc_setting

    root = pathlib.Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _FAULTS_SCRIPT], capture_output=True,
                          text=True, cwd=root, timeout=300, check=True)  # fmt: skip
    faults, system_s, wall_s = (float(x) for x in proc.stdout.split()[-3:])
    pages = 64 * 2**20 / 4096
    thp = malloc_setting().rsplit("THP ", 1)[-1]
    if thp == "always":  # the kernel may back any large block with huge pages
        assert 0 < faults <= 1.1 * pages
    elif "hugetlb" in os.environ.get("GLIBC_TUNABLES", "") and thp == "madvise":
        assert 0 < faults < 0.1 * pages
    else:
        assert 0.95 * pages <= faults <= 1.1 * pages
    assert system_s >= 0.0 and wall_s > 0.0
    assert malloc_setting().startswith("GLIBC_TUNABLES=")


def test_scale_baseline_python_needs_the_small_job(capsys, monkeypatch):
    """``--baseline-python`` only means something for the small job's baseline pair, and not
    beside ``--baseline-tree``: elsewhere it would be ignored, so the benchmark refuses it
    before writing any frame."""
    from benchmarks import scale

    def no_frames(*args, **kwargs):
        raise AssertionError("the benchmark started")

    monkeypatch.setattr(scale, "write_base", no_frames)
    main = scale.main
    both = ["--small-job", "8", "--baseline-python", "p", "--baseline-tree", "t"]
    for argv in (["--baseline-python", "/usr/bin/python3"], both):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert "--baseline-python goes with --small-job" in capsys.readouterr().err
