"""Cross-flow profiles: layer-averaged flow speed and spin against height (paper Figs. 12, 13).

A stored profile value ``q_layer(time, layer)`` is the mean of ``q`` over the grains whose
centre lay in the layer, accumulated over the ``profile_steps`` integration steps of the sample
interval; ``count_layer`` is the mean number of grains the layer held. The sum of ``q`` over
grains and steps is therefore ``q_layer * count_layer * profile_steps``, and the exact
time average over a window is

    <q>(layer) = sum_t q_layer * count_layer * profile_steps / sum_t count_layer * profile_steps

which is what `layer_profile` computes per run. Runs are then averaged with equal weight and
the standard error is the run-to-run spread; a single run is cut into contiguous time blocks
whose profiles serve as the samples instead.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import windows
from analysis.errors import AnalysisError
from datasets import schema

TIME, LAYER, RUN = schema.TIME, schema.LAYER, schema.RUN


# Layer variables that are per-step means over the whole layer (every step counts, empty
# or not); the others (vx_layer, omega_layer) are means over the grains in the layer.
PER_STEP_VARS = ("count_layer", "count_large_layer", "area_fraction_layer")


def _weights(ds: xr.Dataset, var: str = "vx_layer") -> xr.DataArray:
    """Weights of a record and layer (run, time, layer): grain-steps
    ``count_layer * profile_steps`` for a per-grain mean, steps ``profile_steps`` for a
    per-step quantity (`PER_STEP_VARS`), whose empty layers are zeros, not gaps."""
    if var in PER_STEP_VARS:
        steps = ds["profile_steps"] if "profile_steps" in ds else 1.0
        return steps * xr.ones_like(ds[var])
    w = ds["count_layer"]
    if "profile_steps" in ds:
        w = w * ds["profile_steps"]
    return w


def _weighted_sums(q: xr.DataArray, w: xr.DataArray, dim: str | list[str]
                   ) -> tuple[xr.DataArray, xr.DataArray]:
    # Empty layers may hold NaN (0/0 in the sampler): they carry no weight.
    qw = (q * w).where(w > 0)
    return qw.sum(dim, skipna=True), w.where(w > 0).sum(dim, skipna=True)


def per_run_profile(ds: xr.Dataset, var: str = "vx_layer", *, t_min: float | None = None,
                    t_max: float | None = None) -> xr.DataArray:
    """Time-averaged, count-weighted profile of one layer variable, one per run.

    Parameters
    ----------
    ds : xarray.Dataset
        Run(s) with ``var``, ``count_layer`` and (optionally) ``profile_steps``.
    var : str
        A ``(time, layer)`` variable: ``vx_layer``, ``omega_layer``, ``area_fraction_layer``...
    t_min, t_max : float, optional
        Time window [reduced time since the tilt]; records before the tilt are dropped.

    Returns
    -------
    xarray.DataArray, dims (run, layer), lazy
        NaN in layers that held no grain in the window.
    """
    runs = ens.as_runs(ds)
    ens.require(runs, var, "count_layer", why=f"needed for the {var} profile")
    win = ens.time_window(runs, t_min, t_max)
    num, den = _weighted_sums(win[var], _weights(win, var), TIME)
    prof = num / den.where(den > 0)
    return prof.assign_attrs(ens.units_attrs(runs[var], t_min=_f(t_min), t_max=_f(t_max)))


def layer_profile(ds: xr.Dataset, var: str = "vx_layer", *, t_min: float | None = None,
                  t_max: float | None = None, n_blocks: int = 10, by: str | None = None,
                  skip_spinup: bool = False) -> xr.Dataset:
    """Ensemble profile of a layer variable against height, with standard errors.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many (``run`` dimension), as from `datasets.open_runs`.
    var : str
        Layer variable to average (``vx_layer``, ``omega_layer``, ...).
    t_min, t_max : float, optional
        Time window [reduced time since the tilt], inclusive.
    n_blocks : int
        Number of contiguous time blocks used for the error of a single run (group).
    by : str, optional
        Run parameter to group on (e.g. ``beta_deg``): one profile per group
        (`analysis.ensemble.groups`: runs of different scenes are never averaged together).
    skip_spinup : bool
        Also leave out the spin-up (`analysis.windows.spinup_end`): the window of a group
        starts where the last of its runs has finished spinning up.

    Returns
    -------
    xarray.Dataset, lazy
        ``avg`` (mean) and ``sem`` with dims ([group,] layer) [units of `var`]; ``n`` (runs,
        or blocks, per layer); ``count`` (mean grains per layer over the window and runs);
        ``t_first``, ``t_last`` (the window used: every run of a group is averaged over the
        same records, up to the end of its shortest run). Attributes give the variable,
        the window asked for, the weighting and the error method (``error_method`` is
        "runs" or "time blocks").
    """
    runs = ens.as_runs(ds)
    return ens.apply_groups(runs, by, lambda sub: _ensemble_profile(
        sub, var, t_min, t_max, n_blocks, skip_spinup))


def _ensemble_profile(runs: xr.Dataset, var: str, t_min, t_max, n_blocks: int,
                      skip_spinup: bool) -> xr.Dataset:
    ens.require(runs, var, "count_layer", why=f"needed for the {var} profile")
    win = ens.time_window(runs, t_min, t_max)
    # One window for every run of the group: up to the last record of its shortest run
    # (and, skipping the spin-up, from the end of its slowest spin-up).
    marker = win["profile_steps"] if "profile_steps" in win else win[var].isel({LAYER: 0})
    t_start = windows.spinup_end(runs).max(RUN) if skip_spinup else None
    nr = ens.n_runs(win)
    if nr == 1:
        # A single run: its own records (one small series is read to find them).
        keep = marker.isel({RUN: 0}).notnull()
        if t_start is not None:
            keep = keep & (win[TIME] >= t_start)
        win = win.isel({TIME: np.flatnonzero(keep.to_numpy())})
        if win.sizes[TIME] == 0:
            raise AnalysisError("no records after the spin-up in the time window")
        marker = win["profile_steps"] if "profile_steps" in win else win[var].isel(
            {LAYER: 0})
    t_common = windows.last_time(marker).min(RUN)
    inside = win[TIME] <= t_common
    if t_start is not None:
        inside = inside & (win[TIME] >= t_start)
    w = _weights(win, var).where(inside, 0.0)
    if nr > 1:
        num, den = _weighted_sums(win[var], w, TIME)
        samples = num / den.where(den > 0)
        out = ens.mean_and_sem(samples, RUN)
        method, n_samples = "runs", nr
    else:
        nt = win.sizes[TIME]
        if nt < 2:
            raise AnalysisError("a single run needs at least 2 records in the window for "
                                "block errors")
        blocks = xr.DataArray(ens.block_labels(nt, n_blocks), dims=TIME, name="block")
        q = win[var].isel({RUN: 0}, drop=True)
        wb = w.isel({RUN: 0}, drop=True)
        num = (q * wb).where(wb > 0).groupby(blocks).sum(skipna=True)
        den = wb.where(wb > 0).groupby(blocks).sum(skipna=True)
        samples = num / den.where(den > 0)
        out = ens.mean_and_sem(samples, "block")
        method, n_samples = "time blocks", int(blocks.max()) + 1
    count = win["count_layer"].where(inside).mean([RUN, TIME])
    out["count"] = count.assign_attrs(long_name="mean number of grains in the layer",
                                      units="1")
    if "layer_bounds" in runs.coords or "layer_bounds" in runs:
        bounds = runs["layer_bounds"].isel({RUN: 0}, missing_dims="ignore")
        out = out.assign_coords(layer_bounds=bounds.reset_coords(drop=True))
    src = runs[var]
    out["avg"].attrs = ens.units_attrs(src)
    out["sem"].attrs = {"long_name": f"standard error of the mean ({method})", "units": "1"}
    t_used = win[TIME].where(inside & (marker.notnull().any(RUN)))
    out["t_first"] = t_used.min(TIME).assign_attrs(long_name="first record averaged",
                                                   units="1")
    out["t_last"] = t_used.max(TIME).assign_attrs(long_name="last record averaged", units="1")
    out.attrs = ens.units_attrs(
        src, variable=var, t_min=_f(t_min), t_max=_f(t_max), error_method=method,
        window="the records in [t_min, t_max] up to the last record of the group's shortest "
               "run (t_first .. t_last)" + (", after the spin-up of every run ("
                                            + windows.RULES["spinup"] + ")"
                                            if skip_spinup else ""),
        skip_spinup=int(skip_spinup),
        n_error_samples=n_samples,
        weighting=("profile_steps (steps per record: a per-step quantity)" if var in PER_STEP_VARS
                   else "count_layer * profile_steps (grain-steps per layer and record)"),
        averaging="exact time average per run (or block); equal-weight mean over runs "
                  "(or blocks); sem = std(ddof=1)/sqrt(n)",
    )
    return out


def velocity_profile(ds: xr.Dataset, **kwargs) -> xr.Dataset:
    """Layer-averaged downstream velocity against height (paper Fig. 12).

    Keyword arguments are those of `layer_profile`; see there for the result.
    """
    out = layer_profile(ds, "vx_layer", **kwargs)
    out.attrs["long_name"] = "layer-averaged flow speed"
    return out


def spin_profile(ds: xr.Dataset, **kwargs) -> xr.Dataset:
    """Layer-averaged angular velocity (counter-clockwise positive) against height (Fig. 13).

    Raises
    ------
    AnalysisError
        For runs without rotation (their files hold no ``omega_layer``).
    """
    if "omega_layer" not in ds:
        raise AnalysisError("the runs have no omega_layer: angular velocity is only recorded "
                            "for runs with rotation")
    out = layer_profile(ds, "omega_layer", **kwargs)
    out.attrs["long_name"] = "layer-averaged angular velocity"
    return out


def _f(v):
    return None if v is None else float(v)
