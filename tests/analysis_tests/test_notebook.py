"""The tour notebook runs top to bottom on small synthetic data."""

from __future__ import annotations

import pathlib
import re

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = pathlib.Path(__file__).parents[2] / "notebooks" / "analysis_tour.ipynb"


def test_tour_notebook_executes(tmp_path, monkeypatch):
    monkeypatch.setenv("CHUTE_RUNS", "")  # "" -> the notebook writes synthetic runs
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                     for o in c.get("outputs", []))
    # Planted: alpha = 0.45 (beta 20) and 0.90 (beta 26); exponent 1/2.
    alphas = [float(a) for a in re.findall(r"alpha = ([0-9.]+) ±", text)]
    exps = [float(b) for b in re.findall(r"free exponent b = ([0-9.]+)", text)]
    assert alphas == pytest.approx([0.45, 0.90], rel=0.03)
    assert exps == pytest.approx([0.5, 0.5], abs=0.03)
    images = [o for c in nb.cells for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert len(images) >= 4
