"""Ensembles of runs: the `run` dimension, time windows, means with standard errors, groups.

Every analysis function accepts either one run (no ``run`` dimension, as `datasets.open_run`
returns it) or many (a ``run`` dimension, as `datasets.open_runs` returns them). `as_runs`
turns the first into the second so that the rest of the package handles one case only.

Nothing here loads data: reductions stay dask-backed until the caller computes them. Only
coordinates (``time``, ``layer`` and the run parameters along ``run``), which xarray holds in
memory anyway, are read to decide what to select.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import xarray as xr

from analysis.errors import AnalysisError
from datasets import schema

RUN, TIME = schema.RUN, schema.TIME

#: Reduced units, as stated in every run file (``units = "1"``).
REDUCED_UNITS = (
    "reduced: length = small-grain diameter d, mass = mass m of a unit-diameter grain, "
    "time = sqrt(m d^2 / epsilon)"
)


def as_runs(ds: xr.Dataset) -> xr.Dataset:
    """Give a single-run dataset a ``run`` dimension of length 1 (no-op with one already).

    The run parameters of `datasets.schema.RUN_COORDINATES` (``beta_deg``, ``d_large``, ...)
    and ``run_id`` are lifted from the global attributes to coordinates along ``run``, as the
    multi-run reader does, so that grouping works the same for one file and for many.

    Parameters
    ----------
    ds : xarray.Dataset
        One run (dims ``time``, ``grain``, ``layer``, ...) or many (plus ``run``).

    Returns
    -------
    xarray.Dataset
        The same data with a ``run`` dimension first on every run-dependent variable.
    """
    if RUN in ds.dims:
        return ds
    # Every data variable becomes per run, static ones included, as open_runs does.
    out = ds.expand_dims({RUN: [str(ds.attrs["run_id"])]} if "run_id" in ds.attrs else RUN)
    coords = {}
    for coord, attr in {**schema.RUN_COORDINATES, "run_id": "run_id"}.items():
        if attr in ds.attrs and coord not in ds.coords:
            coords[coord] = (RUN, [ds.attrs[attr]])
    return out.assign_coords(coords)


def n_runs(ds: xr.Dataset) -> int:
    """Number of runs in `ds` (1 when it has no ``run`` dimension)."""
    return int(ds.sizes.get(RUN, 1))


def require(ds: xr.Dataset, *names: str, why: str = "") -> None:
    """Raise `AnalysisError` naming every variable of `names` that `ds` lacks."""
    missing = [n for n in names if n not in ds.variables]
    if missing:
        reason = f" ({why})" if why else ""
        raise AnalysisError(
            f"the runs lack variable{'s' if len(missing) > 1 else ''} "
            f"{', '.join(missing)}{reason}"
        )


def time_window(ds: xr.Dataset, t_min: float | None = None, t_max: float | None = None,
                *, after_tilt: bool = True) -> xr.Dataset:
    """Records with ``t_min <= time <= t_max``.

    Parameters
    ----------
    ds : xarray.Dataset
        Run(s) with a ``time`` coordinate [reduced time, t = 0 at the tilt].
    t_min, t_max : float, optional
        Window ends, inclusive; open when None.
    after_tilt : bool
        Drop records before the tilt (``time < 0``, the settling phase) as well.

    Raises
    ------
    AnalysisError
        When no record lies in the window.
    """
    t = ds[TIME]
    keep = xr.ones_like(t, dtype=bool)
    if after_tilt:
        keep &= t >= 0
    if t_min is not None:
        keep &= t >= t_min
    if t_max is not None:
        keep &= t <= t_max
    # `time` is an index coordinate: it lives in memory, so this selects without loading data.
    idx = np.flatnonzero(keep.to_numpy())
    if idx.size == 0:
        lo = "-inf" if t_min is None else f"{t_min:g}"
        hi = "inf" if t_max is None else f"{t_max:g}"
        span = (f"{float(t.min()):g} .. {float(t.max()):g}" if t.size else "none")
        raise AnalysisError(f"no records in the time window [{lo}, {hi}] (records span {span})")
    # A window is contiguous: as a slice, the reader reads only its records (dask fuses a
    # slice into the read, not an index array).
    if idx[-1] - idx[0] + 1 == idx.size:
        return ds.isel({TIME: slice(int(idx[0]), int(idx[-1]) + 1)})
    return ds.isel({TIME: idx})


def mean_and_sem(da: xr.DataArray, dim: str = RUN) -> xr.Dataset:
    """Mean over `dim` with its standard error, NaNs skipped.

    Parameters
    ----------
    da : xarray.DataArray
        Samples along `dim` (independent runs, or time blocks of one run).
    dim : str
        Dimension to reduce.

    Returns
    -------
    xarray.Dataset
        ``avg`` (the mean; not called ``mean``, which is a Dataset method), ``sem``
        (sample standard deviation with ``ddof=1`` over sqrt(n); NaN where n < 2) and
        ``n`` (number of finite samples), with `da`'s other dimensions.
    """
    # Written out rather than da.mean/da.std: empty and single samples give NaN quietly
    # instead of numpy's "mean of empty slice" / "degrees of freedom" warnings.
    n = da.count(dim)
    mean = da.sum(dim, skipna=True) / n.where(n > 0)
    ss = ((da - mean) ** 2).sum(dim, skipna=True)
    sem = np.sqrt(ss / (n - 1).where(n >= 2) / n)
    out = xr.Dataset({"avg": mean, "sem": sem, "n": n})
    out["avg"].attrs = dict(da.attrs)
    out["sem"].attrs = {**{k: v for k, v in da.attrs.items() if k == "units"},
                        "long_name": f"standard error of the mean over {dim}"}
    out["n"].attrs = {"long_name": f"number of finite samples along {dim}"}
    return out


def over_runs(da: xr.DataArray, *, by: str | None = None) -> xr.Dataset:
    """Mean and standard error over runs, optionally one group per value of a run coordinate.

    Parameters
    ----------
    da : xarray.DataArray
        A per-run quantity with a ``run`` dimension (e.g. a segregation time per run).
    by : str, optional
        A coordinate along ``run`` (``beta_deg``, ``d_large``, ``rotation``, ...): the result
        gets a dimension of that name with one entry per distinct value.

    Returns
    -------
    xarray.Dataset
        ``avg``, ``sem``, ``n`` as in `mean_and_sem`.
    """
    if RUN not in da.dims:
        da = da.expand_dims(RUN)
    if by is None:
        return mean_and_sem(da, RUN)
    return apply_by(da.to_dataset(name="_v"), by, lambda sub: mean_and_sem(sub["_v"], RUN))


def group_values(ds: xr.Dataset | xr.DataArray, by: str) -> np.ndarray:
    """The distinct values of the run coordinate `by`, sorted.

    Raises
    ------
    AnalysisError
        When `by` is not a coordinate along ``run``.
    """
    if by not in ds.coords or ds[by].dims != (RUN,):
        along = [n for n, c in ds.coords.items() if c.dims == (RUN,) and n != RUN]
        raise AnalysisError(f"cannot group by {by!r}: not a run coordinate "
                            f"(available: {', '.join(along) or 'none'})")
    values = ds[by].to_numpy()
    if values.dtype.kind == "f" and np.isnan(values).any():
        raise AnalysisError(f"cannot group by {by!r}: {int(np.isnan(values).sum())} of "
                            f"{values.size} runs do not record it")
    return np.unique(values)


def apply_by(ds: xr.Dataset, by: str | None, func: Callable[[xr.Dataset], xr.Dataset]
             ) -> xr.Dataset:
    """Apply `func` to each group of runs sharing a value of `by`; stack along a `by` dimension.

    Parameters
    ----------
    ds : xarray.Dataset
        Runs with a ``run`` dimension.
    by : str or None
        Run coordinate to group on; None applies `func` to all runs at once.
    func : callable
        ``func(subset) -> xarray.Dataset``, where `subset` holds the runs of one group.

    Returns
    -------
    xarray.Dataset
        ``func``'s result with a new leading dimension `by` (one entry per group), or
        ``func(ds)`` when `by` is None. Attributes of the first group are kept.
    """
    if by is None:
        return func(ds)
    values = group_values(ds, by)
    coord = ds[by].to_numpy()
    parts = []
    for value in values:
        idx = np.flatnonzero(coord == value)
        part = func(ds.isel({RUN: idx}))
        part = part.drop_vars([n for n, c in part.coords.items() if RUN in c.dims])
        parts.append(part.expand_dims({by: [value]}))
    out = xr.concat(parts, dim=by, combine_attrs="override", coords="minimal",
                    compat="override", join="outer")
    out.attrs["grouped_by"] = by
    return out


def merge_per_run(per_run: xr.Dataset, grouped: xr.Dataset, by: str | None) -> xr.Dataset:
    """Merge per-run results (dim ``run``) with per-group ones (dim `by`).

    The run coordinate `by` would clash with the group dimension of the same name, so it is
    kept as ``<by>_of_run`` (the group each run belongs to).
    """
    if by is not None and by in per_run.coords:
        per_run = per_run.rename_vars({by: f"{by}_of_run"})
    return xr.merge([per_run, grouped], combine_attrs="drop", compat="override", join="outer")


def block_labels(n: int, n_blocks: int) -> np.ndarray:
    """Contiguous block index (0 .. n_blocks-1) of each of `n` consecutive records.

    Parameters
    ----------
    n : int
        Number of records.
    n_blocks : int
        Number of blocks; limited to `n`.

    Returns
    -------
    (n,) int64
        Nearly equal, contiguous blocks in order.
    """
    n_blocks = max(1, min(int(n_blocks), n))
    return (np.arange(n) * n_blocks) // max(n, 1)


def bootstrap_counts(n: int, n_boot: int, seed: int) -> xr.DataArray:
    """How often each of `n` runs is drawn in each of `n_boot` bootstrap resamples.

    Parameters
    ----------
    n : int
        Number of runs.
    n_boot : int
        Number of resamples.
    seed : int
        Seed of `numpy.random.default_rng` (results are reproducible).

    Returns
    -------
    xarray.DataArray, dims (boot, run), float64
        Multinomial counts; each row sums to `n`.
    """
    rng = np.random.default_rng(seed)
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot).astype(float)
    return xr.DataArray(counts, dims=("boot", RUN))


def first_finite_time(reached: xr.DataArray) -> xr.DataArray:
    """Earliest ``time`` at which the boolean `reached` holds (NaN where it never does).

    Parameters
    ----------
    reached : xarray.DataArray, bool
        With a ``time`` dimension (and any others, e.g. ``run``).
    """
    return reached[TIME].where(reached).min(TIME, skipna=True)


def units_attrs(da: xr.DataArray | None = None, **extra) -> dict:
    """Attributes for a result: ``units`` (reduced, "1"), a ``units_comment``, and `extra`.

    ``long_name`` and ``units`` are copied from `da` when given.
    """
    attrs: dict = {"units": "1", "units_comment": REDUCED_UNITS}
    if da is not None:
        for key in ("long_name", "units"):
            if key in da.attrs:
                attrs[key] = da.attrs[key]
    attrs.update({k: v for k, v in extra.items() if v is not None})
    return attrs
