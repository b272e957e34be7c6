"""The example notebooks (examples/): stored without outputs, and each runs from top to bottom in a real
Jupyter kernel (nbclient), as a user opens it beside the project's graphs."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "examples").glob("*.ipynb"))


def test_there_are_notebooks_and_they_are_stored_without_outputs():
    import nbformat

    assert [p.name for p in NOTEBOOKS] == ["compose_variants.ipynb", "own_data.ipynb"]
    for path in NOTEBOOKS:
        notebook = nbformat.read(path, as_version=4)
        nbformat.validate(notebook)
        code = [c for c in notebook.cells if c.cell_type == "code"]
        assert code and all(not c.outputs and c.execution_count is None for c in code), f"{path.name}: strip its outputs"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_a_notebook_runs_from_top_to_bottom(path, tmp_path, monkeypatch):
    import nbclient
    import nbformat

    # the suite's own settings are not a user's (its toy stages, its out root)
    for name in ("DAGPIPE_PLUGINS", "DAGPIPE_OUT", "DAGPIPE_CACHE"):
        monkeypatch.delenv(name, raising=False)
    folder = tmp_path / "examples"
    folder.mkdir()
    shutil.copy(path, folder / path.name)
    (tmp_path / "graphs").symlink_to(ROOT / "graphs")
    notebook = nbformat.read(folder / path.name, as_version=4)
    nbclient.NotebookClient(notebook, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(folder)}}).execute()
    errors = [o for c in notebook.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert errors == []
