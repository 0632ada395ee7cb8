"""Segregation curves and segregation times against planted closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from analysis_plants import BETA_PLANTS, N_SEEDS

from analysis import AnalysisError, segregation, windows


def _first_record_at_or_after(times, t):
    return float(times[times >= t - 1e-9][0])


def test_segregation_time_known(opened, exact_run):
    path, run = exact_run
    res = segregation.segregation_time(opened.run(path), fraction=0.9).compute()
    expected = _first_record_at_or_after(run.times, run.time_to_reach(0.9 * run.surface))
    assert float(res["t_seg"][0]) == pytest.approx(expected)
    assert float(res["avg"]) == pytest.approx(expected)
    assert res.attrs["reference"] == "surface" and res.attrs["fraction"] == 0.9


def test_completion_time_against_plateau(opened, exact_run):
    path, run = exact_run
    t = segregation.completion_time(opened.run(path), fraction=0.5, reference="plateau")
    target = run.h0 + 0.5 * (run.top - run.h0)
    expected = _first_record_at_or_after(run.times, run.time_to_reach(target))
    assert float(t.compute()[0]) == pytest.approx(expected)


def test_runs_that_never_segregate_give_nan(opened, beta_runs):
    res = segregation.segregation_time(opened.runs(beta_runs), by="beta_deg").compute()
    slow, fast = res.sel(beta_deg=20.0), res.sel(beta_deg=26.0)
    assert res.sizes["group"] == 2 and res["group"].values[0].startswith("β = 20°")
    assert int(slow["n"]) == 0 and int(slow["n_runs"]) == N_SEEDS
    assert np.isnan(float(slow["avg"]))
    assert int(fast["n"]) == N_SEEDS and np.isfinite(float(fast["avg"]))
    # Each run keeps its group as <by>_of_run.
    assert set(res["beta_deg_of_run"].to_numpy()) == set(BETA_PLANTS)


def test_flow_speed_and_heights_follow_the_plants(opened, exact_run):
    path, run = exact_run
    ds = opened.run(path)
    v = segregation.flow_speed(ds).compute()
    np.testing.assert_allclose(v["avg"], run.flow_speed(run.times), atol=1e-12)
    h = segregation.height_vs_time(ds, "mean", relative=True).compute()
    np.testing.assert_allclose(h["avg"], run.mean_height(run.times) - run.h0, atol=1e-12)
    hmin = segregation.height_vs_time(ds, "min").compute()
    np.testing.assert_allclose(hmin["avg"], run.min_height(run.times), atol=1e-12)


def test_height_vs_distance_parametric_and_interpolated(opened, exact_run):
    path, run = exact_run
    ds = opened.run(path)
    par = segregation.height_vs_distance(ds).compute()
    np.testing.assert_allclose(par["distance"], run.distance(run.times), atol=1e-12)
    grid = np.linspace(0.0, 1000.0, 21)
    itp = segregation.height_vs_distance(ds, x=grid).compute()
    # Linear interpolation of a sqrt: close to the planted H(x), exact at the ends.
    x_of_t = run.distance(run.times)
    h_true = np.minimum(run.h0 + run.alpha * np.sqrt(grid), run.top)
    ok = grid <= x_of_t.max()
    np.testing.assert_allclose(itp["avg"].to_numpy()[ok], h_true[ok], atol=0.05)
    assert np.isnan(itp["avg"].to_numpy()[~ok]).all()


def test_two_runs_differing_only_in_beta_are_grouped(opened, beta_runs):
    pair = [beta_runs[0], beta_runs[N_SEEDS]]  # beta 20 and 26, seed 0 both
    ds = opened.runs(pair)
    res = segregation.flow_speed(ds, by="beta_deg").compute()
    assert list(res["beta_deg"].to_numpy()) == [20.0, 26.0]
    assert (res["n"] == 1).all() and (res["n_runs"] == 1).all()
    final = res["avg"].isel(time=-1).to_numpy()
    np.testing.assert_allclose(final, [BETA_PLANTS[20.0]["speed"], BETA_PLANTS[26.0]["speed"]],
                               atol=0.1)


def test_speed_vs_height_is_binned_in_height(opened, beta_runs):
    ds = opened.runs(beta_runs[:N_SEEDS])
    res = segregation.speed_vs_height(ds).compute()
    assert set(res.data_vars) >= {"avg", "sem", "n", "records"}
    assert res["height"].to_index().is_monotonic_increasing
    edges = res["height_bounds"].to_numpy()
    np.testing.assert_allclose(edges[:, 1] - edges[:, 0], 1.0)  # the layers of the files
    filled = res["records"] > 0
    assert int(filled.sum()) >= 5
    # Spin-up left out: past 90 % of the planted final speed at every height, and the final
    # speed itself once the flow has settled (above the lowest bins).
    v = res["avg"].where(filled, drop=True).to_numpy()
    assert (v >= 0.9 * 2.0 - 0.05).all()
    np.testing.assert_allclose(v[2:], 2.0, atol=0.05)
    assert int(res["n"].max()) == N_SEEDS
    # Every record after the spin-up is in one bin.
    t_spin = float(windows.spinup_end(ds).max())
    assert int(res["records"].sum()) >= N_SEEDS * int((ds["time"] >= t_spin).sum()) - 4
    with_spinup = segregation.speed_vs_height(ds, skip_spinup=False).compute()
    assert float(with_spinup["avg"].isel(height=8)) < 1.95  # the initial heights, slow flow


def test_bad_arguments(opened, exact_run):
    ds = opened.run(exact_run[0])
    with pytest.raises(AnalysisError, match="stat"):
        segregation.height_vs_time(ds, "median")
    with pytest.raises(AnalysisError, match="fraction"):
        segregation.completion_time(ds, fraction=1.5)
    with pytest.raises(AnalysisError, match="cannot group by"):
        segregation.flow_speed(ds, by="colour")
