"""The notebooks run top to bottom, each in a fresh kernel (nbclient), with their
``parameters`` cell replaced by a reduced setting: shorter, coarser trials and a tiny
search. The kernel inherits this process's environment (conftest's XLA flags)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
# The reduced setting of each notebook, and the figures it draws.
REDUCED = {
    "model.ipynb": ("DURATION = 40.0\nTS = 0.05", 2),
    "box_jenkins.ipynb": ('TRIAL = "A1"\nDURATION = 120.0\nTS = 0.05', 3),
    "identification.ipynb": (('TRIALS = ["A3", "A10"]\nDURATION = 92.0\nTS = 0.05\n'
                              "POPULATION = 4\nGENERATIONS = 2\nMAX_ITER = 3"), 2),
}


def names(source: str) -> set[str]:
    return {line.split("=")[0].strip() for line in source.splitlines()
            if "=" in line and not line.lstrip().startswith("#")}


def test_every_notebook_is_run_here_and_stored_without_outputs():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(REDUCED)
    for name in REDUCED:
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        nbformat.validate(nb)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, name


@pytest.mark.parametrize("name", sorted(REDUCED))
def test_notebook_runs_top_to_bottom(name, monkeypatch):
    # The kernel draws inline (PNG outputs) only when no backend is forced on it.
    monkeypatch.delenv("MPLBACKEND", raising=False)
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    params = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(params) == 1, f"{name}: one cell tagged 'parameters'"
    source, figures = REDUCED[name]
    # The reduced setting sets the notebook's own parameters, no others.
    assert names(source) == names(params[0].source), name
    params[0].source = source
    NotebookClient(nb, timeout=600, kernel_name="python3").execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) == figures, name
