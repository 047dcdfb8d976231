"""The notebooks in notebooks/ run end to end (nbclient, a fresh python3 kernel each) on tiny data.

Besides raising on any failing cell, each notebook must print what its steps produce, and no
`svflash: error` may appear outside the cells tagged ``expected-error``.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[2] / "notebooks"
EXPECTED = {
    "quickstart.ipynb": ["wrote a synthetic capture", "rendered 12 views", "report.html", "model.glb"],
    "writing_a_plugin.ipynb": ["'deterministic': 'passed'", "blend_demo runtime",
                               "{'name': 'blend_demo', 'blend': 0.25}", "normals.blend=2.0 is out of range"],
    "basis_ablation.ipynb": ["3 jobs (0 without metrics)", "test RMSE against brdf.num_basis", "image/png"],
}


def cell_text(cell) -> str:
    parts = []
    for output in cell.get("outputs", []):
        parts.append(output.get("text", ""))
        for kind, value in output.get("data", {}).items():
            parts.append(kind if kind.startswith("image/") else str(value))
    return "\n".join(parts)


def test_every_notebook_is_checked():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_notebook_runs(name, tmp_path):
    import nbformat
    from nbclient import NotebookClient

    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    os.environ.setdefault("SVFLASH_GL", "osmesa")  # the kernel inherits the environment
    NotebookClient(notebook, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    text = "\n".join(cell_text(cell) for cell in code)
    spaced = " ".join(text.split(" "))
    for expected in EXPECTED[name]:
        assert expected in text or expected in " ".join(part for part in spaced.split(" ") if part), \
            f"{name}: no {expected!r} in the outputs"
    for cell in code:
        if "expected-error" not in cell.metadata.get("tags", []):
            assert "svflash: error" not in cell_text(cell), cell.source
