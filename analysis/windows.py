"""The time windows and decision rules of the analysis, defined once.

Every function of `analysis`, the ``chute-analyze`` CLI and the tour notebook take their
windows and thresholds from here, so that "the steady tail" or "the spin-up" means the same
thing everywhere. Each rule is also stated in words (`RULES`), and results that use one
carry that text in their ``attrs``.

Windows (per run: runs of different length each use their own records)

- **after the tilt**: records with ``time >= 0`` (the settling phase is never analysed);
- **steady tail**: the last `TAIL_FRACTION` (10 %) of a run's finite records after the
  tilt, at least `MIN_TAIL_RECORDS`;
- **spin-up**: from the tilt to the first record at which the flow speed ``mean_vx`` reaches
  `SPINUP_FRACTION` (90 %) of its steady-tail mean; after that the flow speed has
  saturated.

Thresholds

- `Z_RISE`, `MIN_RISE`: a significant rise of the large grains (`analysis.segregation.rise_test`);
- `Z_PLATEAU`: the last part of a climb is flat within its noise (a plateau);
- `MIN_INDEPENDENT`: fewest independent points (records over the autocorrelation time) a
  fit window should hold;
- `Z_SQRT`: the free exponent is consistent with 1/2 within this many standard errors;
- `REACH_FRACTION`: segregation reached (the mean large-grain height at this fraction of
  the surface height; also the end of a climb in the fits); `REACH_FRACTION_LOWEST` the same
  for the lowest large grain;
- `EARLY_FRACTION`: the early window of a climb (its initial rate, `early_end`);
- `STEADY_R2`: a climb is steady (not fluctuating) when a straight line explains this
  fraction of its variance;
- `Z_DIFFERENCE`, `MIN_RUNS`: a difference between two ensembles is significant beyond
  this many standard errors, and needs at least this many runs on each side.

Errors of time series account for the correlation of successive records through the
integrated autocorrelation time `integrated_time` (Geyer's initial positive sequence
estimator): ``n`` correlated records carry the information of ``n / tau`` independent ones,
and a standard error computed as if they were independent is too small by ``sqrt(tau)``.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from datasets import schema

TIME, RUN = schema.TIME, schema.RUN

#: Steady tail: this fraction of a run's records (after the tilt), at the end.
TAIL_FRACTION = 0.1
#: ... and at least this many records.
MIN_TAIL_RECORDS = 3
#: Spin-up: until the flow speed first reaches this fraction of its steady-tail mean.
SPINUP_FRACTION = 0.9
#: Variable whose saturation ends the spin-up.
SPINUP_VARIABLE = "mean_vx"
#: Significant rise: more than this many standard errors ...
Z_RISE = 3.0
#: ... and at least this much [small-grain diameters]: one layer of small grains.
MIN_RISE = 1.0
#: Plateau: the last two tail-length blocks differ by at most this many standard errors.
Z_PLATEAU = 2.0
#: A fit window should hold at least this many independent points.
MIN_INDEPENDENT = 10.0
#: The sqrt law is consistent with the data when |b - 1/2| <= Z_SQRT standard errors.
Z_SQRT = 2.0
#: Segregation reached: the mean large-grain height at this fraction of the surface height.
REACH_FRACTION = 0.9
#: The lowest large grain reached the top: its height at this fraction of the surface height.
REACH_FRACTION_LOWEST = 0.75
#: Early window of a climb: the first this fraction of the shortest run of a comparison.
EARLY_FRACTION = 0.25
#: A climb is steady when a straight line in time explains this fraction of its variance.
STEADY_R2 = 0.8
#: A difference between two ensembles is significant beyond this many standard errors ...
Z_DIFFERENCE = 2.0
#: ... and needs at least this many runs on each side (a run-to-run error).
MIN_RUNS = 2

RULES = {
    "after_tilt": "records with time >= 0 (the tilt); the settling phase is never used",
    "steady_tail": (f"the last {TAIL_FRACTION:.0%} of each run's finite records after the "
                    f"tilt (at least {MIN_TAIL_RECORDS})"),
    "spinup": (f"from the tilt to the first record where the flow speed {SPINUP_VARIABLE} "
               f"reaches {SPINUP_FRACTION:.0%} of its mean over the steady tail"),
    "rise": (f"the large grains rose significantly when their height rose from the tilt "
             f"to the steady tail by at least {MIN_RISE:g} small-grain diameter (the bed "
             f"dilates by about half a diameter when it starts to flow) and by more than "
             f"{Z_RISE:g} standard errors (fluctuation of the detrended steady tail, "
             f"correlated records counted by their autocorrelation time)"),
    "plateau": (f"the mean of the steady tail and the mean of the block of as many "
                f"records before it differ by at most {Z_PLATEAU:g} standard errors "
                f"(correlated records counted by their autocorrelation time)"),
    "completed": ("completed: the large grains rose significantly and ended on a plateau "
                  "(or, with reference = surface, reached the stated fraction of the surface "
                  "height)"),
    "independent_points": (f"a fit window should hold at least {MIN_INDEPENDENT:g} "
                           f"independent points: records / autocorrelation time of the fit "
                           f"residuals"),
    "sqrt_verdict": (f"consistent with the sqrt law when the free exponent b of h = a x^b "
                     f"lies within {Z_SQRT:g} standard errors of 1/2, rejected beyond (errors "
                     f"corrected for the time correlation of the series, or from a bootstrap "
                     f"over runs); with fewer than {MIN_INDEPENDENT:g} independent points the "
                     f"law can only be rejected, beyond the 97.5% quantile of Student's t "
                     f"with n_independent - 2 degrees of freedom, and is otherwise "
                     f"inconclusive"),
    "reached": (f"segregation reached: the first record where the mean large-grain height "
                f"is at least {REACH_FRACTION:g} of the surface height (never: not reached "
                f"within the run)"),
    "reached_lowest": (f"the lowest large grain reached the top: its height at least "
                       f"{REACH_FRACTION_LOWEST:g} of the surface height"),
    "early": (f"the early window: from the tilt to {EARLY_FRACTION:g} of the duration of "
              f"the shortest run compared, and for each run at most until it reaches "
              f"{REACH_FRACTION:g} of the surface height"),
    "steady": (f"a climb is steady when a straight line in time explains at least "
               f"{STEADY_R2:g} of the variance of the height (R^2), from the tilt to the "
               f"first arrival at {REACH_FRACTION:g} of the surface height"),
    "difference": (f"a difference between two ensembles is significant beyond "
                   f"{Z_DIFFERENCE:g} standard errors (run-to-run errors, added in "
                   f"quadrature), with at least {MIN_RUNS} runs on each side"),
    "autocorrelation_time": ("tau = 1 + 2 sum of the autocorrelations rho_k, summed in pairs "
                             "while the pair sums stay positive (Geyer's initial positive "
                             "sequence), at least 1"),
}


# --- windows ------------------------------------------------------------------------------------


def after_tilt(ds: xr.Dataset) -> xr.Dataset:
    """Records at or after the tilt (``time >= 0``); selects on the in-memory coordinate."""
    return ds.isel({TIME: np.flatnonzero(ds[TIME].to_numpy() >= 0)})


def tail_length(n_finite: int) -> int:
    """Records in the steady tail of a run with `n_finite` records after the tilt."""
    n = int(n_finite)
    return min(n, max(MIN_TAIL_RECORDS, int(round(TAIL_FRACTION * n))))


def _rank_from_end(ok: xr.DataArray) -> xr.DataArray:
    """Per run: how many finite records lie at or after each record (lazy)."""
    rev = ok.isel({TIME: slice(None, None, -1)}).cumsum(TIME)
    return rev.isel({TIME: slice(None, None, -1)})


def tail_mask(da: xr.DataArray, blocks: int = 1) -> xr.DataArray:
    """True on the steady tail of each run of `da` (lazy; `da` after the tilt).

    Parameters
    ----------
    da : xarray.DataArray
        A series with a ``time`` dimension; NaN where a run has no record.
    blocks : int
        1: the steady tail; 2: the block of as many records just before it.

    Returns
    -------
    xarray.DataArray of bool, like `da`
    """
    ok = da.notnull()
    n = ok.sum(TIME)
    k = np.maximum(np.minimum(n, MIN_TAIL_RECORDS), np.rint(TAIL_FRACTION * n))
    rank = _rank_from_end(ok)
    return ok & (rank > (blocks - 1) * k) & (rank <= blocks * k)


def tail_mean(da: xr.DataArray) -> xr.DataArray:
    """Mean of each run of `da` over its steady tail (lazy)."""
    return da.where(tail_mask(da)).mean(TIME)


def early_end(ds: xr.Dataset) -> float:
    """End of the early window of the runs of `ds` (`RULES["early"]`): `EARLY_FRACTION` of
    the duration of the shortest run after the tilt [reduced time since the tilt]; NaN
    without records after the tilt."""
    ends = np.atleast_1d(last_time(after_tilt(ds)[SPINUP_VARIABLE]).to_numpy())
    ends = ends[np.isfinite(ends)]
    return float(EARLY_FRACTION * ends.min()) if ends.size else float("nan")


def last_time(da: xr.DataArray) -> xr.DataArray:
    """Time of each run's last finite record of `da` (lazy)."""
    return da[TIME].where(da.notnull()).max(TIME)


def spinup_end(ds: xr.Dataset) -> xr.DataArray:
    """End of each run's spin-up: first record after the tilt where the flow speed reaches
    `SPINUP_FRACTION` of its steady-tail mean (`RULES["spinup"]`); NaN if it never does.

    Returns
    -------
    xarray.DataArray, dims (run,) or (), lazy
        Time [reduced time since the tilt].
    """
    v = after_tilt(ds)[SPINUP_VARIABLE]
    if RUN in v.dims and v.chunks is not None:  # one chunk along run (ensemble.series)
        v = v.chunk({RUN: -1})
    reached = v >= SPINUP_FRACTION * tail_mean(v)
    t = v[TIME].where(reached).min(TIME)
    return t.assign_attrs(long_name="end of the spin-up (flow speed saturated)", units="1",
                          rule=RULES["spinup"])


# --- correlated series ------------------------------------------------------------------------


# Residuals whose rms is below this fraction of the data's size are rounding, not noise
ROUNDING = 1e-12


def integrated_time(r: np.ndarray, scale: float = 0.0) -> float:
    """Integrated autocorrelation time of a series, in records (at least 1).

    ``tau = 1 + 2 sum_k rho_k`` over the lags while Geyer's pair sums
    ``rho_{2m} + rho_{2m+1}`` stay positive (the initial positive sequence estimator;
    Geyer, Statist. Sci. 7, 473 (1992)). `r` should be free of trends (residuals). NaNs are
    dropped; fewer than 4 values give 1. Residuals of a fit to data of size `scale` whose
    rms is below ``ROUNDING * scale`` give 1 too: the fit is exact, and the correlation of
    its rounding errors (which depends on the library's arithmetic) says nothing.
    """
    from scipy.signal import correlate

    r = np.asarray(r, dtype=float)
    r = r[np.isfinite(r)]
    n = r.size
    if n < 4:
        return 1.0
    r = r - r.mean()
    c0 = float(r @ r)
    if c0 <= 0 or np.sqrt(c0 / n) <= ROUNDING * abs(scale):
        return 1.0
    rho = correlate(r, r, mode="full", method="auto")[n - 1:] / c0
    total = -1.0  # rho_0 is counted twice by the pair sums below (pair m = 0 is rho_0 + rho_1)
    for m in range(n // 2):
        pair = rho[2 * m] + (rho[2 * m + 1] if 2 * m + 1 < n else 0.0)
        if pair <= 0:
            break
        total += 2.0 * pair
    return float(min(max(total, 1.0), n))


def detrended(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Residuals of a straight-line fit of `y` against `t` (finite points only)."""
    ok = np.isfinite(t) & np.isfinite(y)
    if ok.sum() < 3:
        return y[ok] - np.mean(y[ok]) if ok.any() else np.array([])
    coef = np.polyfit(t[ok], y[ok], 1)
    return y[ok] - np.polyval(coef, t[ok])
