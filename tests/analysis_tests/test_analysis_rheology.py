"""Stress profiles, momentum balance and the mu(I) fit, on synthetic steady flows with a
planted mu(I) law (`analysis.synthetic`: stresses in balance with the weight, Bagnold
velocity profiles at the I where mu(I) = tan beta)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr
from analysis_plants import run_cli

from analysis import rheology
from analysis import synthetic as syn
from datasets import open_runs

LAW = (0.38, 0.64, 0.28)  # mu_s, mu_2, I_0
BETAS = (22.0, 24.0, 26.0, 28.0, 30.0)


def _run(beta: float, seed: int = 0, **kw) -> syn.SyntheticRun:
    return syn.SyntheticRun(beta_deg=beta, seed=seed, n_time=11, t_end=100.0, surface=30.0,
                            stress_law=LAW, grain_fields=(), **kw)


@pytest.fixture(scope="module")
def slope_runs(tmp_path_factory):
    return syn.write_runs(tmp_path_factory.mktemp("rheo"), [_run(b) for b in BETAS])


@pytest.fixture(scope="module")
def profiles(slope_runs):
    ds = open_runs(slope_runs)
    try:
        yield rheology.stress_profiles(ds)
    finally:
        ds.close()


def test_planted_steady_flow_is_in_momentum_balance(profiles):
    bal = rheology.momentum_balance(profiles)
    assert (bal["n_bulk"] >= 20).all()
    np.testing.assert_allclose(bal["max_balance_shear"], 0.0, atol=1e-9)
    np.testing.assert_allclose(bal["max_balance_pressure"], 0.0, atol=1e-9)
    np.testing.assert_allclose(bal["mu_eff_bulk"], bal["tan_beta"], rtol=1e-9)
    np.testing.assert_allclose(bal["base_balance_x"], 0.0, atol=1e-9)
    np.testing.assert_allclose(bal["base_balance_y"], 0.0, atol=1e-9)


def test_bulk_leaves_out_the_bottom_layer_and_the_top_two(profiles):
    bulk = profiles["bulk"].isel(run=0).to_numpy()
    occupied = np.flatnonzero(profiles["count"].isel(run=0).to_numpy() >= rheology.MIN_COUNT)
    assert not bulk[0] and bulk[1]
    assert not bulk[occupied[-2:]].any() and bulk[occupied[-3]]


def test_inertial_number_of_a_bagnold_profile_is_the_planted_one(profiles):
    for r, beta in enumerate(profiles["beta_deg"].to_numpy()):
        expected = _run(float(beta)).steady_inertial_number()
        i = profiles["inertial_number"].isel(run=r).to_numpy()
        inner = i[3:20]  # away from the base and the surface (centred differences)
        np.testing.assert_allclose(inner, expected, rtol=0.03)


def test_mu_of_i_fit_recovers_the_planted_law(profiles):
    fit = rheology.mu_of_i(profiles)
    assert str(fit["verdict"].item()) == rheology.FITTED
    for name, value in zip(("mu_s", "mu_2", "i_0"), LAW):
        assert float(fit[name]) == pytest.approx(value, rel=0.05), name


def test_one_slope_does_not_make_a_mu_of_i_curve(profiles):
    fit = rheology.mu_of_i(profiles.isel(run=[0]))
    assert str(fit["verdict"].item()).startswith(rheology.FIT_DOES_NOT_APPLY)
    assert math.isnan(float(fit["mu_s"]))


def test_mu_of_i_refuses_runs_that_differ_besides_the_slope(slope_runs, tmp_path):
    # the same slopes plus one run of another scene (larger large grains): fitting one
    # curve through both scenes would be a silent mix; the verdict names the parameter
    other = syn.write_runs(tmp_path, [_run(26.0, d_large=3.0)])
    ds = open_runs(slope_runs + other)
    try:
        fit = rheology.mu_of_i(rheology.stress_profiles(ds))
    finally:
        ds.close()
    verdict = str(fit["verdict"].item())
    assert verdict.startswith(rheology.FIT_DOES_NOT_APPLY) and "d_large" in verdict
    assert "besides the slope" in verdict and math.isnan(float(fit["mu_s"]))


def test_runs_without_stresses_are_refused_naming_the_option(tmp_path):
    path = syn.SyntheticRun(beta_deg=24.0, n_time=5, t_end=40.0).write(tmp_path / "n.nc")
    ds = open_runs([path])
    try:
        with pytest.raises(rheology.AnalysisError, match="output.stress = true"):
            rheology.stress_profiles(ds)
    finally:
        ds.close()


def test_chute_analyze_rheology(capsys, tmp_path, slope_runs):
    rc, out, err = run_cli(capsys, "rheology", *slope_runs, "--out", tmp_path / "rh.png")
    assert rc == 0, err
    assert (tmp_path / "rh.png").stat().st_size > 0
    assert "mu(I) = mu_s + (mu_2 - mu_s) / (1 + I_0 / I) over" in out
    res = xr.load_dataset(tmp_path / "rh.nc")
    assert float(res["fit_mu_s"]) == pytest.approx(LAW[0], rel=0.05)
    assert res["mu_eff"].dims == ("run", "layer")


def test_chute_analyze_rheology_on_runs_without_stresses_is_one_line(capsys, tmp_path):
    path = syn.SyntheticRun(beta_deg=24.0, n_time=5, t_end=40.0).write(tmp_path / "n.nc")
    rc, out, err = run_cli(capsys, "rheology", path, "--out", tmp_path / "rh.png")
    assert rc == 2
    assert "output.stress = true" in err and len(err.strip().splitlines()) == 1
