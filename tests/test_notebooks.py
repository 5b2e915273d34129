"""The notebooks under notebooks/ run top to bottom, and are committed without outputs.

Each notebook is executed in a fresh kernel in quick mode (``SGPROB_NOTEBOOK_QUICK=1``: fewer frames,
shorter chains, fewer particles), with ``MPLBACKEND=Agg`` and a temporary working folder for the files
it writes. The kernel is always the Python running the tests (``sys.executable``): a kernel spec named
``python3`` is written to a temporary folder and is the only one the kernel manager searches, so a
``python3`` kernel installed elsewhere (user or system Jupyter folders) can never be picked instead.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import nbclient
import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 300


def _kernel_manager(spec_root: Path) -> KernelManager:
    """A manager for a ``python3`` kernel that runs ``sys.executable -m ipykernel_launcher``."""
    spec_dir = spec_root / "kernels" / "python3"
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (tests)",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    specs = KernelSpecManager(kernel_dirs=[str(spec_root / "kernels")], ensure_native_kernel=False)
    return KernelManager(kernel_name="python3", kernel_spec_manager=specs)


def test_notebooks_exist():
    names = [p.name for p in NOTEBOOKS]
    assert names == ["01_learning_a_prior.ipynb", "02_tracking_a_golf_swing.ipynb", "03_uncertainty.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_stripped(path):
    """Committed notebooks carry no outputs or execution counts, and start with the QUICK switch."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name} has no code cell"
    assert 'QUICK = os.environ.get("SGPROB_NOTEBOOK_QUICK") == "1"' in code[0].source
    dirty = [i for i, c in enumerate(nb.cells)
             if c.cell_type == "code" and (c.outputs or c.execution_count is not None)]
    assert not dirty, f"{path.name}: cells {dirty} have outputs or execution counts (strip them before committing)"


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("SGPROB_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # The kernel is a child process of this one: numpy's BLAS would otherwise start one thread per core
    # in each of the two pytest workers' kernels.
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    work = tmp_path / "work"
    work.mkdir()
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        km=_kernel_manager(tmp_path / "jupyter"),
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(work)}},
    )
    client.execute()  # raises CellExecutionError, naming the cell and the traceback, on any error

    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    executed = [c.execution_count for c in nb.cells if c.cell_type == "code"]
    assert all(n is not None for n in executed)
    # Every notebook writes figures into its working folder (never into the repository).
    assert any(work.rglob("*.png")), f"{path.name} wrote no PNG into its working folder"
