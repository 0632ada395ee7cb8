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
from datasets import identity, schema
from datasets.reader import run_coordinates

RUN, TIME = schema.RUN, schema.TIME
GROUP = "group"  # dimension of grouped results
SCENE_KEY = "scene_key"

#: Reduced units, as stated in every run file (``units = "1"``).
REDUCED_UNITS = (
    "reduced: length = small-grain diameter d, mass = mass m of a unit-diameter grain, "
    "time = sqrt(m d^2 / epsilon)"
)


def as_runs(ds: xr.Dataset) -> xr.Dataset:
    """Give a single-run dataset a ``run`` dimension of length 1 (no-op with one already).

    The run coordinates of `datasets.open_runs` (``run_id``, ``scene_key``, the short
    parameters ``beta_deg``, ``d_large``, ... and every scene parameter as ``section.key``)
    are lifted from the global attributes, as the multi-run reader does, so that grouping
    works the same for one file and for many.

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
    if "run_id" not in ds.attrs:
        return out
    found = run_coordinates(ds.attrs, ds.encoding.get("source", ""), ds.sizes)
    return out.assign_coords({c: (RUN, [v]) for c, v in found.items() if c not in ds.coords})


def series(da: xr.DataArray) -> xr.DataArray:
    """A per-record series of many runs as one dask chunk along ``run``.

    The small ``(run, time)`` scalars (``mean_vx``, heights, distances: 8 bytes a record)
    split over several chunks (any ``chunks`` a caller gave the reader) would make every
    later operation many tiny tasks, and scheduling them costs more than the arithmetic.
    """
    if RUN in da.dims and da.chunks is not None:
        return da.chunk({RUN: -1})
    return da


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
    """Mean and standard error over runs, one group per scene (and value of `by`).

    Parameters
    ----------
    da : xarray.DataArray
        A per-run quantity with a ``run`` dimension (e.g. a segregation time per run) and
        the run coordinates (``scene_key``, the parameters) of `datasets.open_runs`.
    by : str, optional
        A run parameter (see `resolve_param`); the result gets a ``group`` dimension.

    Returns
    -------
    xarray.Dataset
        ``avg``, ``sem``, ``n`` as in `mean_and_sem`.
    """
    if RUN not in da.dims:
        da = da.expand_dims(RUN)
    return apply_groups(da.to_dataset(name="_v"), by, lambda sub: mean_and_sem(sub["_v"], RUN))


def mean_over_runs(da: xr.DataArray, *, common: bool = True) -> xr.Dataset:
    """Mean over the runs of one group at each time (or distance, ...), with n(t).

    Parameters
    ----------
    da : xarray.DataArray
        Per-run samples with a ``run`` dimension (runs of different length are NaN-padded).
    common : bool
        True (default): ``avg`` and ``sem`` only where every run of the group has data (a
        curve stops where the shortest run ends: its membership never changes); False: at
        every point with data, ``n`` saying how many runs each mean holds.

    Returns
    -------
    xarray.Dataset
        ``avg``, ``sem``, ``n`` (runs with data at each point), as in `mean_and_sem`.
    """
    out = mean_and_sem(da, RUN)
    if common:
        members = int(da.sizes[RUN])
        full = out["n"] >= members
        out["avg"] = out["avg"].where(full)
        out["sem"] = out["sem"].where(full)
    out.attrs["membership"] = (MEMBERSHIP_COMMON if common else MEMBERSHIP_ANY)
    return out


MEMBERSHIP_COMMON = ("common: a mean is given only where every run of its group has data "
                     "(curves stop where the shortest run ends)")
MEMBERSHIP_ANY = "any: a mean over the runs with data at each point; n says how many"


# --- run parameters and groups -------------------------------------------------------------------

#: Short names of `--by` for scene parameters.
ALIASES = {"beta": "protocol.beta_deg", "D": "grains.d_large", "dt": "protocol.dt",
           "g": "protocol.g", "steps": "protocol.steps", "threads": "parallel.threads"}

#: Scene path (section.key) of each short run coordinate of `datasets.schema.RUN_COORDINATES`.
SHORT_PATHS = {
    **{short: attr[len(schema.PARAM_PREFIX):].replace("_", ".", 1)
       for short, attr in schema.RUN_COORDINATES.items()
       if attr.startswith(schema.PARAM_PREFIX)},
    "rotation": "contact.rotation", "dt": "protocol.dt",
}
_SHORT_OF_PATH = {path: short for short, path in SHORT_PATHS.items()}

#: How a group label names a parameter value (``{}``: the value).
PRETTY = {
    "protocol.beta_deg": "β = {}°", "grains.d_large": "D = {}", "contact.mu": "μ = {}",
    "contact.gamma_n": "γ_n = {}", "contact.gamma_s": "γ_s = {}", "protocol.g": "g = {}",
    "protocol.dt": "dt = {}",
    "grains.n_small": "{} small grains", "grains.n_large": "{} large grains",
    "protocol.steps": "{} steps", "parallel.threads": "{} threads", "seed": "seed {}",
}


def run_coords(ds: xr.Dataset | xr.DataArray) -> list[str]:
    """Names of the coordinates along ``run`` (the ``run`` index itself excluded)."""
    return [n for n, c in ds.coords.items() if c.dims == (RUN,) and n != RUN]


def resolve_param(ds: xr.Dataset | xr.DataArray, name: str) -> str:
    """The run coordinate a parameter name refers to.

    Accepted: a run coordinate as it is (``beta_deg``, ``rotation``, ``contact.mu``,
    ``seed``...), a scene parameter as ``section.key``, a bare key that names one scene
    parameter only (``mu``, ``damping_velocity``), or one of `ALIASES` (beta, D, dt, g,
    steps, threads). Where a short coordinate exists for a scene parameter it is preferred
    (``protocol.beta_deg`` -> ``beta_deg``).

    Raises
    ------
    AnalysisError
        For an unknown or ambiguous name, listing what is available.
    """
    coords = run_coords(ds)
    path = ALIASES.get(name, name)
    if path in _SHORT_OF_PATH and _SHORT_OF_PATH[path] in coords:
        return _SHORT_OF_PATH[path]
    if path in coords:
        return path
    matches = sorted({c for c in coords if "." in c and c.rsplit(".", 1)[1] == name})
    if len(matches) == 1:
        short = _SHORT_OF_PATH.get(matches[0])
        return short if short in coords else matches[0]
    if len(matches) > 1:
        raise AnalysisError(f"cannot group by {name!r}: it names {len(matches)} scene "
                            f"parameters ({', '.join(matches)}); give one as section.key")
    short = [c for c in coords if "." not in c and c not in _BOOKKEEPING]
    scene = [c for c in coords if "." in c]
    raise AnalysisError(
        f"cannot group by {name!r}: not a run parameter (available: "
        f"{', '.join(short) or 'none'}; any scene parameter as section.key"
        f"{' such as ' + ', '.join(scene[:3]) if scene else ''}; aliases "
        f"{', '.join(ALIASES)})")


# Run coordinates that are bookkeeping, not parameters.
_BOOKKEEPING = frozenset({"run_id", "path", "trajectory", "parent_run_id", "n_records",
                          "scene_key", "run_status"})


def _physical(path: str) -> bool:
    """Whether a scene path (section.key) is part of the scene key (`datasets.identity`)."""
    section, _, key = path.partition(".")
    for sec, k in identity.NON_PHYSICAL:
        if section == sec and (k is None or k == key):
            return False
    return True


def _value(v):
    return v.item() if hasattr(v, "item") else v


def format_value(name: str, value) -> str:
    """A parameter value as a group label reads it: ``β = 20°``, ``rotation off``..."""
    path = SHORT_PATHS.get(name, name)
    value = _value(value)
    key = path.rsplit(".", 1)[-1]
    if path in ("contact.rotation",) or isinstance(value, (bool, np.bool_)):
        return f"{key} {'on' if value else 'off'}"
    if path == "grains.d_small_min" and isinstance(value, (float, int, np.number)):
        return ("monodisperse" if value >= 1 else
                f"polydisperse (small d from {value:g} to 1)")
    if (isinstance(value, (float, np.floating)) and np.isnan(value)) or value == "":
        text = "unset"  # a run that does not record the parameter
    elif isinstance(value, (float, int, np.floating, np.integer)):
        text = f"{value:g}"
    else:
        text = str(value)
    return PRETTY.get(path, f"{key} = {{}}").format(text)


def _same(a, b) -> bool:
    a, b = _value(a), _value(b)
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return a == b


def scene_parameters(ds: xr.Dataset | xr.DataArray) -> list[str]:
    """The run coordinates that are physical scene parameters, one name per parameter
    (the short one where it exists)."""
    coords = run_coords(ds)
    out, seen = [], set()
    for c in coords:
        if c in _BOOKKEEPING or c == "seed":
            continue
        path = SHORT_PATHS.get(c, c)
        if "." not in path or not _physical(path) or path in seen:
            continue
        seen.add(path)
        out.append(_SHORT_OF_PATH[path] if _SHORT_OF_PATH.get(path) in coords else c)
    return out


def differing_parameters(ds: xr.Dataset | xr.DataArray, index_sets) -> list[str]:
    """Scene parameters whose value differs between groups of runs (each group given by
    its run positions; the first run of a group stands for it)."""
    firsts = [int(idx[0]) for idx in index_sets]
    out = []
    for name in scene_parameters(ds):
        values = ds[name].to_numpy()[firsts]
        if any(not _same(v, values[0]) for v in values[1:]):
            out.append(name)
    return out


class Group:
    """One group of runs that may be averaged: one scene key (and one value of `by`)."""

    def __init__(self, index: np.ndarray, key: str, value, label: str, params: dict):
        self.index, self.key, self.value, self.label, self.params = (index, key, value,
                                                                     label, params)

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return f"Group({self.label!r}, {self.index.size} runs)"


def _scene_keys(ds: xr.Dataset | xr.DataArray) -> np.ndarray | None:
    if "scene_key" not in ds.coords or ds["scene_key"].dims != (RUN,):
        return None
    return np.asarray([str(k) for k in ds["scene_key"].to_numpy()])


def groups(ds: xr.Dataset | xr.DataArray, by: str | None = None) -> list[Group]:
    """Split runs into groups that can be averaged: one per scene key and value of `by`.

    Parameters
    ----------
    ds : xarray.Dataset or DataArray
        Runs along ``run`` with the run coordinates of `datasets.open_runs`.
    by : str, optional
        A run parameter (`resolve_param`). None: one group per scene key (one group when
        all runs share a scene).

    Returns
    -------
    list of Group
        Sorted by the value of `by`, then by label. Each label names the value of `by`
        and every scene parameter that differs between the groups (``β = 20°, rotation
        off``).

    Raises
    ------
    AnalysisError
        For an unknown parameter, or when several runs have no scene key to compare.
    """
    nr = int(ds.sizes.get(RUN, 1))
    keys = _scene_keys(ds)
    if keys is None or (keys == "").any():
        if nr > 1:
            raise AnalysisError(
                "cannot tell whether the runs share one scene: they have no scene_key "
                "(open them with analysis.open_runs, which records it)")
        keys = np.array([""] * nr)
    name = None if by is None else resolve_param(ds, by)
    if name is None:
        uniq = list(dict.fromkeys(keys))
        if len(uniq) == 1:
            return [Group(np.arange(nr), uniq[0], None, "", {})]
        # Several scenes and nothing to group on: one group per scene, named by what differs.
        index_sets = [np.flatnonzero(keys == k) for k in uniq]
        diff = differing_parameters(ds, index_sets)
        out = []
        for key, idx in zip(uniq, index_sets):
            params = {d: _value(ds[d].to_numpy()[idx[0]]) for d in diff}
            label = _label([format_value(d, v) for d, v in params.items()], key)
            out.append(Group(idx, key, key, label, params))
        return sorted(out, key=lambda g: g.label)
    values = ds[name].to_numpy()
    if values.dtype.kind == "f" and np.isnan(values).any():
        raise AnalysisError(f"cannot group by {name!r}: {int(np.isnan(values).sum())} of "
                            f"{values.size} runs do not record it")
    pairs = list(dict.fromkeys(zip(keys, (_value(v) for v in values))))
    index_sets = [np.flatnonzero((keys == k) & np.array([_same(v, val) for v in values]))
                  for k, val in pairs]
    diff = [d for d in differing_parameters(ds, index_sets)
            if SHORT_PATHS.get(d, d) != SHORT_PATHS.get(name, name)]
    out = []
    for (key, val), idx in zip(pairs, index_sets):
        params = {d: _value(ds[d].to_numpy()[idx[0]]) for d in diff}
        label = _label([format_value(name, val)] + [format_value(d, v)
                                                    for d, v in params.items()], key)
        out.append(Group(idx, key, val, label, params))
    return sorted(out, key=lambda g: (_sort_key(g.value), g.label))


#: Entries a group label names at most; the rest are counted and the scene key added, so
#: labels stay readable (and distinct) when scenes differ in many parameters. Every
#: differing parameter is a coordinate along ``group`` all the same.
LABEL_ENTRIES = 4


def _label(entries: list[str], key: str) -> str:
    if not entries:
        return f"scene {key}"
    if len(entries) <= LABEL_ENTRIES:
        return ", ".join(entries)
    rest = len(entries) - LABEL_ENTRIES
    return (", ".join(entries[:LABEL_ENTRIES])
            + f" and {rest} more parameter{'s' if rest > 1 else ''} (scene {key})")


def _sort_key(v):
    return (0, float(v), "") if isinstance(v, (int, float, np.number, bool)) else (1, 0.0,
                                                                                  str(v))


def apply_groups(ds: xr.Dataset, by: str | None, func: Callable[[xr.Dataset], xr.Dataset]
                 ) -> xr.Dataset:
    """Apply `func` to each group of runs (`groups`) and stack the results along ``group``.

    Parameters
    ----------
    ds : xarray.Dataset
        Runs with a ``run`` dimension.
    by : str or None
        Run parameter to group on. None: `func` is applied to all runs at once when they
        share one scene, else to each scene (grouped by ``scene_key``).
    func : callable
        ``func(subset) -> xarray.Dataset``, where `subset` holds the runs of one group.

    Returns
    -------
    xarray.Dataset
        With `by` None and one scene, ``func(ds)`` plus a scalar coordinate ``n_runs``
        and ``attrs["scene_key"]``. Otherwise a
        leading dimension ``group`` whose index holds the labels (``β = 20°, rotation
        off``), with coordinates along ``group``: the value of `by` (under its coordinate
        name, indexed, so that ``res.sel(beta_deg=20)`` works), ``scene_key``, ``n_runs``
        and the other scene parameters that differ between groups. ``attrs["grouped_by"]``
        names the coordinate. Attributes of the first group are kept.
    """
    found = groups(ds, by)
    if len(found) == 1 and by is None:
        out = func(ds).assign_coords(n_runs=int(found[0].index.size))
        if found[0].key:
            out.attrs["scene_key"] = found[0].key
        return out
    name = SCENE_KEY if by is None else resolve_param(ds, by)
    parts = []
    for g in found:
        part = func(ds.isel({RUN: g.index}))
        part = part.drop_vars([n for n, c in part.coords.items() if RUN in c.dims])
        parts.append(part.expand_dims({GROUP: [g.label]}))
    out = xr.concat(parts, dim=GROUP, combine_attrs="override", coords="minimal",
                    compat="override", join="outer")
    coords = {name: [g.value for g in found], SCENE_KEY: [g.key for g in found],
              "n_runs": [int(g.index.size) for g in found]}
    for p in found[0].params:
        coords[p] = [g.params[p] for g in found]
    out = out.assign_coords({c: (GROUP, np.asarray(v)) for c, v in coords.items()})
    out = out.set_xindex(name)
    out.attrs["grouped_by"] = name
    return out


def group_rows(res: xr.Dataset):
    """(label, n_runs, subset) for each group of a result of `apply_groups` (one entry with
    label "" for an ungrouped result)."""
    if GROUP in res.dims:
        return [(str(lab), int(res["n_runs"].to_numpy()[i]), res.isel({GROUP: i}))
                for i, lab in enumerate(res[GROUP].to_numpy())]
    n = int(res["n_runs"]) if "n_runs" in res.coords or "n_runs" in res else 1
    return [("", n, res)]


def runs_of_group(res: xr.Dataset, label: str) -> np.ndarray:
    """Positions of the runs of the group `label` in a merged per-run + per-group result
    (`merge_per_run`); every run for an ungrouped one."""
    n = res.sizes.get(RUN, 1)
    if not label or "group_of_run" not in res.coords:
        return np.arange(n)
    return np.flatnonzero(res["group_of_run"].to_numpy() == label)


def merge_per_run(per_run: xr.Dataset, grouped: xr.Dataset, by: str | None) -> xr.Dataset:
    """Merge per-run results (dim ``run``) with per-group ones (dim ``group``).

    A run coordinate that also names a coordinate of the groups (the parameter grouped on,
    ``n_runs``, ``scene_key``, ...) is kept as ``<name>_of_run``; ``group_of_run`` gives the
    label of each run's group.
    """
    if GROUP in grouped.dims:
        labels = np.empty(per_run.sizes[RUN], dtype=object)
        for lab, idx in zip(grouped[GROUP].to_numpy(), _group_index(per_run, grouped)):
            labels[idx] = str(lab)
        per_run = per_run.assign_coords(group_of_run=(RUN, labels.astype(str)))
    clash = [n for n in per_run.coords if n in grouped.coords and n != RUN
             and per_run[n].dims == (RUN,)]
    per_run = per_run.rename_vars({n: f"{n}_of_run" for n in clash})
    return xr.merge([per_run, grouped], combine_attrs="drop", compat="override", join="outer")


def _group_index(per_run: xr.Dataset, grouped: xr.Dataset) -> list[np.ndarray]:
    by = grouped.attrs["grouped_by"]
    keys = _scene_keys(per_run)
    values = per_run[by].to_numpy()
    out = []
    for i in range(grouped.sizes[GROUP]):
        key, val = str(grouped["scene_key"].to_numpy()[i]), grouped[by].to_numpy()[i]
        out.append(np.flatnonzero((keys == key) & np.array([_same(v, val) for v in values])))
    return out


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
