"""Fits to segregation curves: the sqrt law, a free power law, and single-grain climb rates.

Savage & Lun's prediction (paper Eq. 1) is ``h = alpha * sqrt(x)`` for the height ``h`` of the
large grains against the downstream distance ``x`` travelled, valid until segregation is
complete. Here, by default,

- ``h`` is the RISE of the mean large-grain height above its value at the tilt (t = 0), so
  that the law passes through the origin as Eq. 1 demands (``relative=False`` fits the
  absolute height instead);
- ``x`` is the mean downstream distance travelled by all grains since the tilt.

Whether a fit applies is decided per run, by the rules of `analysis.windows` (stated in
``RULES`` there and in every result's ``attrs``):

- a run is fitted only if its large grains **rose significantly**
  (`analysis.segregation.rise_test`); otherwise ``alpha``, ``a`` and ``b`` are NaN and its
  verdict is `NO_RISE` (``"no significant rise"``);
- it **completed** only if the climb ended on a plateau; the fit window then runs from the
  tilt to the first record where the climb reaches ``fraction`` (0.9) of its plateau, and
  otherwise (still climbing at its end) to the last record;
- the **fit window** (``x_start`` .. ``x_end``, ``t_start`` .. ``t_end``) is part of the
  result; ``window_in_spinup`` flags a window that ends before the flow speed saturated
  (`analysis.windows.spinup_end`), ``few_points`` one that holds fewer than
  `analysis.windows.MIN_INDEPENDENT` independent points;
- **errors account for the time correlation** of a run's records: each per-run standard
  error from least squares is multiplied by ``sqrt(tau)``, ``tau`` the integrated
  autocorrelation time of the fit residuals (`analysis.windows.integrated_time`), and
  ``n_independent = n_points / tau``. Ensemble errors come from a bootstrap over runs (3
  runs or more that rose) or, for one or two, from the corrected per-run errors;
- the **verdict** on the sqrt law (`verdict`) is the distance of the free exponent ``b`` of
  ``h = a x**b`` from 1/2 in those standard errors: consistent within
  `analysis.windows.Z_SQRT` (2), rejected beyond. A window with fewer than
  `analysis.windows.MIN_INDEPENDENT` independent points can only reject the law (beyond the
  97.5 % quantile of Student's t with ``n_independent - 2`` degrees of freedom, `z_critical`);
  otherwise its verdict is inconclusive. ``r2`` is the sqrt law's goodness of fit
  (1 - residual / total sum of squares).

All results are lazy `xarray.Dataset`s; nothing is computed until asked.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import segregation as seg
from analysis import windows
from analysis.errors import AnalysisError
from datasets import schema

TIME, RUN, GROUP = schema.TIME, schema.RUN, ens.GROUP
POWER_PARAMS = ("a", "b", "a_se", "b_se", "n_points", "tau", "b_se_iid")
POWER_METHODS = ("curve_fit", "loglog")
SQRT_FIELDS = ("alpha", "alpha_se", "alpha_se_iid", "n_points", "tau", "n_independent", "r2",
               "rms")
POOLED_SQRT = ("alpha_pooled", "alpha_pooled_se", "r2_pooled")

#: Verdicts (exact words: scripts may rely on them).
NO_RISE = "no significant rise"
CONSISTENT = "consistent with the sqrt law"
REJECTED = "sqrt law rejected"
FEW_POINTS = f"inconclusive: fewer than {windows.MIN_INDEPENDENT:g} independent points"
NO_FIT = "no fit (too few points)"
#: Bootstrap over runs from this many runs that rose; fewer: corrected per-run errors.
MIN_BOOT_RUNS = 3


# --- generic least squares ------------------------------------------------------------------


def linear_fit(x: xr.DataArray, y: xr.DataArray, mask: xr.DataArray | None = None,
               dim: str = TIME) -> xr.Dataset:
    """Ordinary least squares ``y = intercept + slope * x`` along `dim`, lazily.

    Parameters
    ----------
    x, y : xarray.DataArray
        Broadcastable samples; non-finite pairs are ignored.
    mask : xarray.DataArray of bool, optional
        Points to use.
    dim : str
        Dimension the points lie along.

    Returns
    -------
    xarray.Dataset
        ``slope``, ``intercept``, ``slope_se``, ``intercept_se`` (standard errors from the
        residual variance with n - 2 degrees of freedom; NaN for n < 3), ``r2`` (the
        fraction of the variance of y the line explains, 1 - SS_res / SS_tot) and
        ``n_points``.
    """
    use = x.notnull() & y.notnull()
    if mask is not None:
        use = use & mask
    n = use.sum(dim)
    nn = n.where(n > 0)
    xm = x.where(use).sum(dim) / nn
    ym = y.where(use).sum(dim) / nn
    dx = (x - xm).where(use)
    sxx = (dx ** 2).sum(dim)
    sxx = sxx.where(sxx > 0)
    slope = (dx * (y - ym)).sum(dim) / sxx
    intercept = ym - slope * xm
    ss_res = ((y - intercept - slope * x).where(use) ** 2).sum(dim)
    ss_tot = ((y - ym).where(use) ** 2).sum(dim)
    s2 = ss_res / (n - 2).where(n >= 3)
    return xr.Dataset({
        "slope": slope,
        "intercept": intercept,
        "slope_se": np.sqrt(s2 / sxx),
        "intercept_se": np.sqrt(s2 * (1.0 / nn + xm ** 2 / sxx)),
        "r2": (1.0 - ss_res / ss_tot.where(ss_tot > 0)).where(n >= 3),
        "n_points": n,
    })


# --- fit data ---------------------------------------------------------------------------------


def fit_data(ds: xr.Dataset, *, stat: str = "mean", relative: bool = True,
             fraction: float = windows.REACH_FRACTION, reference: str = "plateau",
             x_min: float = 0.0
             ) -> xr.Dataset:
    """The points a sqrt-law or power-law fit uses, per run, and whether a fit applies.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many, with ``mean_downstream_distance`` and the height variable.
    stat : {"mean", "min"}
        Fit the mean (paper Fig. 4) or the minimum (Savage & Lun's lowest large grain) height.
    relative : bool
        True: h is the rise above the height at the tilt; False: the absolute height.
    fraction, reference
        End of the fit window, as in `analysis.segregation.completion_time`.
    x_min : float
        Use only points with ``x > x_min`` [small-grain diameters].

    Returns
    -------
    xarray.Dataset, lazy
        ``x``, ``h``, ``use`` (bool: fitted) and ``in_window`` (bool: in the window, fitted
        or not) with dims (run, time); per run: ``rose``, ``plateau``, ``completed`` (bool),
        ``rise``, ``rise_se`` (`analysis.segregation.rise_test`), ``t_spinup`` (end of the
        spin-up), ``t_start``, ``t_end``, ``x_start``, ``x_end`` (the fit window; NaN for a
        run that is not fitted) and ``window_in_spinup`` (bool: the window ends before the
        flow speed saturates).
    """
    runs = ens.as_runs(ds)
    ens.require(runs, "mean_downstream_distance", seg.HEIGHT_VARS.get(stat, stat), "mean_vx")
    win = ens.time_window(runs)
    h = seg.large_height(runs, stat, relative=relative)
    x = ens.series(win["mean_downstream_distance"])
    t = win[TIME]
    test = seg.rise_test(runs, stat)
    t_done = seg.completion_time(runs, fraction=fraction, reference=reference, stat=stat)
    completed = t_done.notnull() & test["rose"]
    t_stop = t_done.where(completed).fillna(windows.last_time(h))
    in_window = (t <= t_stop) & (x > x_min) & x.notnull() & h.notnull()
    use = in_window & test["rose"]
    t_spin = windows.spinup_end(runs)
    t_end = t.where(use).max(TIME)
    length = {"units": "1", "units_comment": ens.REDUCED_UNITS}
    out = xr.Dataset({
        "x": x, "h": h, "use": use, "in_window": in_window,
        "rose": test["rose"], "plateau": test["plateau"],
        "completed": completed.assign_attrs(
            long_name="the run completed: rose significantly and ended on a plateau",
            rule=windows.RULES["completed"]),
        "rise": test["rise"], "rise_se": test["rise_se"],
        "t_spinup": t_spin,
        "t_start": t.where(use).min(TIME).assign_attrs(long_name="first time fitted", **length),
        "t_end": t_end.assign_attrs(long_name="last time fitted", **length),
        "x_start": x.where(use).min(TIME).assign_attrs(long_name="smallest distance fitted",
                                                       **length),
        "x_end": x.where(use).max(TIME).assign_attrs(long_name="largest distance fitted",
                                                     **length),
        "window_in_spinup": (t_end <= t_spin).assign_attrs(
            long_name="the fit window ends before the flow speed saturates",
            rule=windows.RULES["spinup"]),
    })
    out.attrs = {
        "statistic": stat,
        "h_definition": (f"rise of the {stat} large-grain height above its value at t = 0"
                         if relative else f"absolute {stat} large-grain height above the base "
                                          "line"),
        "x_definition": "mean downstream distance travelled by all grains since the tilt",
        "relative": int(relative),
        "fit_range": _fit_range_text(stat, fraction, reference, x_min),
        "completion_fraction": float(fraction),
        "completion_reference": reference,
        "x_min": float(x_min),
        "rise_rule": windows.RULES["rise"],
        "plateau_rule": windows.RULES["plateau"],
        "spinup_rule": windows.RULES["spinup"],
        "steady_tail": windows.RULES["steady_tail"],
    }
    return out


def _fit_range_text(stat: str, fraction: float, reference: str, x_min: float) -> str:
    var = seg.HEIGHT_VARS[stat]
    end = (f"{var} - {var}(0) >= {fraction:g} * (plateau - {var}(0)), plateau: its "
           f"steady-tail mean" if reference == "plateau"
           else f"{var} >= {fraction:g} * surface_height")
    return (f"from the tilt, x > {x_min:g}, to t_end: for a run that completed, the first "
            f"record where {end}; for a run still climbing, its last record; runs without "
            f"a significant rise are not fitted")


_PER_RUN_FROM_DATA = ("rose", "plateau", "completed", "rise", "rise_se", "t_spinup", "t_start",
                      "t_end", "x_start", "x_end", "window_in_spinup")


def _gufunc_kw(name: str, size: int) -> dict:
    return dict(output_core_dims=[[name]], dask="parallelized", output_dtypes=[float],
                dask_gufunc_kwargs={"output_sizes": {name: size}, "allow_rechunk": True})


# --- sqrt law -----------------------------------------------------------------------------------


def sqrt_law(ds: xr.Dataset, *, stat: str = "mean", relative: bool = True,
             fraction: float = windows.REACH_FRACTION, reference: str = "plateau",
             x_min: float = 0.0,
             n_boot: int = 1000, seed: int = 0, by: str | None = None) -> xr.Dataset:
    """Least-squares fit of ``h = alpha * sqrt(x)`` per run and over each group of runs.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many (of one scene, or grouped with `by`).
    stat, relative, fraction, reference, x_min
        Which points are fitted; see `fit_data`.
    n_boot : int
        Bootstrap resamples of the runs for the ensemble error.
    seed : int
        Seed of the bootstrap (reproducible).
    by : str, optional
        Run parameter to group on (one pooled alpha per group; `analysis.ensemble.groups`).

    Returns
    -------
    xarray.Dataset, lazy
        Per run (dim run): ``alpha`` (NaN for a run without a significant rise),
        ``alpha_se`` (least squares times sqrt(tau): records are correlated in time),
        ``alpha_se_iid`` (as if they were independent), ``n_points``, ``tau``,
        ``n_independent``, ``r2`` (goodness of fit), ``rms`` (residual), ``few_points``
        and the window and decisions of `fit_data`. Per group ([group]): ``alpha_pooled``
        (one fit to the points of all runs that rose), ``alpha_pooled_se`` (bootstrap
        over those runs when there are 3 or more, else from their corrected errors),
        ``r2_pooled``, ``alpha_mean``, ``alpha_sem`` (mean of the per-run alphas and its
        run-to-run standard error), ``n_rose``, ``n_completed``, ``n_independent_total``;
        coordinate ``n_runs``.
        ``alpha`` has units of [length]**0.5 in reduced units.
    """
    pts = fit_data(ds, stat=stat, relative=relative, fraction=fraction, reference=reference,
                   x_min=x_min)
    use = pts["use"].astype(float)
    per = xr.apply_ufunc(_sqrt_fit_1d, pts["x"], pts["h"], use,
                         input_core_dims=[[TIME]] * 3, vectorize=True,
                         **_gufunc_kw("sqrt_stat", len(SQRT_FIELDS)))
    per_run = xr.Dataset({f: per.isel(sqrt_stat=i, drop=True)
                          for i, f in enumerate(SQRT_FIELDS)})
    per_run = _sqrt_attrs(per_run)
    per_run["few_points"] = (per_run["n_independent"] < windows.MIN_INDEPENDENT) & pts["rose"]
    per_run["few_points"].attrs = {"long_name": "fewer independent points than "
                                                f"{windows.MIN_INDEPENDENT:g} in the window",
                                   "rule": windows.RULES["independent_points"]}
    per_run = per_run.assign({k: pts[k] for k in _PER_RUN_FROM_DATA})
    work = per_run.assign(_x=pts["x"].fillna(0.0), _h=pts["h"].fillna(0.0), _use=use)

    def pooled(sub: xr.Dataset) -> xr.Dataset:
        res = xr.apply_ufunc(
            _sqrt_pooled, sub["_x"], sub["_h"], sub["_use"], sub["alpha_se"],
            input_core_dims=[[RUN, TIME]] * 3 + [[RUN]],
            kwargs={"n_boot": n_boot, "seed": seed}, **_gufunc_kw("pool", len(POOLED_SQRT)))
        out = xr.Dataset({f: res.isel(pool=i, drop=True) for i, f in enumerate(POOLED_SQRT)})
        spread = ens.mean_and_sem(sub["alpha"], RUN)
        out["alpha_pooled"].attrs = {"long_name": "sqrt-law prefactor fitted to the points of "
                                                  "all runs that rose", "units": "1"}
        out["alpha_pooled_se"].attrs = {
            "long_name": f"standard error of alpha_pooled: bootstrap over the runs that rose "
                         f"({MIN_BOOT_RUNS} or more), else from their correlation-corrected "
                         f"errors", "units": "1"}
        out["r2_pooled"].attrs = {"long_name": "goodness of fit of the pooled sqrt law "
                                               "(1 - SS_res / SS_tot)"}
        out["alpha_mean"] = spread["avg"].assign_attrs(long_name="mean of the per-run alphas",
                                                       units="1")
        out["alpha_sem"] = spread["sem"].assign_attrs(
            long_name="run-to-run standard error of alpha_mean", units="1")
        out["n_rose"] = sub["rose"].sum(RUN).assign_attrs(
            long_name="runs whose large grains rose significantly (the runs fitted)")
        out["n_completed"] = sub["completed"].sum(RUN).assign_attrs(
            long_name="runs that completed (rose and ended on a plateau)")
        out["n_independent_total"] = sub["n_independent"].where(sub["rose"]).sum(
            RUN, min_count=1).assign_attrs(long_name="independent points in the windows of "
                                                     "the runs that rose")
        return out

    grouped = ens.apply_groups(work, by, pooled)
    out = ens.merge_per_run(per_run, grouped, by)
    out.attrs = {**pts.attrs, "model": "h = alpha * sqrt(x)",
                 "method": "closed-form least squares (linear in alpha)",
                 "error": ("per run: least squares times sqrt(tau), tau the autocorrelation "
                           "time of the residuals (" + windows.RULES["autocorrelation_time"]
                           + "); per group: bootstrap over the runs that rose"),
                 "ensemble_error": f"bootstrap over runs, {n_boot} resamples, seed {seed}",
                 "n_boot": int(n_boot), "seed": int(seed),
                 "independent_points_rule": windows.RULES["independent_points"],
                 "units": "1", "units_comment": ens.REDUCED_UNITS,
                 **({"grouped_by": grouped.attrs["grouped_by"]} if by else {})}
    return out


def _sqrt_attrs(per_run: xr.Dataset) -> xr.Dataset:
    attrs = {
        "alpha": {"long_name": "sqrt-law prefactor of each run", "units": "1"},
        "alpha_se": {"long_name": "standard error of alpha, corrected for the time "
                                  "correlation of the records (x sqrt(tau))", "units": "1"},
        "alpha_se_iid": {"long_name": "least-squares error of alpha as if the records were "
                                      "independent (too small)", "units": "1"},
        "n_points": {"long_name": "records in the fit window"},
        "tau": {"long_name": "autocorrelation time of the fit residuals", "units": "records"},
        "n_independent": {"long_name": "independent points in the window (n_points / tau)"},
        "r2": {"long_name": "goodness of fit of the sqrt law (1 - SS_res / SS_tot)"},
        "rms": {"long_name": "root-mean-square residual of the sqrt law", "units": "1"},
    }
    for name, a in attrs.items():
        per_run[name].attrs = a
    return per_run


def _sqrt_fit_1d(x, h, use):
    """[alpha, alpha_se, alpha_se_iid, n, tau, n_independent, r2, rms] of one run."""
    sel = (use > 0) & np.isfinite(x) & np.isfinite(h) & (x > 0)
    out = np.full(len(SQRT_FIELDS), np.nan)
    n = int(sel.sum())
    out[3] = n
    if n < 2:
        return out
    sx, hh = np.sqrt(x[sel]), h[sel]
    sxx = float(sx @ sx)
    alpha = float(sx @ hh) / sxx
    r = hh - alpha * sx
    se_iid = float(np.sqrt((r @ r) / (n - 1) / sxx))
    tau = windows.integrated_time(r, scale=float(np.abs(hh).max()))
    ss_tot = float(((hh - hh.mean()) ** 2).sum())
    r2 = 1.0 - float(r @ r) / ss_tot if ss_tot > 0 else np.nan
    out[:] = (alpha, se_iid * np.sqrt(tau), se_iid, n, tau, n / tau, r2,
              float(np.sqrt(np.mean(r ** 2))))
    return out


def _sqrt_pooled(x, h, use, alpha_se, n_boot, seed):
    """[alpha_pooled, alpha_pooled_se, r2_pooled] over the runs (rows) with points."""
    sel = (use > 0) & np.isfinite(x) & np.isfinite(h) & (x > 0)
    sx = np.sqrt(np.where(sel, x, 0.0))
    hh = np.where(sel, h, 0.0)
    s_hx, s_xx = (hh * sx).sum(axis=1), (sx * sx).sum(axis=1)
    fitted = np.flatnonzero(s_xx > 0)
    out = np.full(len(POOLED_SQRT), np.nan)
    if fitted.size == 0:
        return out
    alpha = s_hx[fitted].sum() / s_xx[fitted].sum()
    r = (hh - alpha * sx)[sel]
    hs = h[sel]
    ss_tot = float(((hs - hs.mean()) ** 2).sum())
    out[0] = alpha
    out[2] = 1.0 - float(r @ r) / ss_tot if ss_tot > 0 else np.nan
    if fitted.size >= MIN_BOOT_RUNS:
        rng = np.random.default_rng(seed)
        counts = rng.multinomial(fitted.size, np.full(fitted.size, 1.0 / fitted.size),
                                 size=n_boot)
        boot = (counts @ s_hx[fitted]) / (counts @ s_xx[fitted])
        out[1] = float(np.std(boot, ddof=1))
    else:
        se = alpha_se[fitted]
        out[1] = float(1.0 / np.sqrt(np.sum(1.0 / se ** 2))) if np.all(se > 0) else (
            float(np.nanmax(se)) if np.isfinite(se).any() else np.nan)
    return out


# --- free power law -------------------------------------------------------------------------------


def power_law(ds: xr.Dataset, *, stat: str = "mean", relative: bool = True,
              fraction: float = windows.REACH_FRACTION, reference: str = "plateau",
             x_min: float = 0.0,
              method: str = "curve_fit", n_boot: int = 200, seed: int = 0,
              by: str | None = None) -> xr.Dataset:
    """Fit ``h = a * x**b`` with a free exponent, per run and pooled over each group.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    stat, relative, fraction, reference, x_min
        Which points are fitted; see `fit_data`.
    method : {"curve_fit", "loglog"}
        "curve_fit": nonlinear least squares in h (scipy.optimize.curve_fit, started from
        the log-log fit); "loglog": linear least squares of log h against log x (numpy only;
        points with h <= 0 are dropped, which biases noisy rises near x = 0).
    n_boot, seed : int
        Bootstrap over runs for the pooled fit's errors.
    by : str, optional
        Run parameter to group on.

    Returns
    -------
    xarray.Dataset, lazy
        Per run (run): ``a``, ``b``, ``a_se``, ``b_se`` (from the fit covariance times
        sqrt(tau), tau the autocorrelation time of the residuals), ``b_se_iid`` (as if the
        records were independent), ``n_points``, ``tau``, ``n_independent``,
        ``b_z`` = (b - 1/2) / b_se, ``few_points`` and the window and decisions of
        `fit_data`; NaN for a run without a significant rise. Pooled ([group]):
        ``a_pooled``, ``b_pooled``, ``a_pooled_se``, ``b_pooled_se`` (bootstrap over the
        runs that rose, 3 or more; else their corrected errors), ``b_pooled_z``,
        ``n_rose``, ``n_completed``, ``n_independent_total``. `verdict` turns them into
        words.
    """
    if method not in POWER_METHODS:
        raise AnalysisError(f"method = {method!r} must be one of {POWER_METHODS}")
    if method == "curve_fit":
        try:
            import scipy.optimize  # noqa: F401
        except ImportError:
            raise AnalysisError("method='curve_fit' needs scipy; install it or use "
                                "method='loglog'") from None
    pts = fit_data(ds, stat=stat, relative=relative, fraction=fraction, reference=reference,
                   x_min=x_min)
    use = pts["use"].astype(float)  # bool dask chunks as float for gufuncs
    per = xr.apply_ufunc(_power_fit_1d, pts["x"], pts["h"], use,
                         input_core_dims=[[TIME]] * 3, vectorize=True,
                         kwargs={"method": method}, **_gufunc_kw("param", len(POWER_PARAMS)))
    per_run = xr.Dataset({p: per.isel(param=i, drop=True) for i, p in enumerate(POWER_PARAMS)})
    per_run["n_independent"] = per_run["n_points"] / per_run["tau"]
    per_run["b_z"] = (per_run["b"] - 0.5) / per_run["b_se"].where(per_run["b_se"] > 0)
    per_run["few_points"] = (per_run["n_independent"] < windows.MIN_INDEPENDENT) & pts["rose"]
    _power_attrs(per_run)
    per_run = per_run.assign({k: pts[k] for k in _PER_RUN_FROM_DATA})
    work = per_run.assign(_x=pts["x"].fillna(0.0), _h=pts["h"].fillna(0.0), _use=use)

    def pooled(sub: xr.Dataset) -> xr.Dataset:
        res = xr.apply_ufunc(
            _power_fit_pooled, sub["_x"], sub["_h"], sub["_use"], sub["a_se"], sub["b_se"],
            input_core_dims=[[RUN, TIME]] * 3 + [[RUN]] * 2,
            kwargs={"method": method, "n_boot": n_boot, "seed": seed},
            **_gufunc_kw("param", 4))
        out = xr.Dataset({name: res.isel(param=i, drop=True) for i, name in enumerate(
            ("a_pooled", "b_pooled", "a_pooled_se", "b_pooled_se"))})
        out["b_pooled_z"] = (out["b_pooled"] - 0.5) / out["b_pooled_se"].where(
            out["b_pooled_se"] > 0)
        out["n_rose"] = sub["rose"].sum(RUN)
        out["n_completed"] = sub["completed"].sum(RUN)
        out["n_independent_total"] = sub["n_independent"].where(sub["rose"]).sum(
            RUN, min_count=1)
        out["b_pooled_se"].attrs = {
            "long_name": f"standard error of b_pooled: bootstrap over the runs that rose "
                         f"({MIN_BOOT_RUNS} or more), else from their correlation-corrected "
                         f"errors"}
        out["b_pooled_z"].attrs = {"long_name": "(b_pooled - 1/2) / b_pooled_se"}
        return out

    grouped = ens.apply_groups(work, by, pooled)
    out = ens.merge_per_run(per_run, grouped, by)
    out.attrs = {**pts.attrs, "model": "h = a * x**b", "method": method,
                 "error": ("per run: fit covariance times sqrt(tau), tau the autocorrelation "
                           "time of the residuals (" + windows.RULES["autocorrelation_time"]
                           + "); per group: bootstrap over the runs that rose"),
                 "ensemble_error": f"bootstrap over runs, {n_boot} resamples, seed {seed}",
                 "n_boot": int(n_boot), "seed": int(seed),
                 "b_z": "(b - 0.5) / b_se: |b_z| <= 2 means b = 1/2 is supported",
                 "verdict_rule": windows.RULES["sqrt_verdict"],
                 "independent_points_rule": windows.RULES["independent_points"],
                 "units": "1", "units_comment": ens.REDUCED_UNITS,
                 **({"grouped_by": grouped.attrs["grouped_by"]} if by else {})}
    return out


def _power_attrs(per_run: xr.Dataset) -> None:
    attrs = {
        "a": {"long_name": "prefactor of h = a x^b", "units": "1"},
        "b": {"long_name": "free exponent of h = a x^b"},
        "a_se": {"long_name": "standard error of a (time-correlated records)", "units": "1"},
        "b_se": {"long_name": "standard error of b, corrected for the time correlation of "
                              "the records (x sqrt(tau))"},
        "b_se_iid": {"long_name": "standard error of b as if the records were independent "
                                  "(too small)"},
        "n_points": {"long_name": "records in the fit window"},
        "tau": {"long_name": "autocorrelation time of the fit residuals", "units": "records"},
        "n_independent": {"long_name": "independent points in the window (n_points / tau)"},
        "b_z": {"long_name": "(b - 1/2) / b_se: distance of the exponent from the sqrt law"},
        "few_points": {"long_name": "fewer independent points than "
                                    f"{windows.MIN_INDEPENDENT:g} in the window",
                       "rule": windows.RULES["independent_points"]},
    }
    for name, a in attrs.items():
        per_run[name].attrs = a


def _power_fit_1d(x, h, use, method):
    """Fit one set of points; returns `POWER_PARAMS` (NaN when too few points)."""
    sel = (use > 0) & np.isfinite(x) & np.isfinite(h) & (x > 0)
    x, h = x[sel], h[sel]
    out = np.full(len(POWER_PARAMS), np.nan)
    out[4] = x.size
    pos = h > 0
    if pos.sum() < 3:
        return out
    coef, cov = np.polyfit(np.log(x[pos]), np.log(h[pos]), 1, cov=True)
    b, ln_a = coef
    a = np.exp(ln_a)
    a_se, b_se = a * np.sqrt(cov[1, 1]), np.sqrt(cov[0, 0])
    resid = np.log(h[pos]) - np.polyval(coef, np.log(x[pos]))
    scale = float(np.abs(np.log(h[pos])).max())
    if method == "curve_fit" and x.size >= 3:
        from scipy.optimize import curve_fit

        try:
            popt, pcov = curve_fit(lambda xx, aa, bb: aa * xx ** bb, x, h, p0=(a, b),
                                   maxfev=20000)
        except (RuntimeError, ValueError):
            return out
        a, b = popt
        a_se, b_se = np.sqrt(np.diag(pcov))
        resid = h - a * x ** b
        scale = float(np.abs(h).max())
    tau = windows.integrated_time(resid, scale=scale)
    out[:4] = a, b, a_se * np.sqrt(tau), b_se * np.sqrt(tau)
    out[5], out[6] = tau, b_se
    return out


def _power_fit_pooled(x, h, use, a_se, b_se, method, n_boot, seed):
    """Fit the points of all runs (x, h, use: (run, time)) together: [a, b, a_se, b_se];
    errors from a bootstrap over the runs with points (3 or more), else from their
    corrected per-run errors."""
    best = _power_fit_1d(x.ravel(), h.ravel(), use.ravel(), method)[:4]
    fitted = np.flatnonzero(((use > 0) & (x > 0)).any(axis=1))
    if not np.isfinite(best[1]) or fitted.size == 0:
        return np.full(4, np.nan)
    if fitted.size < MIN_BOOT_RUNS:
        for j, se in ((2, a_se[fitted]), (3, b_se[fitted])):
            best[j] = (float(1.0 / np.sqrt(np.sum(1.0 / se ** 2))) if np.all(se > 0)
                       else np.nan)
        return best
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(n_boot):
        pick = fitted[rng.integers(0, fitted.size, fitted.size)]
        draws.append(_power_fit_1d(x[pick].ravel(), h[pick].ravel(), use[pick].ravel(),
                                   method)[:2])
    draws = np.asarray(draws)
    ok = np.isfinite(draws).all(axis=1)
    best[2:] = draws[ok].std(axis=0, ddof=1) if ok.sum() >= 2 else np.nan
    return best


# --- verdicts -------------------------------------------------------------------------------------


def verdict(power: xr.Dataset) -> xr.Dataset:
    """The plain verdict on the sqrt law, per run and per group, in words.

    Parameters
    ----------
    power : xarray.Dataset
        A result of `power_law` (computed, or lazy: it is computed here).

    Returns
    -------
    xarray.Dataset
        ``verdict`` (run) and ``group_verdict`` ([group]), strings: `NO_RISE`
        (``"no significant rise"``), `NO_FIT`, `FEW_POINTS`, `CONSISTENT` or `REJECTED`
        (rules: `analysis.windows.RULES`).
    """
    power = power.compute()
    per = np.array([_words(r, b, se, z, ni) for r, b, se, z, ni in zip(
        power["rose"].to_numpy(), power["b"].to_numpy(), power["b_se"].to_numpy(),
        power["b_z"].to_numpy(), power["n_independent"].to_numpy())], dtype=object)
    grouped = GROUP in power.dims
    flat = (lambda v: np.atleast_1d(power[v].to_numpy()))
    groups = [_words(nr > 0, b, se, z, ni) for nr, b, se, z, ni in zip(
        flat("n_rose"), flat("b_pooled"), flat("b_pooled_se"), flat("b_pooled_z"),
        flat("n_independent_total"))]
    out = xr.Dataset({"verdict": (RUN, per.astype(str))}, coords={RUN: power[RUN]})
    out["group_verdict"] = ((GROUP,), np.asarray(groups, dtype=str)) if grouped else (
        (), np.asarray(groups[0], dtype=str))
    out.attrs["rule"] = windows.RULES["sqrt_verdict"]
    return out


def _words(rose, b, b_se, z, n_independent) -> str:
    if not rose:
        return NO_RISE
    if not np.isfinite(b):
        return NO_FIT
    if not np.isfinite(z):
        if b_se == 0:  # exact data
            return CONSISTENT if abs(b - 0.5) <= 1e-9 else REJECTED
        return NO_FIT
    if np.isfinite(n_independent) and n_independent >= windows.MIN_INDEPENDENT:
        return CONSISTENT if abs(z) <= windows.Z_SQRT else REJECTED
    # Few independent points: the error itself is uncertain. Such a window can still
    # reject the law decisively, but cannot support it.
    if abs(z) > z_critical(n_independent):
        return REJECTED
    return FEW_POINTS


def z_critical(n_independent: float) -> float:
    """Distance from 1/2, in standard errors, beyond which a window with few independent
    points rejects the sqrt law: the 97.5 % quantile of Student's t with
    ``n_independent - 2`` degrees of freedom (at least `analysis.windows.Z_SQRT`;
    infinite below 3 independent points)."""
    from scipy import stats

    dof = float(n_independent) - 2.0 if np.isfinite(n_independent) else 0.0
    if dof < 1.0:
        return np.inf
    return float(max(windows.Z_SQRT, stats.t.ppf(0.975, dof)))


# --- single-grain climb rate --------------------------------------------------------------------


def rise_rate(ds: xr.Dataset, *, stat: str = "mean", t_min: float | None = None,
              t_max: float | None = None,
              stop_fraction: float | None = windows.REACH_FRACTION,
              reference: str = "surface", by: str | None = None) -> xr.Dataset:
    """Climb rate of the large grains: slope of height against time (paper Fig. 11).

    For a run with a single large grain the mean height is that grain's height.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    stat : {"mean", "min"}
        Height statistic.
    t_min, t_max : float, optional
        Fit window [reduced time since the tilt].
    stop_fraction : float or None
        Also stop each run's fit where its height first reaches this fraction of the
        surface (or plateau, see `reference`): the climb ends there. None: no stop.
    reference : {"surface", "plateau"}
        Target of `stop_fraction`.
    by : str, optional
        Run coordinate to group on (``d_large`` for Fig. 11).

    Returns
    -------
    xarray.Dataset, lazy
        Per run (run): ``rate`` [small-grain diameters per reduced time], ``rate_se``
        (least-squares error), ``intercept``, ``r2`` (how straight the climb is: the
        fraction of the height variance the line explains), ``n_points``, ``t_end``. Ensemble ([by]):
        ``rate_mean``, ``rate_sem`` (run-to-run standard error), ``n``.
    """
    runs = ens.as_runs(ds)
    h = seg.large_height(runs, stat, t_min=t_min, t_max=t_max)
    t = h[TIME]
    use = xr.ones_like(h, dtype=bool)
    rule = "whole window"
    if stop_fraction is not None:
        t_done = seg.completion_time(runs, fraction=stop_fraction, reference=reference,
                                     stat=stat)
        use = use & ((t <= t_done) | t_done.isnull())
        rule = f"up to the first record where {t_done.attrs['rule']}"
    fit = linear_fit(t.broadcast_like(h), h, use)
    per_run = xr.Dataset({
        "rate": fit["slope"].assign_attrs(long_name="climb rate of the large grains",
                                          units="1"),
        "rate_se": fit["slope_se"].assign_attrs(
            long_name="least-squares error of the rate (records taken as independent)",
            units="1"),
        "intercept": fit["intercept"].assign_attrs(units="1"),
        "r2": fit["r2"].assign_attrs(long_name="fraction of the height variance a straight "
                                               "climb explains (R^2)"),
        "n_points": fit["n_points"],
        "t_end": t.where(use & h.notnull()).max(TIME).assign_attrs(units="1"),
    })
    stats = ens.over_runs(per_run["rate"], by=by).rename(avg="rate_mean", sem="rate_sem")
    out = ens.merge_per_run(per_run, stats, by)
    out.attrs = {"model": "h = intercept + rate * t", "statistic": stat,
                 "t_min": -np.inf if t_min is None else float(t_min),
                 "t_max": np.inf if t_max is None else float(t_max),
                 "fit_range": rule, "error": "rate_sem: std over runs (ddof=1) / sqrt(n); "
                                             "rate_se: least squares, records taken as "
                                             "independent",
                 "units": "1", "units_comment": ens.REDUCED_UNITS,
                 **({"grouped_by": stats.attrs["grouped_by"]} if by else {})}
    return out
