"""Sqrt-law, power-law and climb-rate fits recover planted parameters."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr
from analysis_plants import BETA_PLANTS

from analysis import fits, synthetic


def test_linear_fit_exact():
    x = xr.DataArray(np.arange(10.0), dims="time")
    res = fits.linear_fit(x, 3.0 - 0.5 * x).compute()
    assert float(res["slope"]) == pytest.approx(-0.5)
    assert float(res["intercept"]) == pytest.approx(3.0)
    assert float(res["slope_se"]) == pytest.approx(0.0, abs=1e-12)
    assert int(res["n_points"]) == 10


def test_sqrt_law_exact_alpha_and_fit_range(opened, exact_run):
    path, run = exact_run
    res = fits.sqrt_law(opened.run(path)).compute()
    assert float(res["alpha"][0]) == pytest.approx(run.alpha, rel=1e-10)
    assert float(res["alpha_pooled"]) == pytest.approx(run.alpha, rel=1e-10)
    # Range ends at the first record where 90 % of the climb to the plateau is done.
    target = run.h0 + 0.9 * (run.top - run.h0)
    t_end = run.times[run.times >= run.time_to_reach(target)][0]
    assert float(res["t_end"][0]) == pytest.approx(t_end)
    assert float(res["x_end"][0]) == pytest.approx(float(run.distance(t_end)))
    assert bool(res["completed"][0])
    assert "rise" in res.attrs["h_definition"] and res.attrs["completion_fraction"] == 0.9


@pytest.mark.parametrize("method", ["curve_fit", "loglog"])
def test_free_exponent_is_one_half_on_exact_data(opened, exact_run, method):
    path, run = exact_run
    res = fits.power_law(opened.run(path), method=method).compute()
    assert float(res["b"][0]) == pytest.approx(0.5, abs=1e-6)
    assert float(res["a"][0]) == pytest.approx(run.alpha, rel=1e-5)


def test_sqrt_law_ensemble_by_beta(opened, beta_runs):
    ds = opened.runs(beta_runs)
    sq = fits.sqrt_law(ds, by="beta_deg", n_boot=300, seed=1).compute()
    pw = fits.power_law(ds, by="beta_deg", n_boot=50, seed=1).compute()
    for beta, plant in BETA_PLANTS.items():
        s, p = sq.sel(beta_deg=beta), pw.sel(beta_deg=beta)
        se = float(s["alpha_pooled_se"])
        assert 0 < se < 0.01
        assert float(s["alpha_pooled"]) == pytest.approx(plant["alpha"], abs=max(4 * se, 2e-3))
        assert float(p["b_pooled"]) == pytest.approx(0.5, abs=0.02)
        assert abs(float(p["b_pooled_z"])) < 4
        assert int(s["n_runs"]) == 4
    # Per-run alphas scatter around the plant.
    np.testing.assert_allclose(sq["alpha"].where(sq["beta_deg_of_run"] == 26.0, drop=True),
                               BETA_PLANTS[26.0]["alpha"], rtol=0.02)


def test_bootstrap_is_seeded(opened, beta_runs):
    ds = opened.runs(beta_runs[:4])
    a = fits.sqrt_law(ds, n_boot=200, seed=3)["alpha_pooled_se"].compute()
    b = fits.sqrt_law(ds, n_boot=200, seed=3)["alpha_pooled_se"].compute()
    c = fits.sqrt_law(ds, n_boot=200, seed=4)["alpha_pooled_se"].compute()
    assert float(a) == float(b) != float(c)


def test_absolute_height_fit(opened, tmp_path):
    run = synthetic.SyntheticRun(h0=0.0, alpha=0.7, n_small=20, n_large=2, n_time=51)
    ds = opened.run(run.write(tmp_path / "abs.nc"))
    res = fits.sqrt_law(ds, relative=False).compute()
    assert float(res["alpha"][0]) == pytest.approx(0.7, rel=1e-10)
    assert res.attrs["relative"] == 0 and "absolute" in res.attrs["h_definition"]


def test_min_height_fit_uses_min_variable(opened, exact_run):
    res = fits.sqrt_law(opened.run(exact_run[0]), stat="min").compute()
    assert res.attrs["statistic"] == "min"
    assert np.isfinite(float(res["alpha"][0]))


def test_rise_rate_against_d_large(opened, climb_runs):
    paths, rates = climb_runs
    res = fits.rise_rate(opened.runs(paths), by="d_large").compute()
    np.testing.assert_allclose(res["rate_mean"], list(rates.values()), rtol=0.03)
    assert (res["n"] == 3).all()
    assert (res["rate_sem"] > 0).all()
    # The fit stops once the grain reaches 90 % of the surface height.
    fast = res["t_end"].where(res["d_large_of_run"] == 4.0, drop=True)
    assert (fast < (0.9 * 30.0 - 3.0) / 0.08 + 4.0 + 1e-9).all()
