"""The Colab-style notebooks run top to bottom on the tiny artefacts (executed, outputs discarded)."""

from __future__ import annotations

import os

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", ["01_envs.ipynb", "02_pretrain.ipynb", "03_policy.ipynb"])
def test_notebook_runs(name, tiny):
    nb = nbformat.read(os.path.join(ROOT, "notebooks", name), as_version=4)
    os.environ["GEM3D_TINY_ARTIFACTS"] = tiny["root"]
    os.environ.setdefault("MPLBACKEND", "Agg")
    client = NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": os.path.join(ROOT, "notebooks")}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
