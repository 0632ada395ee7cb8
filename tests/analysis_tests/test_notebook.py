"""The tour notebook runs top to bottom on small synthetic data, finds the runs given relative
to the directory Jupyter was started in, survives re-running its cells, and prints no
warnings."""

from __future__ import annotations

import pathlib
import re

import pytest

from analysis import synthetic

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = pathlib.Path(__file__).parents[2] / "notebooks" / "analysis_tour.ipynb"
PLANTS = {20.0: dict(alpha=0.45, shear_rate=0.08, speed=2.0),
          26.0: dict(alpha=0.90, shear_rate=0.15, speed=4.0)}


def _outputs(nb, kind: str) -> str:
    return "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                     for o in c.get("outputs", []) if o.get("name") == kind)


def test_tour_notebook_executes(tmp_path, monkeypatch):
    # The runs lie in <start>/runs; the kernel runs in another folder, as Jupyter runs it in
    # the notebook's folder; CHUTE_RUNS is relative to where Jupyter was started (PWD).
    start, kernel_dir = tmp_path / "start", tmp_path / "kernel"
    kernel_dir.mkdir()
    runs = [synthetic.SyntheticRun(beta_deg=b, seed=s, noise=0.05, n_small=60, n_large=4,
                                   n_time=81, **p) for b, p in PLANTS.items() for s in range(3)]
    synthetic.write_runs(start / "runs", runs)
    monkeypatch.setenv("CHUTE_RUNS", "runs/*.nc")
    monkeypatch.setenv("PWD", str(start))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(kernel_dir)}})
    code = [i for i, c in enumerate(nb.cells) if c.cell_type == "code"]
    opener = next(i for i in code if "open_runs(" in nb.cells[i].source)
    fitter = next(i for i in code if "sqrt_law(" in nb.cells[i].source)
    with client.setup_kernel():
        for i in code:
            client.execute_cell(nb.cells[i], i)
        # Re-running the cells (the notebook habit) reopens the runs after closing them.
        for i in (opener, fitter, code[-1]):
            client.execute_cell(nb.cells[i], i)
    text = _outputs(nb, "stdout")
    assert "6 runs, 81 records, 2 group(s)" in text
    assert "β = 20°" in text and "steady_tail: the last 10%" in text
    # Planted: alpha = 0.45 (beta 20) and 0.90 (beta 26); exponent 1/2.
    alphas = [float(a) for a in re.findall(r"alpha = ([0-9.]+) ±", text)]
    exps = [float(b) for b in re.findall(r"free exponent b = ([0-9.]+)", text)]
    assert alphas == pytest.approx([0.45, 0.90], rel=0.03)
    assert exps == pytest.approx([0.5, 0.5], abs=0.03)
    assert "consistent with the sqrt law" in text
    assert _outputs(nb, "stderr") == "", "the notebook printed warnings"
    images = [o for c in nb.cells for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert len(images) >= 4
