"""The README's Python examples run as a user runs them: copied out of README.md verbatim and
executed in a fresh interpreter (float32, without x64), with checks of what their comments
state appended."""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


_CHECKS = """
import numpy as np
assert not jax.config.jax_enable_x64
assert out.vertices.shape == (model.num_vertices, 3) and out.joints.shape == (127, 3)
assert out.full_pose.shape == (165,)
assert J.shape == (127, 3, 10) and np.all(np.isfinite(J)) and np.abs(J).max() > 0
assert res["joints"].shape == (4, 127, 3) and res["body_pose"].shape == (4, 63)
assert res["vertices"].shape == (4, model.num_vertices, 3)
assert res["stage_losses"].shape == (4, 6) and np.all(np.isfinite(res["stage_losses"]))
assert res["vertices"].dtype == np.float32
print("README example ok")
"""


def test_readme_python_api_example_runs(tmp_path: pathlib.Path) -> None:
    """The "Python API" example: the forward pass, a Jacobian, and a fit of four synthetic
    persons through the public API (the default options but ``max_iters=30``)."""
    blocks = _python_blocks()
    assert len(blocks) == 2 and "jsmplx.fit(" in blocks[0]
    script = tmp_path / "example.py"
    script.write_text(blocks[0] + _CHECKS)
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=900)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "README example ok" in proc.stdout


def test_readme_engine_example_builds_an_engine() -> None:
    """The "Your own fitting engine" example. Its command-line call needs a data folder, so it
    is not run here (tests/test_cli.py plugs engines into the command line the same way); its
    engine class is: built from the options the command line passes, it is a
    :class:`jsmplx.FitEngine` wrapping the SMPLify-X engine. Every ``jsmplx.`` name the
    example uses is public."""
    import jsmplx

    block = _python_blocks()[1]
    compile(block, "README.md", "exec")
    names = set(re.findall(r"jsmplx\.(\w+)", block))
    assert {"EngineOptions", "make_engine", "Batch", "main", "run_fit"} <= names
    assert all(n in jsmplx.__all__ for n in names), names - set(jsmplx.__all__)
    scope: dict = {}
    exec(block.split("# the command line", 1)[0], scope)  # the imports and the class
    options = jsmplx.EngineOptions(config=jsmplx.FitConfig(), gender="neutral", model_folder=None,
                                   vposer_ckpt=None, num_targets=118, batch_size=2)  # fmt: skip
    engine = scope["Engine"](options)
    assert isinstance(engine, jsmplx.FitEngine)
    assert isinstance(engine.inner, jsmplx.SMPLifyXEngine)
