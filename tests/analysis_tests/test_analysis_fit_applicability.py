"""Fits say when they apply: a run whose large grains did not rise is not fitted, "completed"
needs a plateau, the fit window and its warnings are reported, and errors account for the
time correlation of the records (planted answers, `analysis.synthetic`)."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr
from analysis_plants import SMALL, beta_run, run_cli

from analysis import fits, synthetic, windows
from analysis import segregation as seg



# --- a run whose large grains did not rise --------------------------------------------------


@pytest.fixture(scope="module")
def dilation_run(tmp_path_factory):
    """Large grains lifted by half a diameter as the bed dilates in the spin-up, then flat:
    no segregation (the default base run at beta = 20 and t = 200 looks like this)."""
    run = beta_run(20.0, 0, noise=0.02, h_top=8.5)
    return run.write(tmp_path_factory.mktemp("dilation") / "dilation.nc"), run


def test_a_run_that_never_rose_gets_no_alpha(opened, dilation_run):
    path, run = dilation_run
    ds = opened.run(path)
    sq = fits.sqrt_law(ds).compute()
    pw = fits.power_law(ds).compute()
    assert not bool(sq["rose"][0]) and not bool(sq["completed"][0])
    assert float(sq["rise"][0]) == pytest.approx(run.top - run.h0, abs=0.05)
    assert np.isnan(float(sq["alpha"][0])) and np.isnan(float(sq["alpha_pooled"]))
    assert np.isnan(float(pw["b"][0])) and np.isnan(float(pw["b_pooled"]))
    assert int(sq["n_rose"]) == 0
    words = fits.verdict(pw)
    assert str(words["verdict"].values[0]) == fits.NO_RISE == "no significant rise"
    assert str(words["group_verdict"].values) == fits.NO_RISE


def test_fit_command_prints_no_significant_rise(capsys, tmp_path, dilation_run):
    rc, out, err = run_cli(capsys, "fit", dilation_run[0], "--out", tmp_path / "fit.png")
    assert rc == 0, err
    assert "no significant rise" in out
    assert "completed 0/1 runs" in out and "rose significantly: 0/1" in out
    res = xr.load_dataset(tmp_path / "fit.nc")
    assert np.isnan(res["alpha"]).all() and str(res["verdict"].values[0]) == fits.NO_RISE


# --- a run still climbing at its end ----------------------------------------------------------


@pytest.fixture(scope="module")
def climbing_run(tmp_path_factory):
    """A steady climb (h = h0 + r t) that never levels off: h grows like x, not sqrt(x)."""
    run = synthetic.SyntheticRun(**{**SMALL, "n_time": 201, "t_end": 1000.0}, rise_rate=0.01,
                                 h0=3.0, noise=0.02)
    return run.write(tmp_path_factory.mktemp("climb") / "climb.nc"), run


def test_a_run_still_climbing_is_not_completed_and_rejects_the_sqrt_law(opened, climbing_run):
    path, run = climbing_run
    ds = opened.run(path)
    sq, pw = fits.sqrt_law(ds).compute(), fits.power_law(ds).compute()
    assert bool(sq["rose"][0]) and not bool(sq["plateau"][0])
    assert not bool(sq["completed"][0])
    assert float(sq["t_end"][0]) == pytest.approx(run.t_end)  # window to the last record
    b, b_se = float(pw["b"][0]), float(pw["b_se"][0])
    assert b == pytest.approx(1.0, abs=0.1)
    assert abs(float(pw["b_z"][0])) > 10
    assert b_se >= float(pw["b_se_iid"][0])
    assert str(fits.verdict(pw)["verdict"].values[0]) == fits.REJECTED


def test_fit_command_on_a_climbing_run(capsys, tmp_path, climbing_run):
    rc, out, err = run_cli(capsys, "fit", climbing_run[0], "--out", tmp_path / "fit.png")
    assert rc == 0, err
    assert "completed 0/1 runs" in out and "sqrt law rejected" in out
    assert "not completed (no plateau at its end" in out


# --- a completed run, and the window -------------------------------------------------------------


def test_a_completed_run_is_consistent_with_the_sqrt_law(opened, beta_runs):
    ds = opened.runs(beta_runs[4:])  # beta = 26: the grains reach the top and stay there
    sq = fits.sqrt_law(ds, n_boot=200).compute()
    pw = fits.power_law(ds, n_boot=50).compute()
    assert sq["completed"].all() and sq["plateau"].all() and sq["rose"].all()
    assert int(sq["n_rose"]) == int(sq["n_completed"]) == 4
    assert (sq["t_end"] < 200).all() and (sq["x_end"] > sq["x_start"]).all()
    assert (sq["t_start"] > 0).all() and not sq["window_in_spinup"].any()
    assert (sq["r2"] > 0.99).all()
    words = fits.verdict(pw)
    assert str(words["group_verdict"].values) == fits.CONSISTENT
    assert abs(float(pw["b_pooled_z"])) <= windows.Z_SQRT


def test_an_exact_sqrt_law_is_consistent(opened, exact_run):
    pw = fits.power_law(opened.run(exact_run[0])).compute()
    assert str(fits.verdict(pw)["verdict"].values[0]) == fits.CONSISTENT


def test_a_window_inside_the_spin_up_is_flagged(capsys, tmp_path):
    # The grains reach the top long before the flow speed saturates (tau = 60).
    run = synthetic.SyntheticRun(**SMALL, alpha=3.0, spinup_time=60.0, speed=3.0, noise=0.02)
    path = run.write(tmp_path / "fast.nc")
    rc, out, err = run_cli(capsys, "fit", path, "--out", tmp_path / "fit.png")
    assert rc == 0, err
    res = xr.load_dataset(tmp_path / "fit.nc")
    t_spin = float(res["t_spinup"][0])
    expected = run.times[run.flow_speed(run.times) >= 0.9 * run.speed][0]
    assert t_spin == pytest.approx(expected, abs=run.t_end / (run.n_time - 1))
    assert bool(res["window_in_spinup"][0]) and float(res["t_end"][0]) < t_spin
    assert "lies within the flow's spin-up" in out


def test_a_window_with_few_independent_points_is_inconclusive(capsys, tmp_path):
    run = synthetic.SyntheticRun(**{**SMALL, "n_time": 41}, alpha=1.5, noise=0.05)
    path = run.write(tmp_path / "few.nc")
    rc, out, err = run_cli(capsys, "fit", path, "--out", tmp_path / "fit.png")
    assert rc == 0, err
    res = xr.load_dataset(tmp_path / "fit.nc")
    assert bool(res["completed"][0]) and float(res["power_n_independent"][0]) < 10
    assert "independent points" in out and fits.FEW_POINTS in out


# --- errors of correlated records ---------------------------------------------------------------


def test_integrated_time_of_an_ar1_series():
    rng = np.random.default_rng(3)
    for phi in (0.0, 0.6, 0.9):
        taus = []
        for _ in range(40):
            e = rng.normal(size=4000)
            x = np.empty_like(e)
            x[0] = e[0]
            for i in range(1, e.size):
                x[i] = phi * x[i - 1] + e[i]
            taus.append(windows.integrated_time(x))
        assert np.mean(taus) == pytest.approx((1 + phi) / (1 - phi), rel=0.15)


def test_rounding_residuals_of_an_exact_fit_count_as_independent():
    """The residuals of an exact fit are rounding errors, whose correlation depends on the
    library's arithmetic: tau = 1 for them, while the same pattern as real noise counts."""
    slow = np.repeat(np.random.default_rng(4).normal(size=10), 4)  # tau ~ 4 by construction
    scale = 30.0
    assert windows.integrated_time(1e-15 * slow, scale=scale) == 1.0
    assert windows.integrated_time(1e-3 * slow, scale=scale) > 2.0
    assert windows.integrated_time(1e-15 * slow) > 2.0  # no scale given: taken as noise


def _ar1_runs(n_runs: int, phi: float, sigma: float, seed: int = 0) -> xr.Dataset:
    """Many sqrt-law rises with AR(1) noise, in memory, as one scene."""
    run = beta_run(20.0, 0)
    t = run.times
    x = run.distance(t)
    rng = np.random.default_rng(seed)
    noise = np.zeros((n_runs, t.size))
    e = rng.normal(0.0, sigma * np.sqrt(1 - phi ** 2), size=(n_runs, t.size))
    # The bed is at rest at the tilt: the first record, the reference of the rise, is exact.
    for i in range(1, t.size):
        noise[:, i] = phi * noise[:, i - 1] + e[:, i]
    h = run.mean_height(t)[None, :] + noise
    ids = [f"r{i}" for i in range(n_runs)]
    return xr.Dataset(
        {"mean_height_large": (("run", "time"), h),
         "mean_downstream_distance": (("run", "time"), np.broadcast_to(x, h.shape)),
         "mean_vx": (("run", "time"), np.broadcast_to(run.flow_speed(t), h.shape))},
        coords={"run": ids, "time": t, "run_id": ("run", ids),
                "scene_key": ("run", ["k"] * n_runs)})


@pytest.mark.parametrize("phi, corrected_max, iid_min", [(0.6, 0.15, 0.25), (0.9, 0.3, 0.5)])
def test_exponent_errors_account_for_time_correlation(phi, corrected_max, iid_min):
    """On data that obey the sqrt law with correlated noise, |b - 1/2| > 2 se should happen
    about 5 % of the time; errors that treat the records as independent reject the true law
    far more often. (The autocorrelation time of a short, strongly correlated series is
    underestimated, so the corrected rate still exceeds 5 % at phi = 0.9.)"""
    pw = fits.power_law(_ar1_runs(120, phi=phi, sigma=0.3, seed=1)).compute()
    assert pw["rose"].all()
    z_iid = ((pw["b"] - 0.5) / pw["b_se_iid"]).to_numpy()
    assert np.mean(np.abs(z_iid) > 2) > iid_min
    assert np.mean(np.abs(pw["b_z"].to_numpy()) > 2) < corrected_max
    rejected = fits.verdict(pw)["verdict"].to_numpy() == fits.REJECTED
    assert rejected.mean() < corrected_max
    assert (pw["b_se"] >= pw["b_se_iid"]).all() and float(pw["tau"].median()) > 2


def test_few_independent_points_can_reject_but_not_support():
    assert fits._words(True, 1.0, 0.01, 50.0, 5.0) == fits.REJECTED
    assert fits._words(True, 0.52, 0.01, 2.0, 5.0) == fits.FEW_POINTS
    assert fits._words(True, 0.52, 0.01, 2.0, 50.0) == fits.CONSISTENT
    assert fits._words(True, 0.6, 0.01, 10.0, 50.0) == fits.REJECTED
    assert fits._words(False, 0.6, 0.01, 10.0, 50.0) == fits.NO_RISE
    assert fits.z_critical(2.5) == np.inf and fits.z_critical(8.0) > 2.4


# --- the rules themselves ---------------------------------------------------------------------


def _series(h, v=None):
    t = np.arange(float(len(h)))
    v = np.ones_like(t) if v is None else v
    return xr.Dataset({"mean_height_large": ("time", np.asarray(h, float)),
                       "mean_downstream_distance": ("time", 5.0 * t),
                       "mean_vx": ("time", np.asarray(v, float))}, coords={"time": t})


def test_a_run_that_sinks_never_completes():
    t = np.arange(40.0)
    ds = _series(9.0 - 0.05 * t + 0.01 * np.sin(t))
    assert np.isnan(seg.completion_time(ds, reference="plateau").values).all()
    data = fits.fit_data(ds, reference="plateau").compute()
    assert not bool(data["rose"].squeeze()) and not bool(data["completed"].squeeze())
    assert not data["use"].any()


def test_a_steady_climb_never_completes():
    t = np.arange(40.0)
    ds = _series(9.0 + 0.5 * t)
    test = seg.rise_test(ds).compute()
    assert bool(test["rose"].squeeze()) and not bool(test["plateau"].squeeze())
    assert np.isnan(seg.completion_time(ds, reference="plateau").values).all()
    data = fits.fit_data(ds).compute()
    assert float(data["t_end"].squeeze()) == t[-1]


def test_a_climb_that_levels_off_completes_where_it_reaches_the_fraction():
    t = np.arange(40.0)
    ds = _series(np.minimum(9.0 + 0.5 * t, 19.0))  # reaches 19 at t = 20, flat after
    # plateau 19: 0.9 of the rise 10 is reached at h = 18, t = 18
    assert float(seg.completion_time(ds, reference="plateau").squeeze()) == 18.0


def test_a_rise_below_one_diameter_is_not_significant():
    t = np.arange(100.0)
    rng = np.random.default_rng(0)
    small = _series(9.0 + np.minimum(0.1 * t, 0.8) + 0.01 * rng.normal(size=t.size))
    assert not bool(seg.rise_test(small)["rose"].squeeze())
    big = _series(9.0 + np.minimum(0.1 * t, 1.5) + 0.01 * rng.normal(size=t.size))
    assert bool(seg.rise_test(big)["rose"].squeeze())
    noisy = _series(9.0 + np.minimum(0.1 * t, 1.5) + 1.0 * rng.normal(size=t.size))
    assert not bool(seg.rise_test(noisy)["rose"].squeeze())


def test_steady_tail_and_spin_up_windows():
    v = np.concatenate([np.linspace(0.0, 10.0, 11), np.full(89, 10.0)])
    ds = _series(np.full(100, 9.0), v)
    assert float(windows.spinup_end(ds)) == 9.0  # first record with v >= 9
    mask = windows.tail_mask(ds["mean_vx"]).to_numpy()
    assert mask.sum() == 10 and mask[-10:].all()
    # Runs of different length: each run's own tail.
    two = xr.concat([ds["mean_vx"], ds["mean_vx"].where(ds["time"] < 50)], dim="run")
    m = windows.tail_mask(two).to_numpy()
    assert m[0, -10:].all() and m[1, 45:50].all() and m[1].sum() == 5


def test_runs_that_rose_are_pooled_alone():
    ds = _ar1_runs(5, phi=0.0, sigma=0.02)
    h = ds["mean_height_large"].to_numpy().copy()
    h[3:] = 8.0 + 0.02 * np.random.default_rng(1).normal(size=h[3:].shape)
    ds["mean_height_large"] = (("run", "time"), h)
    sq = fits.sqrt_law(ds, n_boot=100).compute()
    assert sq["rose"].to_numpy().tolist() == [True] * 3 + [False] * 2
    assert int(sq["n_rose"]) == 3 and int(sq["n_runs"]) == 5
    assert np.isnan(sq["alpha"][3:]).all()
    assert float(sq["alpha_pooled"]) == pytest.approx(0.45, rel=0.01)
