"""Segregation curves: large-grain height and flow speed against time and distance.

Paper Figs. 1-4 and 7-10: mean (and minimum) height of the large grains against time and
against the mean downstream distance, the mean flow speed against time, and the flow speed
against the mean large-grain height (Fig. 9). Also the segregation time: when the large
grains' mean height first reaches a stated fraction of the surface height (or of its own
final plateau).

Records before the tilt (``time < 0``) are always dropped. Each curve is an ensemble mean
over the runs of one scene (and value of ``by``) at equal times, with the standard error of
the run-to-run spread and the number of runs ``n`` behind each mean; by default a curve
stops where the shortest run of its group ends, so that its membership never changes.
Whether the large grains rose at all, and whether their climb ended, is decided per run by
`rise_test` (rules in `analysis.windows`).
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import windows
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
    h0 = ens.series(ens.time_window(runs)[var]).isel({TIME: 0}, drop=True)
    h = ens.series(ens.time_window(runs, t_min, t_max)[var])
    if relative:
        h = (h - h0).assign_attrs(long_name=f"rise of the {stat} large-grain height since "
                                            "the tilt")
    else:
        h = h.assign_attrs(runs[var].attrs)
    return h.assign_attrs(ens.units_attrs(h, relative=int(relative), statistic=stat))


def time_series(ds: xr.Dataset, var: str, *, t_min: float | None = None,
                t_max: float | None = None, by: str | None = None,
                relative: bool = False, common: bool = True) -> xr.Dataset:
    """Ensemble mean and standard error of a per-record scalar against time.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many. Runs of different scenes are never averaged together: give `by`,
        or an `AnalysisError` names what differs.
    var : str
        A ``(time)`` variable of the schema (``mean_vx``, ``mean_height_large``,
        ``surface_height``, ...).
    t_min, t_max : float, optional
        Time window [reduced time since the tilt].
    by : str, optional
        Run parameter to group on (`analysis.ensemble.resolve_param`): one curve per group.
    relative : bool
        Subtract each run's value at the first record after the tilt first.
    common : bool
        True (default): a mean only at times where every run of its group has a record
        (the curve stops where the shortest run ends); False: at every time with data,
        ``n`` giving the number of runs in each mean.

    Returns
    -------
    xarray.Dataset, lazy
        ``avg``, ``sem``, ``n`` (runs with a record at that time) with dims ([group,] time).
    """
    runs = ens.as_runs(ds)
    ens.require(runs, var)

    def one(sub: xr.Dataset) -> xr.Dataset:
        q = ens.series(ens.time_window(sub, t_min, t_max)[var])
        if relative:
            q = q - ens.series(ens.time_window(sub)[var]).isel({TIME: 0}, drop=True)
        out = ens.mean_over_runs(q.assign_attrs(sub[var].attrs), common=common)
        out["avg"].attrs = dict(sub[var].attrs)
        out.attrs = ens.units_attrs(sub[var], variable=var, t_min=_f(t_min), t_max=_f(t_max),
                                    relative=int(relative), membership=out.attrs["membership"],
                                    error_method="runs (std ddof=1 / sqrt(n))")
        return out

    return ens.apply_groups(runs, by, one)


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
                       t_max: float | None = None, by: str | None = None,
                       common: bool = True) -> xr.Dataset:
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
        Run parameter to group on.
    common : bool
        As in `time_series`: means only where every run of the group has data.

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
        xd = ens.series(ens.time_window(sub, t_min, t_max)["mean_downstream_distance"])
        if x is None:
            out = ens.mean_over_runs(h, common=common)
            xs = ens.mean_over_runs(xd, common=common)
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
            out = ens.mean_over_runs(hx, common=common).assign_coords(distance=grid)
            out["distance"].attrs = dict(sub["mean_downstream_distance"].attrs)
            form = "interpolated onto the given distances, then averaged over runs"
        membership = out.attrs["membership"]
        out["avg"].attrs = dict(h.attrs)
        out.attrs = ens.units_attrs(h, statistic=stat, relative=int(relative), form=form,
                                    t_min=_f(t_min), t_max=_f(t_max), membership=membership)
        return out

    return ens.apply_groups(runs, by, one)


def speed_vs_height(ds: xr.Dataset, *, bins=None, t_min: float | None = None,
                    t_max: float | None = None, by: str | None = None,
                    skip_spinup: bool = True) -> xr.Dataset:
    """Flow speed against the mean large-grain height, binned in height (Fig. 9).

    Each run's records are put in bins of its mean large-grain height; the run's speed in a
    bin is the mean over its records there, and the curve is the mean over the runs that
    visited the bin (standard error from the run-to-run spread; none for a single run).

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    bins : array of bin edges, optional
        Height bins [small-grain diameters]; by default the layers of the run files (one
        small-grain diameter wide).
    t_min, t_max : float, optional
        Time window.
    by : str, optional
        Run parameter to group on.
    skip_spinup : bool
        Leave out each run's spin-up (`analysis.windows.spinup_end`), where the speed has
        not saturated yet at the initial heights.

    Returns
    -------
    xarray.Dataset, lazy
        Along ``height`` (bin centres, with ``height_bounds``): ``avg``, ``sem`` of the flow
        speed, ``n`` (runs with records in the bin), ``records`` (records in the bin, all
        runs).
    """
    runs = ens.as_runs(ds)
    ens.require(runs, "mean_vx", "mean_height_large")
    edges = _height_bins(runs, bins)
    centres = 0.5 * (edges[1:] + edges[:-1])

    def one(sub: xr.Dataset) -> xr.Dataset:
        win = ens.time_window(sub, t_min, t_max)
        v, h = ens.series(win["mean_vx"]), ens.series(win["mean_height_large"])
        if skip_spinup:
            t_spin = windows.spinup_end(sub)
            keep = win[TIME] >= t_spin
            v = v.where(keep)
        per = xr.apply_ufunc(
            _bin_means, h, v, input_core_dims=[[TIME], [TIME]],
            output_core_dims=[["height", "bin_stat"]], vectorize=True, dask="parallelized",
            output_dtypes=[float], kwargs={"edges": edges},
            dask_gufunc_kwargs={"output_sizes": {"height": centres.size, "bin_stat": 2},
                                "allow_rechunk": True})
        means, counts = per.isel(bin_stat=0), per.isel(bin_stat=1)
        out = ens.mean_and_sem(means, RUN)
        out["records"] = counts.sum(RUN).assign_attrs(long_name="records in the bin")
        out["avg"].attrs = dict(sub["mean_vx"].attrs)
        out.attrs = ens.units_attrs(
            sub["mean_vx"], variable="mean_vx", t_min=_f(t_min), t_max=_f(t_max),
            form="binned in the mean large-grain height: per-run bin means, then the mean "
                 "over the runs that visited the bin",
            spinup=("left out: " + windows.RULES["spinup"]) if skip_spinup else "included")
        return out

    out = ens.apply_groups(runs, by, one)
    out = out.assign_coords(height=("height", centres, {
        "long_name": "mean height of the large grains (bin centre)", "units": "1",
        "bounds": "height_bounds"}))
    return out.assign_coords(height_bounds=(("height", "nv"), np.column_stack(
        [edges[:-1], edges[1:]])))


def _height_bins(runs: xr.Dataset, bins) -> np.ndarray:
    if bins is not None:
        edges = np.asarray(bins, dtype=float)
        if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
            raise AnalysisError("bins must be increasing bin edges (at least two)")
        return edges
    if "layer_bounds" in runs.variables:
        lb = runs["layer_bounds"]
        lb = lb.isel({RUN: 0}) if RUN in lb.dims else lb
        lb = np.asarray(lb.to_numpy(), dtype=float)
        lb = lb[np.isfinite(lb).all(axis=1)]
        if lb.size:
            return np.concatenate([lb[:, 0], lb[-1:, 1]])
    return np.arange(0.0, 101.0)


def _bin_means(h: np.ndarray, v: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(n_bins, 2): mean of `v` over the records whose `h` lies in each bin, and the count."""
    ok = np.isfinite(h) & np.isfinite(v)
    counts, _ = np.histogram(h[ok], bins=edges)
    sums, _ = np.histogram(h[ok], bins=edges, weights=v[ok])
    with np.errstate(invalid="ignore", divide="ignore"):
        means = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return np.column_stack([means, counts.astype(float)])


# --- did the large grains rise, and did the climb end? ------------------------------------------

RISE_FIELDS = ("rise", "rise_se", "rose", "plateau", "plateau_step", "plateau_step_se",
               "tau_tail", "n_tail")


def rise_test(ds: xr.Dataset, stat: str = "mean") -> xr.Dataset:
    """Per run: did the large grains rise significantly, and did their climb end on a plateau?

    Rules (`analysis.windows.RULES`, "rise" and "plateau"):

    - **rise**: the large-grain height ``h`` rises from the first record after the tilt to
      the mean over the steady tail by ``rise``; its standard error combines the
      fluctuation ``s`` of one record (the start) and the error of the tail mean,
      ``s sqrt(tau / n_tail)``; ``s`` and the autocorrelation time ``tau`` come from the
      steady tail and the block of as many records before it, each detrended on its own.
      The rise is significant when ``rise >= MIN_RISE`` (one small-grain diameter: the
      whole bed dilates by about half a diameter when it starts to flow, which lifts the
      large grains without any segregation) and ``rise > Z_RISE * rise_se`` (3).
    - **plateau**: the mean of ``h`` over the steady tail and over the block of as many
      records before it differ by ``plateau_step``, at most ``Z_PLATEAU`` (2) standard
      errors, ``s sqrt(2 tau / n_tail)``.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many, with the height variable.
    stat : {"mean", "min"}
        Which large-grain height.

    Returns
    -------
    xarray.Dataset, dims (run,), lazy
        ``rise``, ``rise_se`` [d], ``rose`` (bool), ``plateau`` (bool), ``plateau_step``,
        ``plateau_step_se`` [d], ``tau_tail`` [records], ``n_tail``.
    """
    var = _height_var(stat)
    runs = ens.as_runs(ds)
    ens.require(runs, var)
    win = windows.after_tilt(runs)
    res = xr.apply_ufunc(
        _rise_1d, ens.series(win[var]), input_core_dims=[[TIME]], output_core_dims=[["rise_stat"]],
        vectorize=True, dask="parallelized", output_dtypes=[float],
        kwargs={"t": win[TIME].to_numpy()},
        dask_gufunc_kwargs={"output_sizes": {"rise_stat": len(RISE_FIELDS)},
                            "allow_rechunk": True})
    out = xr.Dataset({f: res.isel(rise_stat=i, drop=True) for i, f in enumerate(RISE_FIELDS)})
    out["rose"] = (out["rose"] > 0).assign_attrs(long_name="the large grains rose "
                                                           "significantly", rule=windows.RULES["rise"])
    out["plateau"] = (out["plateau"] > 0).assign_attrs(
        long_name="the climb ended on a plateau", rule=windows.RULES["plateau"])
    length = {"units": "1", "units_comment": ens.REDUCED_UNITS}
    out["rise"].attrs = {"long_name": f"rise of the {stat} large-grain height from the tilt "
                                      "to the steady tail", **length}
    out["rise_se"].attrs = {"long_name": "standard error of the rise (time-correlated "
                                         "records)", **length}
    out["plateau_step"].attrs = {"long_name": "steady-tail mean minus the mean of the block "
                                              "before it", **length}
    out["plateau_step_se"].attrs = {"long_name": "standard error of plateau_step", **length}
    out["tau_tail"].attrs = {"long_name": "autocorrelation time of the detrended steady tail",
                             "units": "records"}
    out["n_tail"].attrs = {"long_name": "records in the steady tail"}
    out.attrs = {"statistic": stat, "rise_rule": windows.RULES["rise"],
                 "plateau_rule": windows.RULES["plateau"],
                 "steady_tail": windows.RULES["steady_tail"]}
    return out


def _rise_1d(h: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.full(len(RISE_FIELDS), np.nan)
    out[2] = out[3] = 0.0
    ok = np.isfinite(h)
    n = int(ok.sum())
    if n < windows.MIN_TAIL_RECORDS + 1:
        return out
    t, h = t[ok], h[ok]
    k = windows.tail_length(n)
    tail = slice(n - k, n)
    prev = slice(n - 2 * k, n - k) if n >= 2 * k + 1 else None
    # Noise: the detrended tail and the block before it, each on its own line.
    resid = [windows.detrended(t[tail], h[tail])]
    if prev is not None:
        resid.append(windows.detrended(t[prev], h[prev]))
    used = sum(r.size for r in resid)
    dof = max(1, used - 2 * len(resid)) if used > 2 * len(resid) else max(1, used - 1)
    s = float(np.sqrt(sum(float(r @ r) for r in resid) / dof))
    tau = max(windows.integrated_time(r, scale=float(np.abs(h).max())) for r in resid)
    rise = float(np.mean(h[tail]) - h[0])
    se = float(np.hypot(s, s * np.sqrt(tau / k)))
    rose = rise >= windows.MIN_RISE and rise > windows.Z_RISE * se
    out[:3] = rise, se, float(rose)
    out[6], out[7] = tau, k
    if prev is not None:
        step = float(np.mean(h[tail]) - np.mean(h[prev]))
        step_se = s * np.sqrt(2.0 * tau / k)
        out[3] = float(abs(step) <= windows.Z_PLATEAU * step_se)
        out[4], out[5] = step, step_se
    return out


def completion_time(ds: xr.Dataset, *, fraction: float = windows.REACH_FRACTION,
                    reference: str = "surface",
                    stat: str = "mean") -> xr.DataArray:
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
        where ``h_final`` is the mean of h over the steady tail
        (`analysis.windows.RULES["steady_tail"]`), for a run that completed: its large
        grains rose significantly and their climb ended on a plateau (`rise_test`); NaN
        for any other run (it did not rise, or was still climbing at its end).
    stat : {"mean", "min"}
        Height statistic.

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
        reached = ens.series(win[var]) >= fraction * ens.series(win["surface_height"])
        rule = f"{var} >= {fraction:g} * surface_height"
    else:
        ens.require(win, var)
        h = ens.series(win[var])
        test = rise_test(runs, stat)
        h0 = h.isel({TIME: 0}, drop=True)
        final = windows.tail_mean(h)
        reached = ((h - h0) >= fraction * (final - h0)) & test["rose"] & test["plateau"]
        rule = (f"{var} - {var}(0) >= {fraction:g} * (plateau - {var}(0)), plateau = mean "
                f"over the steady tail; only for a run whose large grains rose significantly "
                f"and ended on a plateau (rise_test), else never met")
    t = ens.first_finite_time(reached)
    extra = ({"rise_rule": windows.RULES["rise"], "plateau_rule": windows.RULES["plateau"],
              "steady_tail": windows.RULES["steady_tail"]} if reference == "plateau" else {})
    return t.assign_attrs(long_name="segregation time", units="1",
                          units_comment=ens.REDUCED_UNITS, fraction=float(fraction),
                          reference=reference, statistic=stat, rule=rule,
                          comment="first record meeting the rule; NaN: never met", **extra)


def segregation_time(ds: xr.Dataset, *, fraction: float = windows.REACH_FRACTION,
                     reference: str = "surface",
                     stat: str = "mean", by: str | None = None) -> xr.Dataset:
    """Segregation time per run and its ensemble mean over runs (by group).

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    fraction, reference, stat
        As in `completion_time` (default: mean height reaching 0.9 of the surface height).
    by : str, optional
        Run parameter to group on.

    Returns
    -------
    xarray.Dataset, lazy
        ``t_seg`` (run); ``avg``, ``sem``, ``n`` over the runs that segregated, and the
        coordinate ``n_runs`` (all runs of the group), per group.
    """
    t = completion_time(ds, fraction=fraction, reference=reference, stat=stat)
    stats = ens.over_runs(t, by=by)
    out = ens.merge_per_run(t.rename("t_seg").to_dataset(), stats, by)
    out.attrs = {**t.attrs, **({"grouped_by": stats.attrs["grouped_by"]}
                               if "grouped_by" in stats.attrs else {})}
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
