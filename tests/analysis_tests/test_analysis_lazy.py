"""Results stay lazy; opening many runs is cheap; analysis reaches files only through
datasets.reader and never imports sim."""

from __future__ import annotations

import ast
import pathlib

import dask.array as da
import numpy as np
import pytest

import analysis
from analysis import fits, profiles, segregation, synthetic
from analysis_plants import N_SEEDS
from datasets import stacking

ANALYSIS_DIR = pathlib.Path(analysis.__file__).parent


def _is_lazy(ds):
    # n_runs is bookkeeping known before any data is read.
    return all(isinstance(v.data, da.Array) for name, v in ds.data_vars.items()
               if name != "n_runs")


def _source_variables(arr) -> set[str]:
    """File variables a dask array reads (the reader names its layers read-<var>-<token>)."""
    names = {k[0] if isinstance(k, tuple) else k for k in dict(arr.__dask_graph__())}
    return {n.split("-")[1] for n in names if n.startswith("read-")}


@pytest.fixture
def reads(monkeypatch):
    """Every (file, variable, record indices) the reader reads from disk."""
    log = []
    general, block = stacking._read, stacking._read_block

    def logged(f, name, local):
        log.append((f.filename, name, tuple(local[0].tolist()) if local else ()))
        return general(f, name, local)

    def logged_block(path, name, ranges):
        start, count = ranges[0]
        log.append((path, name, tuple(range(start, start + count))))
        return block(path, name, ranges)

    monkeypatch.setattr(stacking, "_read", logged)
    monkeypatch.setattr(stacking, "_read_block", logged_block)
    return log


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


def test_a_profile_reads_its_variables_and_window_only(opened, beta_runs, reads):
    # One scene (the first beta): its runs are one group, selected without an index array
    # (dask fuses a slice into the read, not an index array: groups of a mixed set of runs
    # read their chunks' records whole).
    beta_runs = beta_runs[:N_SEEDS]
    ds = opened.runs(beta_runs)
    t = ds["time"].to_numpy()
    profiles.velocity_profile(ds, t_min=float(t[-5])).compute()
    # the layer bounds (a few numbers a run) label the result
    data = [r for r in reads if r[1] != "layer_bounds"]
    assert {name for _, name, _ in data} == {"vx_layer", "count_layer", "profile_steps"}
    assert {path for path, _, _ in data} == {str(p) for p in beta_runs}
    # the records before the window stay on disk (dask fuses the window into the read of
    # a variable used once; count_layer, used twice, is read whole)
    window = tuple(range(t.size - 5, t.size))
    assert {rec for _, name, rec in data if name != "count_layer"} == {window}


def test_the_graph_does_not_grow_with_the_number_of_runs(opened, tmp_path, reads):
    # The cost of opening many runs is measured in scripts/bench_analysis_scale.py, not
    # timed here; what is tested is the structure behind it: each variable is one dask
    # array chunked along `run` in blocks of megabytes, so a profile over 100 runs is the
    # same small graph as over 10 (one chunk per file and variable made 1000 base runs a
    # graph of tens of thousands of tasks). 40 records span three of the writer's on-disk
    # chunks (16 records): they are not dask chunks either.
    kw = dict(n_small=10, n_large=1, n_time=40, n_layer=8, surface=6.0, grain_fields=("x", "y"))
    tasks = {}
    for n in (10, 100):
        folder = tmp_path / f"n{n}"
        synthetic.write_runs(folder, synthetic.ensemble(n, **kw))
        ds = opened.runs(str(folder / "*.nc"))
        prof = profiles.velocity_profile(ds)
        assert ds.sizes["run"] == n and _is_lazy(prof)
        assert ds["vx_layer"].data.numblocks == (1, 1, 1)
        tasks[n] = len(prof["avg"].data.__dask_graph__())
        reads.clear()
        prof.compute()
        # one read of each of the three variables from each file (and the layer bounds
        # of the first run)
        assert len(reads) == 3 * n + 1
    assert tasks[100] == tasks[10] < 100, tasks


def test_runs_are_chunked_in_blocks_of_megabytes(opened, tmp_path):
    runs = synthetic.ensemble(8, n_small=2000, n_large=20, n_time=50, n_layer=4,
                              grain_fields=("x",))
    synthetic.write_runs(tmp_path, runs)
    ds = opened.runs(str(tmp_path / "*.nc"))
    # x is 0.8 MB a run: 8 runs fit one 16 MB block; the (run, time) series too
    assert ds["x"].data.chunks[0] == (8,) and ds["mean_vx"].data.chunks[0] == (8,)
    one = opened.runs(str(tmp_path / "*.nc"), chunks={"run": 2})
    assert one["x"].data.chunks[0] == (2, 2, 2, 2)
    np.testing.assert_array_equal(one["x"].values, ds["x"].values)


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
