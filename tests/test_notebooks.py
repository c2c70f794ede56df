"""The notebooks of ``notebooks/`` execute top to bottom (small sizes) and are stored without
outputs. Executed with nbclient in a fresh kernel of this interpreter, cwd = notebooks/."""

from __future__ import annotations

import pathlib
import re

import nbformat
import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
TIMEOUT_S = 600  # per cell; each notebook is sized to run in about two minutes on 2 cores


def test_notebooks_are_present_and_stripped() -> None:
    assert [p.name[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04"]
    for p in NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, (
                    f"{p.name}: outputs not stripped"
                )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path: pathlib.Path) -> None:
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()  # fmt: skip
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"
    ]
    assert not errors


ROOT = pathlib.Path(__file__).resolve().parents[1]
_PRIVATE = re.compile(
    r"(?:from|import)\s+jsmplx(?:\.\w+)*\._\w+|from\s+jsmplx(?:\.\w+)*\s+import\s+_"
)


def test_notebooks_readme_and_benchmarks_use_only_the_public_api() -> None:
    # What a notebook, a benchmark or a README example needs, a user needs: no private imports.
    files = [*NOTEBOOKS, ROOT / "README.md", *sorted((ROOT / "benchmarks").glob("*.py"))]
    found = []
    for p in files:
        text = p.read_text()
        if p.suffix == ".ipynb":
            nb = nbformat.reads(text, as_version=4)
            text = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
        found += [f"{p.name}: {m.group(0)}" for m in _PRIVATE.finditer(text)]
    assert not found, found
    assert _PRIVATE.search("from jsmplx._fit import fit") and _PRIVATE.search(
        "from jsmplx.collision._bvh import x"
    )  # the pattern does catch private imports


def test_readme_lists_jsmplx_all() -> None:
    import jsmplx

    text = (ROOT / "README.md").read_text()
    section = text.split("### The public API (`jsmplx.__all__`)", 1)[1].split("\n## ", 1)[0]
    listed = set(re.findall(r"`(\w+)`", section.split("\n- ", 1)[1]))
    assert listed == set(jsmplx.__all__)
    assert all(hasattr(jsmplx, n) for n in jsmplx.__all__)
    assert len(jsmplx.__all__) == len(set(jsmplx.__all__))
