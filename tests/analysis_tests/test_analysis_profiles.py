"""Cross-flow profiles recover planted linear shear and constant spin, weighted exactly."""

from __future__ import annotations

import dask.array as da
import numpy as np
import pytest
import xarray as xr
from analysis_plants import BETA_PLANTS, N_SEEDS

from analysis import AnalysisError, profiles, synthetic


def _slope(res):
    z, v = res["layer"].to_numpy(), res["avg"].to_numpy()
    ok = np.isfinite(v)
    return np.polyfit(z[ok], v[ok], 1)[0]


def test_linear_velocity_profile_recovered_over_runs(opened, beta_runs):
    ds = opened.runs(beta_runs[:N_SEEDS])  # beta = 20 only
    res = profiles.velocity_profile(ds, t_min=50.0)
    assert isinstance(res["avg"].data, da.Array), "profiles must stay lazy"
    res = res.compute()
    assert _slope(res) == pytest.approx(BETA_PLANTS[20.0]["shear_rate"], abs=1e-3)
    assert res.attrs["error_method"] == "runs"
    filled = res["count"] > 0
    assert (res["n"].where(filled, N_SEEDS) == N_SEEDS).all()
    sem = res["sem"].where(filled).to_numpy()
    assert np.all(sem[np.isfinite(sem)] > 0) and np.isfinite(sem).sum() > 20
    # Empty layers above the surface are NaN, not zero.
    assert np.isnan(res["avg"].where(~filled, drop=True)).all()
    assert res.attrs["t_min"] == 50.0 and res.attrs["units"] == "1"


def test_profiles_grouped_by_beta(opened, beta_runs):
    res = profiles.velocity_profile(opened.runs(beta_runs), by="beta_deg").compute()
    assert list(res["beta_deg"].to_numpy()) == sorted(BETA_PLANTS)
    assert (res["n_runs"] == N_SEEDS).all() and (res["t_last"] == 400.0).all()
    for beta, plant in BETA_PLANTS.items():
        sub = res.sel(beta_deg=beta)
        assert _slope(sub) == pytest.approx(plant["shear_rate"], abs=1e-3)
        assert int(sub["n"].max()) == N_SEEDS


def test_single_run_uses_time_blocks(opened, exact_run):
    path, run = exact_run
    res = profiles.velocity_profile(opened.run(path), t_min=100.0, n_blocks=5).compute()
    assert res.attrs["error_method"] == "time blocks"
    assert res.attrs["n_error_samples"] == 5
    z = res["layer"].to_numpy()
    filled = z < run.surface
    np.testing.assert_allclose(res["avg"].to_numpy()[filled], run.shear_rate * z[filled])
    np.testing.assert_allclose(res["sem"].to_numpy()[filled], 0.0, atol=1e-12)


def test_spin_profile_constant(opened, beta_runs):
    res = profiles.spin_profile(opened.runs(beta_runs[:2])).compute()
    v = res["avg"].to_numpy()
    np.testing.assert_allclose(v[np.isfinite(v)], -0.05, atol=0.01)


def test_weights_are_count_times_profile_steps():
    run = synthetic.SyntheticRun(n_small=10, n_large=0, n_time=3, n_layer=2, surface=2.0,
                                 t_end=2.0)
    ds = synthetic.to_dataset(run)
    # Layer 0: values 1, 2, 4 over the records; counts 1, 3, 0.5; steps 10, 10, 40.
    ds["vx_layer"][:, 0] = [1.0, 2.0, 4.0]
    ds["count_layer"][:, 0] = [1.0, 3.0, 0.5]
    ds["profile_steps"][:] = [10, 10, 40]
    res = profiles.velocity_profile(ds.chunk(), n_blocks=1).compute()
    expected = (1 * 1 * 10 + 2 * 3 * 10 + 4 * 0.5 * 40) / (1 * 10 + 3 * 10 + 0.5 * 40)
    assert float(res["avg"][0]) == pytest.approx(expected)
    # Records before the tilt never count.
    ds2 = ds.assign_coords(time=[-1.0, 1.0, 2.0])
    res2 = profiles.velocity_profile(ds2, n_blocks=1).compute()
    assert float(res2["avg"][0]) == pytest.approx((2 * 3 * 10 + 4 * 0.5 * 40) / (30 + 20))


def test_spin_profile_needs_rotation(opened, norot_run):
    with pytest.raises(AnalysisError, match="omega_layer"):
        profiles.spin_profile(opened.run(norot_run))


def test_empty_window_is_an_error(opened, exact_run):
    with pytest.raises(AnalysisError, match="no records in the time window"):
        profiles.velocity_profile(opened.run(exact_run[0]), t_min=1e6)


def test_per_step_layer_quantities_count_their_empty_records_as_zero():
    # layer 1 is empty in the first interval: its mean area fraction over both is 0.1
    ds = xr.Dataset({
        "area_fraction_layer": (("time", "layer"), [[0.5, 0.0], [0.5, 0.2]]),
        "count_layer": (("time", "layer"), [[10.0, 0.0], [10.0, 2.0]]),
        "vx_layer": (("time", "layer"), [[1.0, np.nan], [3.0, 4.0]]),
        "profile_steps": ("time", [100, 100]),
    }, coords={"time": [1.0, 2.0], "layer": [0.5, 1.5]})
    area = profiles.per_run_profile(ds, "area_fraction_layer").squeeze().values
    np.testing.assert_allclose(area, [0.5, 0.1])
    # a per-grain mean is still weighted by grain-steps: layer 1 holds grains only at t = 2
    vx = profiles.per_run_profile(ds, "vx_layer").squeeze().values
    np.testing.assert_allclose(vx, [2.0, 4.0])


@pytest.mark.parametrize("var", profiles.PER_STEP_VARS)
def test_every_per_step_variable_is_weighted_by_steps(var):
    data = {"count_layer": (("time", "layer"), [[5.0], [0.0]]),
            "profile_steps": ("time", [10, 30])}
    data[var] = (("time", "layer"), [[2.0], [0.0]])  # replaces count_layer when var is it
    ds = xr.Dataset(data, coords={"time": [1.0, 2.0]})
    np.testing.assert_allclose(profiles.per_run_profile(ds, var).squeeze(), 0.5)
