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


def test_linear_fit_r2_is_the_explained_variance():
    t = xr.DataArray(np.arange(50.0), dims="time")
    line = fits.linear_fit(t, 2.0 + 0.5 * t)
    assert float(line["r2"]) == pytest.approx(1.0)
    noise = xr.DataArray(np.random.default_rng(0).normal(size=50), dims="time")
    flat = fits.linear_fit(t, noise)
    assert 0.0 <= float(flat["r2"]) < 0.3  # R² of a line through 50 draws of noise: ~1/25


def test_rise_rate_r2_tells_a_steady_climb_from_noise(opened, tmp_path):
    steady = synthetic.SyntheticRun(n_large=1, rise_rate=0.03, h0=3.0, noise=0.3, n_small=40,
                                    n_layer=36, n_time=51, grain_fields=())
    flat = synthetic.SyntheticRun(n_large=1, rise_rate=0.0, h0=3.0, noise=0.3, n_small=40,
                                  n_layer=36, n_time=51, grain_fields=(), d_large=2.5)
    paths = synthetic.write_runs(tmp_path, [steady, flat])
    r2 = fits.rise_rate(opened.runs(paths))["r2"].compute().to_numpy()
    assert r2[0] > 0.9 and r2[1] < 0.2


def test_early_window_is_a_fraction_of_the_shortest_run(opened, tmp_path):
    from analysis import windows

    runs = [synthetic.SyntheticRun(t_end=t, n_time=41, n_small=40, grain_fields=(), seed=k)
            for k, t in enumerate((400.0, 200.0))]
    ds = opened.runs(synthetic.write_runs(tmp_path, runs))
    assert windows.early_end(ds) == pytest.approx(windows.EARLY_FRACTION * 200.0)
