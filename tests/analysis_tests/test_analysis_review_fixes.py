"""Regressions found in review: runs that do not rise, and per-step layer quantities."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from analysis import fits, profiles
from analysis import segregation as seg


def _series(h):
    t = np.arange(float(len(h)))
    return xr.Dataset({"mean_height_large": ("time", np.asarray(h, float)),
                       "mean_downstream_distance": ("time", 5.0 * t)}, coords={"time": t})


def test_a_run_that_sinks_never_completes():
    t = np.arange(20.0)
    ds = _series(9.0 - 0.05 * t + 0.01 * np.sin(t))
    assert np.isnan(seg.completion_time(ds, reference="plateau").values).all()
    data = fits.fit_data(ds, reference="plateau").compute()
    assert not bool(data["completed"].squeeze())
    assert float(data["t_end"].squeeze()) == t[-1]  # the fit range runs to the last record


def test_a_rising_run_completes_where_it_reaches_the_fraction():
    ds = _series(9.0 + 0.5 * np.arange(20.0))
    # plateau = mean of the last 2 records = 18.25; 0.9 of the rise 9.25 is reached at t = 17
    assert float(seg.completion_time(ds, reference="plateau").squeeze()) == 17.0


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
