"""Fits to segregation curves: the sqrt law, a free power law, and single-grain climb rates.

Savage & Lun's prediction (paper Eq. 1) is ``h = alpha * sqrt(x)`` for the height ``h`` of the
large grains against the downstream distance ``x`` travelled, valid until segregation is
complete. Here, by default,

- ``h`` is the RISE of the mean large-grain height above its value at the tilt (t = 0), so
  that the law passes through the origin as Eq. 1 demands (``relative=False`` fits the
  absolute height instead);
- ``x`` is the mean downstream distance travelled by all grains since the tilt;
- the fit range runs from the tilt to the first record where the large grains' height
  reaches ``fraction`` (0.9) of its final plateau (`analysis.segregation.completion_time`),
  and is recorded per run (``t_end``, ``x_end``).

``alpha`` is linear, so its least-squares value is closed form:
``alpha = sum(h sqrt(x)) / sum(x)``, with standard error ``sqrt(s^2 / sum(x))``,
``s^2 = sum(residual^2) / (n - 1)``. The records of one run are correlated in time, so the
per-run error is a lower bound; the ensemble error (bootstrap over runs, seeded) is the
honest one. The free power law ``h = a x**b`` tells whether ``b = 1/2`` is supported.

All results are lazy `xarray.Dataset`s; nothing is computed until asked.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import segregation as seg
from analysis.errors import AnalysisError
from datasets import schema

TIME, RUN = schema.TIME, schema.RUN
POWER_PARAMS = ("a", "b", "a_se", "b_se", "n_points")
POWER_METHODS = ("curve_fit", "loglog")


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
        residual variance with n - 2 degrees of freedom; NaN for n < 3) and ``n_points``.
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
    s2 = ((y - intercept - slope * x).where(use) ** 2).sum(dim) / (n - 2).where(n >= 3)
    return xr.Dataset({
        "slope": slope,
        "intercept": intercept,
        "slope_se": np.sqrt(s2 / sxx),
        "intercept_se": np.sqrt(s2 * (1.0 / nn + xm ** 2 / sxx)),
        "n_points": n,
    })


# --- fit data ---------------------------------------------------------------------------------


def fit_data(ds: xr.Dataset, *, stat: str = "mean", relative: bool = True,
             fraction: float = 0.9, reference: str = "plateau", x_min: float = 0.0
             ) -> xr.Dataset:
    """The points a sqrt-law or power-law fit uses, per run.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many, with ``mean_downstream_distance`` and the height variable.
    stat : {"mean", "min"}
        Fit the mean (paper Fig. 4) or the minimum (Savage & Lun's lowest large grain) height.
    relative : bool
        True: h is the rise above the height at the tilt; False: the absolute height.
    fraction, reference
        End of the fit range, as in `analysis.segregation.completion_time`.
    x_min : float
        Use only points with ``x > x_min`` [small-grain diameters].

    Returns
    -------
    xarray.Dataset, lazy
        ``x``, ``h``, ``use`` (bool) with dims (run, time); ``t_end``, ``x_end``
        (last time and distance used) and ``completed`` (bool: the run reached the
        completion criterion; otherwise the range runs to the last record) with dim (run).
    """
    runs = ens.as_runs(ds)
    ens.require(runs, "mean_downstream_distance", seg.HEIGHT_VARS.get(stat, stat))
    win = ens.time_window(runs)
    h = seg.large_height(runs, stat, relative=relative)
    x = win["mean_downstream_distance"]
    t_done = seg.completion_time(runs, fraction=fraction, reference=reference, stat=stat)
    t_end = t_done.fillna(win[TIME].max())
    use = (win[TIME] <= t_end) & (x > x_min) & x.notnull() & h.notnull()
    out = xr.Dataset({
        "x": x, "h": h, "use": use,
        "t_end": win[TIME].where(use).max(TIME).assign_attrs(
            long_name="last time in the fit range", units="1"),
        "x_end": x.where(use).max(TIME).assign_attrs(
            long_name="largest distance in the fit range", units="1"),
        "completed": t_done.notnull().assign_attrs(
            long_name="the completion criterion was met (else: range to the last record)"),
    })
    out.attrs = {
        "statistic": stat,
        "h_definition": (f"rise of the {stat} large-grain height above its value at t = 0"
                         if relative else f"absolute {stat} large-grain height above the base "
                                          "line"),
        "x_definition": "mean downstream distance travelled by all grains since the tilt",
        "relative": int(relative),
        "fit_range": f"x > {x_min:g} and t <= t_end; t_end: {t_done.attrs['rule']} "
                     f"(first record), or the last record if never",
        "completion_fraction": float(fraction),
        "completion_reference": reference,
        "x_min": float(x_min),
    }
    return out


# --- sqrt law -----------------------------------------------------------------------------------


def sqrt_law(ds: xr.Dataset, *, stat: str = "mean", relative: bool = True,
             fraction: float = 0.9, reference: str = "plateau", x_min: float = 0.0,
             n_boot: int = 1000, seed: int = 0, by: str | None = None) -> xr.Dataset:
    """Least-squares fit of ``h = alpha * sqrt(x)`` per run and over the ensemble.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many.
    stat, relative, fraction, reference, x_min
        Which points are fitted; see `fit_data`.
    n_boot : int
        Bootstrap resamples of the runs for the ensemble error.
    seed : int
        Seed of the bootstrap (reproducible).
    by : str, optional
        Run coordinate to group the ensemble on (one pooled alpha per value).

    Returns
    -------
    xarray.Dataset, lazy
        Per run (dim run): ``alpha``, ``alpha_se`` (closed form), ``n_points``, ``t_end``,
        ``x_end``, ``completed``. Ensemble (dims [by]): ``alpha_pooled`` (one fit to the points
        of all runs, ``sum_runs sum h sqrt(x) / sum_runs sum x``), ``alpha_pooled_se``
        (bootstrap standard deviation over runs; a single run's closed-form error),
        ``alpha_mean``, ``alpha_sem`` (mean of the per-run alphas and its run-to-run
        standard error), ``n_runs``.
        ``alpha`` has units of [length]**0.5 in reduced units.
    """
    pts = fit_data(ds, stat=stat, relative=relative, fraction=fraction, reference=reference,
                   x_min=x_min)
    x, h, use = pts["x"], pts["h"], pts["use"]
    sx = np.sqrt(x.where(use))
    s_hx = (h * sx).sum(TIME)
    s_xx = (sx ** 2).sum(TIME)
    n = use.sum(TIME)
    alpha = s_hx / s_xx.where(s_xx > 0)
    s2 = ((h - alpha * sx) ** 2).sum(TIME) / (n - 1).where(n >= 2)
    per_run = xr.Dataset({
        "alpha": alpha.assign_attrs(long_name="sqrt-law prefactor of each run", units="1"),
        "alpha_se": np.sqrt(s2 / s_xx).assign_attrs(
            long_name="closed-form standard error of alpha (records taken as independent)",
            units="1"),
        "n_points": n.assign_attrs(long_name="records in the fit range"),
        "t_end": pts["t_end"], "x_end": pts["x_end"], "completed": pts["completed"],
        "_s_hx": s_hx, "_s_xx": s_xx,
    })

    def pooled(sub: xr.Dataset) -> xr.Dataset:
        nr = sub.sizes[RUN]
        counts = ens.bootstrap_counts(nr, n_boot, seed)
        boot = xr.dot(counts, sub["_s_hx"], dim=RUN) / xr.dot(counts, sub["_s_xx"], dim=RUN)
        spread = ens.mean_and_sem(sub["alpha"], RUN)
        return xr.Dataset({
            "alpha_pooled": (sub["_s_hx"].sum(RUN) / sub["_s_xx"].sum(RUN)).assign_attrs(
                long_name="sqrt-law prefactor fitted to the points of all runs", units="1"),
            "alpha_pooled_se": (boot.std("boot", ddof=1) if nr >= 2 else
                                sub["alpha_se"].isel({RUN: 0}, drop=True)).assign_attrs(
                long_name="bootstrap (over runs) standard error of alpha_pooled; for a "
                          "single run its closed-form error", units="1"),
            "alpha_mean": spread["avg"].assign_attrs(long_name="mean of the per-run alphas",
                                                      units="1"),
            "alpha_sem": spread["sem"].assign_attrs(
                long_name="run-to-run standard error of alpha_mean", units="1"),
            "n_runs": xr.DataArray(nr),
        })

    grouped = ens.apply_by(per_run, by, pooled)
    out = ens.merge_per_run(per_run.drop_vars(["_s_hx", "_s_xx"]), grouped, by)
    out.attrs = {**pts.attrs, "model": "h = alpha * sqrt(x)",
                 "method": "closed-form least squares (linear in alpha)",
                 "ensemble_error": f"bootstrap over runs, {n_boot} resamples, seed {seed}",
                 "n_boot": int(n_boot), "seed": int(seed),
                 "units": "1", "units_comment": ens.REDUCED_UNITS,
                 **({"grouped_by": by} if by else {})}
    return out


# --- free power law -------------------------------------------------------------------------------


def power_law(ds: xr.Dataset, *, stat: str = "mean", relative: bool = True,
              fraction: float = 0.9, reference: str = "plateau", x_min: float = 0.0,
              method: str = "curve_fit", n_boot: int = 200, seed: int = 0,
              by: str | None = None) -> xr.Dataset:
    """Fit ``h = a * x**b`` with a free exponent, per run and pooled over the ensemble.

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
        Run coordinate to group the pooled fit on.

    Returns
    -------
    xarray.Dataset, lazy
        Per run (run): ``a``, ``b``, ``a_se``, ``b_se`` (from the fit covariance),
        ``n_points``, ``b_z`` = (b - 1/2) / b_se. Pooled ([by]): ``a_pooled``, ``b_pooled``,
        ``a_pooled_se``, ``b_pooled_se`` (bootstrap over runs; the fit's own error for a
        single run), ``b_pooled_z``, ``n_runs``.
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
    pts = pts.assign(use=pts["use"].astype(float))  # bool dask chunks as float for gufuncs
    kw = dict(output_core_dims=[["param"]], dask="parallelized", output_dtypes=[float],
              dask_gufunc_kwargs={"output_sizes": {"param": len(POWER_PARAMS)},
                                  "allow_rechunk": True})
    per = xr.apply_ufunc(_power_fit_1d, pts["x"], pts["h"], pts["use"],
                         input_core_dims=[[TIME]] * 3, vectorize=True,
                         kwargs={"method": method}, **kw)
    per = per.assign_coords(param=list(POWER_PARAMS))
    per_run = xr.Dataset({p: per.sel(param=p, drop=True) for p in POWER_PARAMS})
    per_run["b_z"] = (per_run["b"] - 0.5) / per_run["b_se"].where(per_run["b_se"] > 0)
    per_run = per_run.assign(t_end=pts["t_end"], x_end=pts["x_end"],
                             completed=pts["completed"])
    pts = pts.assign(x=pts["x"].fillna(0.0), h=pts["h"].fillna(0.0))  # masked by `use`

    def pooled(sub: xr.Dataset) -> xr.Dataset:
        res = xr.apply_ufunc(_power_fit_pooled, sub["x"], sub["h"], sub["use"],
                             input_core_dims=[[RUN, TIME]] * 3,
                             kwargs={"method": method, "n_boot": n_boot, "seed": seed}, **kw)
        res = res.assign_coords(param=list(POWER_PARAMS))
        out = xr.Dataset({f"{p[:-3]}_pooled_se" if p.endswith("_se") else f"{p}_pooled":
                          res.sel(param=p, drop=True) for p in POWER_PARAMS[:4]})
        out["b_pooled_z"] = (out["b_pooled"] - 0.5) / out["b_pooled_se"].where(
            out["b_pooled_se"] > 0)
        out["n_runs"] = xr.DataArray(sub.sizes[RUN])
        return out

    grouped = ens.apply_by(pts, by, pooled)
    out = ens.merge_per_run(per_run, grouped, by)
    out.attrs = {**pts.attrs, "model": "h = a * x**b", "method": method,
                 "ensemble_error": f"bootstrap over runs, {n_boot} resamples, seed {seed}",
                 "n_boot": int(n_boot), "seed": int(seed),
                 "b_z": "(b - 0.5) / b_se: |b_z| < 2 means b = 1/2 is supported",
                 "units": "1", "units_comment": ens.REDUCED_UNITS,
                 **({"grouped_by": by} if by else {})}
    return out


def _power_fit_1d(x, h, use, method):
    """Fit one set of points; returns [a, b, a_se, b_se, n] (NaN when too few points)."""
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
    if method == "curve_fit" and x.size >= 3:
        from scipy.optimize import curve_fit

        try:
            popt, pcov = curve_fit(lambda xx, aa, bb: aa * xx ** bb, x, h, p0=(a, b),
                                   maxfev=20000)
            a, b = popt
            a_se, b_se = np.sqrt(np.diag(pcov))
        except (RuntimeError, ValueError):
            return out
    out[:4] = a, b, a_se, b_se
    return out


def _power_fit_pooled(x, h, use, method, n_boot, seed):
    """Fit the points of all runs (x, h, use: (run, time)) together; bootstrap over runs."""
    best = _power_fit_1d(x.ravel(), h.ravel(), use.ravel(), method)
    nr = x.shape[0]
    if nr < 2 or not np.isfinite(best[1]):
        return best
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(n_boot):
        pick = rng.integers(0, nr, nr)
        draws.append(_power_fit_1d(x[pick].ravel(), h[pick].ravel(), use[pick].ravel(),
                                   method)[:2])
    draws = np.asarray(draws)
    ok = np.isfinite(draws).all(axis=1)
    if ok.sum() >= 2:
        best[2], best[3] = draws[ok].std(axis=0, ddof=1)
    return best


# --- single-grain climb rate --------------------------------------------------------------------


def rise_rate(ds: xr.Dataset, *, stat: str = "mean", t_min: float | None = None,
              t_max: float | None = None, stop_fraction: float | None = 0.9,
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
        (least-squares error), ``intercept``, ``n_points``, ``t_end``. Ensemble ([by]):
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
        "rate_se": fit["slope_se"].assign_attrs(long_name="least-squares error of the rate",
                                                units="1"),
        "intercept": fit["intercept"].assign_attrs(units="1"),
        "n_points": fit["n_points"],
        "t_end": t.where(use & h.notnull()).max(TIME).assign_attrs(units="1"),
    })
    stats = ens.over_runs(per_run["rate"], by=by).rename(avg="rate_mean", sem="rate_sem")
    out = ens.merge_per_run(per_run, stats, by)
    out.attrs = {"model": "h = intercept + rate * t", "statistic": stat,
                 "t_min": -np.inf if t_min is None else float(t_min),
                 "t_max": np.inf if t_max is None else float(t_max),
                 "fit_range": rule, "error": "rate_sem: std over runs (ddof=1) / sqrt(n)",
                 "units": "1", "units_comment": ens.REDUCED_UNITS,
                 **({"grouped_by": by} if by else {})}
    return out
