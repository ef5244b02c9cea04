"""The notebooks run on the committed results (a fresh clone: no simulation, no run folders), so they
cannot rot: each is executed in a fresh Jupyter kernel with nbclient, must not raise and must show a
figure; the committed copies must hold their saved outputs (a reader of the repository sees them).

To refresh the saved outputs after changing a notebook or the results it shows:

    SRCP_SAVE_NOTEBOOKS=1 python -m pytest -q tests/test_notebooks.py

(writes the executed default-folder runs back into notebooks/; figures are small PNGs).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

_WHY = "the dev extra runs the notebooks: python -m pip install -e \".[dev]\" (nbclient, nbformat, ipykernel)"
nbformat = pytest.importorskip("nbformat", reason=_WHY)
nbclient = pytest.importorskip("nbclient", reason=_WHY)
pytest.importorskip("ipykernel", reason=_WHY)

ROOT = Path(__file__).resolve().parents[1]
NB = ROOT / "notebooks"
KERNEL = "srcp-jax-test"

# (notebook, environment, save the executed copy back with SRCP_SAVE_NOTEBOOKS=1)
CASES = [
    ("baseline_eval.ipynb", {}, True),
    ("reproduce_paper.ipynb", {}, True),  # default: results/reproduction_quick (committed)
    ("reproduce_paper.ipynb", {"SRCP_RESULTS": "results/reproduction"}, False),  # committed full protocol
]


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """A kernelspec that starts ipykernel with this interpreter (an installed `python3` spec may name
    whatever `python` is first on PATH)."""
    d = tmp_path_factory.mktemp("jupyter") / "kernels" / KERNEL
    d.mkdir(parents=True)
    (d / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "srcp_jax test", "language": "python"}))
    return str(d.parents[1])


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


@pytest.mark.slow  # a kernel start and the notebook: about 8-10 s each on 2 cores
@pytest.mark.parametrize("name,env,save", CASES, ids=["baseline_eval", "reproduce_quick", "reproduce_full"])
def test_notebook_executes_and_shows_a_figure(name, env, save, kernel_env, monkeypatch):
    monkeypatch.setenv("JUPYTER_PATH", kernel_env + os.pathsep + os.environ.get("JUPYTER_PATH", ""))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.delenv("SRCP_RESULTS", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    path = NB / name
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name=KERNEL, record_timing=False,
                                     resources={"metadata": {"path": str(NB)}})
    client.execute()  # raises CellExecutionError naming the failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    assert _images(nb) >= 1, f"{name} shows no figure"
    if save and os.environ.get("SRCP_SAVE_NOTEBOOKS"):
        nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
        nbformat.write(nb, path)


@pytest.mark.parametrize("name", ["baseline_eval.ipynb", "reproduce_paper.ipynb"])
def test_committed_notebook_has_saved_outputs(name):
    nb = nbformat.read(NB / name, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count is not None and c.outputs for c in code), \
        f"{name}: refresh its saved outputs (see this file's docstring)"
    assert _images(nb) >= 1, f"{name}: the saved outputs show no figure"
    assert (NB / name).stat().st_size < 600_000, f"{name}: saved outputs too large"
