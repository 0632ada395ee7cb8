"""Segregation curves: large-grain height and flow speed against time and distance.

Paper Figs. 1-4 and 7-10: mean (and minimum) height of the large grains against time and
against the mean downstream distance, the mean flow speed against time, and the flow speed
against the mean large-grain height (Fig. 9). Also the segregation time: when the large
grains' mean height first reaches a stated fraction of the surface height (or of its own
final plateau).

Records before the tilt (``time < 0``) are always dropped. Each curve is an ensemble mean
over runs at equal times, with the standard error of the run-to-run spread.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis.errors import AnalysisError
from datasets import schema

TIME, RUN = schema.TIME, schema.RUN

#: Which large-grain height statistic lives in which variable.
HEIGHT_VARS = {"mean": "mean_height_large", "min": "min_height_large"}
REFERENCES = ("surface", "plateau")


def large_height(ds: xr.Dataset, stat: str = "mean", *, relative: bool = False,
                 t_min: float | None = None, t_max: float | None = None) -> xr.DataArray:
    """Per-run large-grain height series.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    stat : {"mean", "min"}
        Mean or minimum height of the large grains.
    relative : bool
        Return the rise above the value at the first record at or after the tilt.
    t_min, t_max : float, optional
        Time window; records before the tilt are dropped.

    Returns
    -------
    xarray.DataArray, dims (run, time), lazy
        Height above the line through the base disk centres [small-grain diameters].
    """
    var = _height_var(stat)
    runs = ens.as_runs(ds)
    ens.require(runs, var)
    h0 = ens.time_window(runs)[var].isel({TIME: 0}, drop=True)
    h = ens.time_window(runs, t_min, t_max)[var]
    if relative:
        h = (h - h0).assign_attrs(long_name=f"rise of the {stat} large-grain height since "
                                            "the tilt")
    else:
        h = h.assign_attrs(runs[var].attrs)
    return h.assign_attrs(ens.units_attrs(h, relative=int(relative), statistic=stat))


def time_series(ds: xr.Dataset, var: str, *, t_min: float | None = None,
                t_max: float | None = None, by: str | None = None,
                relative: bool = False) -> xr.Dataset:
    """Ensemble mean and standard error of a per-record scalar against time.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    var : str
        A ``(time)`` variable of the schema (``mean_vx``, ``mean_height_large``,
        ``surface_height``, ...).
    t_min, t_max : float, optional
        Time window [reduced time since the tilt].
    by : str, optional
        Run coordinate to group on: one curve per value.
    relative : bool
        Subtract each run's value at the first record after the tilt first.

    Returns
    -------
    xarray.Dataset, lazy
        ``avg``, ``sem``, ``n`` with dims ([by,] time).
    """
    runs = ens.as_runs(ds)
    ens.require(runs, var)

    def one(sub: xr.Dataset) -> xr.Dataset:
        q = ens.time_window(sub, t_min, t_max)[var]
        if relative:
            q = q - ens.time_window(sub)[var].isel({TIME: 0}, drop=True)
        out = ens.mean_and_sem(q.assign_attrs(sub[var].attrs), RUN)
        out.attrs = ens.units_attrs(sub[var], variable=var, t_min=_f(t_min), t_max=_f(t_max),
                                    relative=int(relative), n_runs=ens.n_runs(sub),
                                    error_method="runs (std ddof=1 / sqrt(n))")
        return out

    return ens.apply_by(runs, by, one)


def height_vs_time(ds: xr.Dataset, stat: str = "mean", **kwargs) -> xr.Dataset:
    """Mean or minimum large-grain height against time (Figs. 1, 2, 7, 10, 11).

    Keyword arguments as in `time_series`.
    """
    out = time_series(ds, _height_var(stat), **kwargs)
    out.attrs["statistic"] = stat
    return out


def flow_speed(ds: xr.Dataset, **kwargs) -> xr.Dataset:
    """Mean downstream velocity of all grains against time (Figs. 3, 8).

    Keyword arguments as in `time_series`.
    """
    return time_series(ds, "mean_vx", **kwargs)


def height_vs_distance(ds: xr.Dataset, stat: str = "mean", *, x: np.ndarray | None = None,
                       relative: bool = False, t_min: float | None = None,
                       t_max: float | None = None, by: str | None = None) -> xr.Dataset:
    """Large-grain height against mean downstream distance (Fig. 4).

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    stat : {"mean", "min"}
        Height statistic.
    x : (n,) array, optional
        Distances at which to average the runs: each run's h(x) is linearly interpolated
        there (NaN beyond the distance the run reached). Without it the curve is
        parametric in time: the ensemble means of x(t) and h(t) at equal times.
    relative : bool
        Use the rise above each run's height at the tilt.
    t_min, t_max : float, optional
        Time window.
    by : str, optional
        Run coordinate to group on.

    Returns
    -------
    xarray.Dataset, lazy
        ``avg``, ``sem``, ``n`` (height) and, for the parametric form, ``distance`` and
        ``distance_sem`` along ``time``; with `x`, along a ``distance`` dimension.
    """
    var = _height_var(stat)
    runs = ens.as_runs(ds)
    ens.require(runs, var, "mean_downstream_distance")

    def one(sub: xr.Dataset) -> xr.Dataset:
        h = large_height(sub, stat, relative=relative, t_min=t_min, t_max=t_max)
        xd = ens.time_window(sub, t_min, t_max)["mean_downstream_distance"]
        if x is None:
            out = ens.mean_and_sem(h, RUN)
            xs = ens.mean_and_sem(xd, RUN)
            out["distance"] = xs["avg"].assign_attrs(sub["mean_downstream_distance"].attrs)
            out["distance_sem"] = xs["sem"]
            form = "parametric in time: ensemble means of x(t) and h(t) at equal times"
        else:
            grid = xr.DataArray(np.asarray(x, dtype=float), dims="distance", name="distance")
            hx = xr.apply_ufunc(
                _interp_monotone, xd, h, grid,
                input_core_dims=[[TIME], [TIME], ["distance"]],
                output_core_dims=[["distance"]], vectorize=True, dask="parallelized",
                output_dtypes=[float])
            out = ens.mean_and_sem(hx, RUN).assign_coords(distance=grid)
            out["distance"].attrs = dict(sub["mean_downstream_distance"].attrs)
            form = "interpolated onto the given distances, then averaged over runs"
        out["avg"].attrs = dict(h.attrs)
        out.attrs = ens.units_attrs(h, statistic=stat, relative=int(relative), form=form,
                                    t_min=_f(t_min), t_max=_f(t_max),
                                    n_runs=ens.n_runs(sub))
        return out

    return ens.apply_by(runs, by, one)


def speed_vs_height(ds: xr.Dataset, *, t_min: float | None = None,
                    t_max: float | None = None, by: str | None = None) -> xr.Dataset:
    """Flow speed against mean large-grain height, parametric in time (Fig. 9).

    Returns
    -------
    xarray.Dataset, lazy
        ``avg``, ``sem``, ``n`` of the flow speed and ``height``, ``height_sem`` of the
        mean large-grain height, all along ``time`` (ensemble means at equal times).
    """
    runs = ens.as_runs(ds)
    ens.require(runs, "mean_vx", "mean_height_large")

    def one(sub: xr.Dataset) -> xr.Dataset:
        win = ens.time_window(sub, t_min, t_max)
        out = ens.mean_and_sem(win["mean_vx"].assign_attrs(sub["mean_vx"].attrs), RUN)
        hs = ens.mean_and_sem(win["mean_height_large"], RUN)
        out["height"] = hs["avg"].assign_attrs(sub["mean_height_large"].attrs)
        out["height_sem"] = hs["sem"]
        out.attrs = ens.units_attrs(sub["mean_vx"], t_min=_f(t_min), t_max=_f(t_max),
                                    form="parametric in time", n_runs=ens.n_runs(sub))
        return out

    return ens.apply_by(runs, by, one)


def completion_time(ds: xr.Dataset, *, fraction: float = 0.9, reference: str = "surface",
                    stat: str = "mean", plateau_window: float = 0.1) -> xr.DataArray:
    """First time the large grains' height reaches a fraction of its target, per run.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    fraction : float
        The stated fraction, in (0, 1].
    reference : {"surface", "plateau"}
        "surface": the first record with ``h(t) >= fraction * surface_height(t)``.
        "plateau": the first record with ``h(t) - h(0) >= fraction * (h_final - h(0))``,
        where ``h_final`` is the mean of h over the last `plateau_window` of the records;
        NaN for a run whose ``h_final - h(0)`` is within twice the scatter of those
        records (it did not rise).
    stat : {"mean", "min"}
        Height statistic.
    plateau_window : float
        Fraction of the records (at the end, at least one) that define the plateau.

    Returns
    -------
    xarray.DataArray, dims (run,), lazy
        Time [reduced time since the tilt]; NaN for a run that never reaches the target.
    """
    if not 0 < fraction <= 1:
        raise AnalysisError(f"fraction = {fraction} must lie in (0, 1]")
    if reference not in REFERENCES:
        raise AnalysisError(f"reference = {reference!r} must be one of {REFERENCES}")
    var = _height_var(stat)
    runs = ens.as_runs(ds)
    win = ens.time_window(runs)
    if reference == "surface":
        ens.require(win, var, "surface_height")
        reached = win[var] >= fraction * win["surface_height"]
        rule = f"{var} >= {fraction:g} * surface_height"
    else:
        ens.require(win, var)
        h = win[var]
        n_tail = max(1, int(round(plateau_window * win.sizes[TIME])))
        tail = h.isel({TIME: slice(-n_tail, None)})
        plateau = tail.mean(TIME)
        h0 = h.isel({TIME: 0}, drop=True)
        # A run whose plateau is not above its start by more than the tail's own scatter
        # did not rise: without this, h - h0 >= fraction * (plateau - h0) holds at t = 0.
        rose = (plateau - h0) > 2 * tail.std(TIME)
        reached = ((h - h0) >= fraction * (plateau - h0)) & rose
        rule = (f"{var} - {var}(0) >= {fraction:g} * (plateau - {var}(0)), plateau = mean over "
                f"the last {n_tail} records; never met when plateau - {var}(0) <= 2 x the "
                f"standard deviation over those records (no rise)")
    t = ens.first_finite_time(reached)
    return t.assign_attrs(long_name="segregation time", units="1",
                          units_comment=ens.REDUCED_UNITS, fraction=float(fraction),
                          reference=reference, statistic=stat, rule=rule,
                          comment="first record meeting the rule; NaN: never met")


def segregation_time(ds: xr.Dataset, *, fraction: float = 0.9, reference: str = "surface",
                     stat: str = "mean", by: str | None = None) -> xr.Dataset:
    """Segregation time per run and its ensemble mean over runs (optionally by group).

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    fraction, reference, stat
        As in `completion_time` (default: mean height reaching 0.9 of the surface height).
    by : str, optional
        Run coordinate to group on.

    Returns
    -------
    xarray.Dataset, lazy
        ``t_seg`` (run); ``avg``, ``sem``, ``n`` over the runs that segregated
        ([by]); ``n_runs`` ([by]).
    """
    t = completion_time(ds, fraction=fraction, reference=reference, stat=stat)
    stats = ens.over_runs(t, by=by)
    runs = ens.as_runs(ds)
    ones = xr.ones_like(t, dtype=np.int64)
    total = ones.groupby(runs[by]).sum() if by else ones.sum(RUN)
    out = ens.merge_per_run(t.rename("t_seg").to_dataset(), stats.assign(n_runs=total), by)
    out.attrs = dict(t.attrs)
    return out


def _height_var(stat: str) -> str:
    try:
        return HEIGHT_VARS[stat]
    except KeyError:
        raise AnalysisError(f"stat = {stat!r} must be one of {tuple(HEIGHT_VARS)}") from None


def _interp_monotone(xp: np.ndarray, fp: np.ndarray, x: np.ndarray) -> np.ndarray:
    """np.interp on the finite points of one run, x made non-decreasing (NaN outside)."""
    ok = np.isfinite(xp) & np.isfinite(fp)
    if ok.sum() < 2:
        return np.full(x.shape, np.nan)
    xp_ok = np.maximum.accumulate(xp[ok])
    return np.interp(x, xp_ok, fp[ok], left=np.nan, right=np.nan)


def _f(v):
    return None if v is None else float(v)
