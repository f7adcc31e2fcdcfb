"""Every notebook runs top to bottom at its tiny size (SRLAR_NOTEBOOK_SIZE=tiny) on the CPU."""

import os
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((pathlib.Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_four_notebooks():
    assert [p.name[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04"]


# 01 and 04 train end to end (3-4 minutes each on 2 cores): -m slow.
SLOW = {"01_quickstart", "04_your_own_task"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW
                                  else p for p in NOTEBOOKS], ids=lambda p: p.stem)
def test_notebook_runs_at_tiny_size(path, monkeypatch):
    monkeypatch.setenv("SRLAR_NOTEBOOK_SIZE", "tiny")
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=900, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    # Every code cell ran (an exception would have raised above) and none printed an error.
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.get("execution_count") is not None
            assert not any(o.get("output_type") == "error" for o in cell.get("outputs", []))
