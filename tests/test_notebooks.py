"""The notebooks run, on tiny systems, so they never rot."""
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

FOLDER = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = [FOLDER / name for name in ("explore_loop.ipynb", "tiny_campaign.ipynb")]
"""Every notebook, named: one missing fails its run below, and one not listed fails the test
that lists them (so none is left unrun)."""


#: the campaign notebook runs a Dask campaign: with the slow tests (``--runslow``)
SLOW_NOTEBOOKS = {"tiny_campaign.ipynb"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW_NOTEBOOKS else p
                                  for p in NOTEBOOKS], ids=lambda p: p.name)
def test_notebook_runs(path, monkeypatch):
    monkeypatch.setenv("PWFC_NOTEBOOK_TINY", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors


def test_every_notebook_is_run():
    assert sorted(FOLDER.glob("*.ipynb")) == sorted(NOTEBOOKS)


#: what a notebook may import from the project: the API packages and documented helpers
PUBLIC = {"e2e", "pipelines", "pipelines.io", "e2e.control"}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebooks_use_the_public_api(path):
    """No wiring in the notebooks (make_loop, build_system, listeners, set_controller): they
    import only e2e, pipelines and documented helpers."""
    import ast

    nb = nbformat.read(path, as_version=4)
    source = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
    imported = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            imported |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported |= {node.module} | ({f"{node.module}.{a.name}" for a in node.names} & PUBLIC)
    ours = {m for m in imported if m.split(".")[0] in ("e2e", "pipelines")}
    assert ours <= PUBLIC | {"pipelines"}, ours - PUBLIC
    for wiring in ("make_loop", "build_system", "listeners", "set_controller", "command_matrix"):
        assert wiring not in source, wiring
