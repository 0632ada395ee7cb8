"""The paper's figures (`analysis.figures`): each draws on the Axes it is given and returns
the numbers it drew, which are the `analysis` results, and ``chute-analyze figure N``
writes the same figure and numbers."""

from __future__ import annotations

import dataclasses

import matplotlib.pyplot as plt
import numpy as np
import pytest
from analysis_plants import BETA_PLANTS, run_cli

from analysis import figures, fits, profiles, segregation
from analysis import synthetic as syn
from analysis.errors import AnalysisError


@pytest.fixture
def ax():
    fig, a = plt.subplots()
    yield a
    plt.close(fig)


def test_fig01_draws_the_height_curves_and_returns_them(opened, beta_runs, ax):
    ds = opened.runs(beta_runs)
    out_ax, data = figures.fig01(ds, ax=ax)
    assert out_ax is ax and "Fig. 1" in ax.get_title()
    ref = segregation.height_vs_time(ds, "mean", by="beta").compute()
    np.testing.assert_allclose(data["height_avg"].to_numpy(), ref["avg"].to_numpy())
    assert list(data["beta_deg"].to_numpy()) == sorted(BETA_PLANTS)
    assert {"surface_avg", "height_sem", "height_n"} <= set(data.data_vars)
    # one height curve and one dotted surface line per inclination
    assert len(ax.lines) == 2 * len(BETA_PLANTS)


def test_fig02_needs_one_scene(opened, beta_runs, ax):
    ds = opened.runs(beta_runs)
    with pytest.raises(AnalysisError, match="one scene"):
        figures.fig02(ds, ax=ax)
    _, data = figures.fig02(opened.runs(beta_runs[:4]), ax=ax)
    assert (data["min_height_avg"] <= data["mean_height_avg"] + 1e-9).all()


def test_fig04_fits_the_planted_sqrt_law(opened, beta_runs, ax):
    _, data = figures.fig04(opened.runs(beta_runs), ax=ax, n_boot=50)
    for beta, plant in BETA_PLANTS.items():
        got = float(data["alpha_pooled"].sel(beta_deg=beta))
        assert got == pytest.approx(plant["alpha"], rel=0.05)
    assert set(np.atleast_1d(data["verdict"].to_numpy())) == {fits.CONSISTENT}


def test_fig03_fig12_fig13_are_the_analysis_results(opened, beta_runs, ax):
    ds = opened.runs(beta_runs)
    _, v = figures.fig03(ds, ax=ax)
    ref = segregation.flow_speed(ds, by="beta").compute()
    np.testing.assert_allclose(v["avg"].to_numpy(), ref["avg"].to_numpy())
    _, prof = figures.fig12(ds, ax=ax)
    ref = profiles.velocity_profile(ds, by="beta", skip_spinup=True).compute()
    np.testing.assert_allclose(prof["avg"].to_numpy(), ref["avg"].to_numpy())
    assert "after the spin-up" in ax.get_title()
    _, spin = figures.fig13(ds, ax=ax)
    assert np.nanmax(np.abs(spin["avg"].to_numpy() + 0.05)) < 0.05  # planted spin -0.05


def test_snapshots_early_and_late(opened, beta_runs, ax):
    ds = opened.runs(beta_runs[:1])
    _, early = figures.fig05(ds, ax=ax)
    _, late = figures.fig06(ds, ax=ax)
    assert early.attrs["time"] < late.attrs["time"] == float(ds["time"].max())
    assert late["mean_height_large"] > early["mean_height_large"]
    assert int(late["large"].sum()) == 4


def test_rotation_and_polydisperse_figures(opened, tmp_path, ax):
    rot = syn.ensemble(2, **{**_small(), "rise_rate": 0.02})
    norot = [dataclasses.replace(r, rotation=False, speed=6.0) for r in rot]
    poly = [dataclasses.replace(r, d_small_min=0.75) for r in rot]
    paths = syn.write_runs(tmp_path, rot + norot + poly)
    ds = opened.runs(paths[:4])
    _, h = figures.fig07(ds, ax=ax)
    assert [bool(r) for r in h["rotation"].to_numpy()] == [False, True]
    _, v = figures.fig08(ds, ax=ax)
    vmax = v["avg"].max("time").to_numpy()
    assert vmax[0] > 1.5 * vmax[1]  # without rotation (first) faster
    _, sp = figures.fig09(ds, ax=ax)
    assert {"binned_avg", "speed_avg", "height_avg"} <= set(sp.data_vars)
    assert float(sp["speed_avg"]["time"].max()) <= sp.attrs["t_spinup_max"]
    _, p = figures.fig10(opened.runs(paths[:2] + paths[4:]), ax=ax)
    assert sorted(p["d_small_min"].to_numpy()) == [0.75, 1.0]


def test_fig11_error_bars_are_the_spread_over_runs(opened, climb_runs, ax):
    paths, rates = climb_runs
    ds = opened.runs(paths)
    _, data = figures.fig11(ds, ax=ax)
    h = segregation.large_height(ds).compute()
    d3 = ds["d_large"].to_numpy() == 3.0
    expect = h.isel(run=np.flatnonzero(d3)).std("run", ddof=1).to_numpy()
    np.testing.assert_allclose(data["spread"].sel(d_large=3.0).to_numpy(), expect, rtol=1e-9)


def test_unknown_figure(opened, beta_runs):
    with pytest.raises(AnalysisError, match="1-13"):
        figures.figure(14, opened.runs(beta_runs))


def test_cli_figure_writes_the_figure_and_its_numbers(capsys, beta_runs, tmp_path):
    out = tmp_path / "f" / "fig01.png"
    rc, stdout, _ = run_cli(capsys, "figure", "1", *beta_runs, "--out", out)
    assert rc == 0, stdout
    assert out.exists() and out.with_suffix(".nc").exists()
    assert "β = 20°" in stdout and "n = 4 runs" in stdout


def test_cli_figure_of_one_scene_refuses_several(capsys, beta_runs, tmp_path):
    rc, _, err = run_cli(capsys, "figure", "2", *beta_runs, "--out", tmp_path / "x.png")
    assert rc == 2 and "one scene" in err


def _small() -> dict:
    return dict(n_small=40, n_large=4, n_layer=36, n_time=51, t_end=400.0, noise=0.05,
                grain_fields=())
