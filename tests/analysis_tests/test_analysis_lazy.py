"""Results stay lazy; opening many runs is cheap; analysis reaches files only through
datasets.reader and never imports sim."""

from __future__ import annotations

import ast
import pathlib

import dask.array as da
import pytest

import analysis
from analysis import fits, profiles, segregation, synthetic

ANALYSIS_DIR = pathlib.Path(analysis.__file__).parent


def _is_lazy(ds):
    # n_runs is bookkeeping known before any data is read.
    return all(isinstance(v.data, da.Array) for name, v in ds.data_vars.items()
               if name != "n_runs")


def _source_variables(arr) -> set[str]:
    """File variables a dask array reads (xarray names its loads open_dataset-<var>-<token>)."""
    names = {k[0] if isinstance(k, tuple) else k for k in dict(arr.__dask_graph__())}
    return {n.split("-")[1] for n in names if n.startswith("open_dataset-")}


def test_results_are_dask_backed_before_compute(opened, beta_runs):
    ds = opened.runs(beta_runs)
    results = {
        "profile": profiles.velocity_profile(ds, t_min=10, by="beta_deg"),
        "height": segregation.height_vs_time(ds),
        "distance": segregation.height_vs_distance(ds, by="beta_deg"),
        "seg_time": segregation.segregation_time(ds),
        "sqrt": fits.sqrt_law(ds, by="beta_deg", n_boot=10),
        "power": fits.power_law(ds, n_boot=5),
        "rate": fits.rise_rate(ds),
    }
    for name, res in results.items():
        assert _is_lazy(res), f"{name} is not dask-backed"
    # Only the layer variables are read for a profile: no per-grain arrays.
    assert _source_variables(results["profile"]["avg"].data) == {
        "vx_layer", "count_layer", "profile_steps"}
    assert _source_variables(results["sqrt"]["alpha"].data) <= {
        "mean_height_large", "mean_downstream_distance"}


def test_opening_100_small_runs_builds_a_small_graph(opened, tmp_path):
    # The cost of opening many runs is measured in scripts/bench_analysis_memory.py, not
    # timed here; what is tested is the structure behind it: a graph whose size per run is
    # a small constant (one chunk per variable and file; DATA.md: netCDF's own chunks as
    # dask chunks made 50 files 30,700 tasks), reading only the layer variables. 40 records
    # span three of the writer's on-disk chunks (16 records), so a reader that took those
    # as dask chunks would fail both bounds (8,674 tasks, 3 blocks a run).
    runs = synthetic.ensemble(100, n_small=10, n_large=1, n_time=40, n_layer=8, surface=6.0,
                              grain_fields=("x", "y"))
    synthetic.write_runs(tmp_path, runs)
    ds = opened.runs(str(tmp_path / "*.nc"))
    prof = profiles.velocity_profile(ds)
    assert ds.sizes["run"] == 100 and _is_lazy(prof)
    n_tasks = len(prof["avg"].data.__dask_graph__())
    assert n_tasks <= 50 * 100, f"{n_tasks} tasks for 100 runs (> 50 a run)"
    # Each layer variable is one chunk per run.
    assert ds["vx_layer"].data.numblocks[0] == 100
    assert all(n == 1 for n in ds["vx_layer"].data.numblocks[1:])
    assert _source_variables(prof["avg"].data) == {"vx_layer", "count_layer", "profile_steps"}


def _imports(path: pathlib.Path) -> set[str]:
    mods = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            mods |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            mods.add(node.module)
    return mods


@pytest.mark.parametrize("path", sorted(ANALYSIS_DIR.glob("*.py")), ids=lambda p: p.name)
def test_layering(path):
    mods = _imports(path)
    assert not any(m == "sim" or m.startswith("sim.") for m in mods), "analysis imports sim"
    assert "netCDF4" not in mods, "analysis reads files only through datasets.reader"
    text = path.read_text()
    assert "open_dataset(" not in text and "open_mfdataset(" not in text
