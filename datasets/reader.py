"""Lazy, validated reading of one run file or many (stacked along a new ``run`` dimension).

Data come back as dask arrays with one chunk per variable (DATA.md: netCDF's on-disk
chunks as dask chunks made 50 files 30,700 tasks and 4.8 s; whole-variable chunks 400
tasks and 0.19 s). Pass ``chunks`` to choose otherwise.
"""

from __future__ import annotations

import glob
import json
import os
import pathlib
import warnings
from collections.abc import Iterable

import numpy as np
import xarray as xr

from datasets import identity, schema
from datasets._files import open_dataset
from datasets.errors import (DuplicateRunsWarning, RunFileError, SchemaError,
                             SkippedFilesWarning)
from datasets.validate import identity_problems, problems

__all__ = ["RunFileError", "expand_paths", "open_run", "open_runs"]

# xarray: an integer for chunks means that many elements a chunk along every dimension;
# -1 means the whole dimension, i.e. one chunk per variable.
_WHOLE = -1

# Run coordinates holding text; the rest are numbers (NaN when a file lacks the attribute).
_TEXT_RUN_COORDINATES = frozenset({"run_status"})

_GLOB_CHARS = frozenset("*?[")


def open_run(path: str | os.PathLike, *, validate: bool = True, chunks=None) -> xr.Dataset:
    """Open one run file lazily.

    Parameters
    ----------
    path : str or os.PathLike
        A run file; an unfinished ``NAME.nc.part`` is accepted (``run_status`` then says
        ``"running"``, or the run was killed).
    validate : bool, default True
        Check the whole schema (`datasets.validate.problems`). Foreign files and newer
        major schema versions are refused even when False.
    chunks : dict or int, optional
        Dask chunks; by default one chunk per variable.

    Returns
    -------
    xarray.Dataset
        Dimensions ``time``, ``grain``, ``layer``, ``nv``, ``base``, ``event``; dask-backed.

    Raises
    ------
    RunFileError
        If the file is missing, not netCDF, truncated or corrupt, foreign, of a newer
        schema, or (with `validate`) breaks the schema -- then a `SchemaError` listing
        every problem.
    """
    ds = open_dataset(path, chunks=_WHOLE if chunks is None else chunks)
    try:
        found = problems(ds) if validate else identity_problems(ds.attrs)
    except Exception as err:  # reading the small variables can still hit a corrupt chunk
        ds.close()
        raise RunFileError(path, f"cannot be read (truncated or corrupt file?): {err}") from err
    if found:
        ds.close()
        raise SchemaError(path, found)
    return ds


def expand_paths(paths_or_globs) -> list[pathlib.Path]:
    """Expand glob patterns (each sorted) and literal paths, dropping repeats.

    Raises
    ------
    FileNotFoundError
        If nothing is left, naming the patterns.
    """
    if isinstance(paths_or_globs, (str, os.PathLike)):
        paths_or_globs = [paths_or_globs]
    patterns = [os.fspath(p) for p in paths_or_globs]
    out: dict[pathlib.Path, None] = {}  # ordered set
    for pattern in patterns:
        # A literal name is kept even if missing, so that the error names that file.
        matches = sorted(glob.glob(pattern)) if _GLOB_CHARS & set(pattern) else [pattern]
        for m in matches:
            out.setdefault(pathlib.Path(m), None)
    if not out:
        raise FileNotFoundError(f"no run files match {patterns}")
    return list(out)


def open_runs(paths_or_globs: str | os.PathLike | Iterable[str | os.PathLike], *,
              skip_bad: bool = False, chunks=None) -> xr.Dataset:
    """Open many run files lazily as one dataset with a leading ``run`` dimension.

    Parameters
    ----------
    paths_or_globs : path, glob pattern, or an iterable of them
        Patterns are expanded and sorted; one file is one run.
    skip_bad : bool, default False
        Leave out files that cannot be opened or break the schema, warn
        (`SkippedFilesWarning`) and list them in ``attrs["skipped_files"]`` (JSON list of
        ``{"path", "reason"}``). If False the first bad file raises.
    chunks : dict or int, optional
        Dask chunks per file; by default one chunk per variable and file.

    Returns
    -------
    xarray.Dataset
        Every data variable gains a leading ``run`` dimension (the per-grain statics too,
        since grains may differ between runs). The ``run`` index holds the ``run_id``s;
        coordinates along ``run``: ``run_id``, ``path`` and the run parameters of
        `schema.RUN_COORDINATES` (NaN, or "" for text, where a file lacks the attribute).
        ``time``, ``grain``, ``layer``, ``base`` and ``event`` are outer-joined, so runs of
        different length or size are NaN-padded. Attributes equal in all runs are kept.

    Raises
    ------
    FileNotFoundError
        If no file matches.
    RunFileError
        For the first bad file (``skip_bad=False``), or when every file is bad.
    ValueError
        If the runs cannot be combined (e.g. two files share a run_id).
    """
    paths = expand_paths(paths_or_globs)
    opened: list[xr.Dataset] = []  # the files, closed together with the result
    runs: list[xr.Dataset] = []
    skipped: list[dict[str, str]] = []
    try:
        for path in paths:
            try:
                opened.append(open_run(path, chunks=chunks))
                runs.append(_as_run(opened[-1], path))
            except RunFileError as err:
                if not skip_bad:
                    raise
                skipped.append({"path": os.fspath(path), "reason": err.reason})
        if not runs:
            raise RunFileError(paths[0], f"none of the {len(paths)} files is usable: "
                                         + "; ".join(f"{s['path']}: {s['reason']}"
                                                     for s in skipped))
        runs, duplicates = _drop_duplicates(_common_run_coordinates(runs))
        try:
            # DATA.md, "Opening many runs lazily"; join="outer" pads runs of different
            # length (or grain count) with NaN instead of refusing them.
            combined = xr.combine_nested(
                runs, concat_dim=schema.RUN, data_vars="minimal", coords="minimal",
                compat="override", join="outer", combine_attrs="drop_conflicts")
        except (ValueError, TypeError, KeyError) as err:
            raise ValueError(f"cannot combine the runs {[os.fspath(p) for p in paths]}: "
                             f"{err}") from err
    except BaseException:
        _close_all(opened)
        raise
    combined.set_close(lambda: _close_all(opened))
    if duplicates:
        combined.attrs["duplicate_files"] = json.dumps(duplicates)
        warnings.warn(_duplicates_message(duplicates), DuplicateRunsWarning, stacklevel=2)
    if skipped:
        combined.attrs["skipped_files"] = json.dumps(skipped)
        warnings.warn(f"skipped {len(skipped)} bad run file(s): "
                      + "; ".join(f"{s['path']} ({s['reason'].splitlines()[0]})"
                                  for s in skipped),
                      SkippedFilesWarning, stacklevel=2)
    return combined


def _as_run(ds: xr.Dataset, path: pathlib.Path) -> xr.Dataset:
    """One file as a one-run slice: index the unindexed dimensions, add the ``run`` dim,
    lift the run parameters from attributes to coordinates along ``run``."""
    # Without an index, base and event (whose lengths differ between runs) could not be
    # outer-joined.
    ds = ds.assign_coords({dim: np.arange(ds.sizes[dim]) for dim in (schema.BASE, schema.EVENT)
                           if dim in ds.sizes and dim not in ds.coords})
    # The run parameters must become coordinates: left as attributes, combine_attrs would
    # keep one value for all runs, or none (DATA.md).
    run = ds.expand_dims({schema.RUN: [str(ds.attrs["run_id"])]})
    coords = {name: (schema.RUN, [value])
              for name, value in run_coordinates(ds.attrs, path, ds.sizes).items()}
    return run.assign_coords(coords)


def run_coordinates(attrs: dict, path, sizes) -> dict:
    """The coordinates along ``run`` of one run file, as scalars: identity (``run_id``,
    ``scene_key``, ``trajectory``, ``parent_run_id``), ``path``, ``n_records``, the short
    parameters of `schema.RUN_COORDINATES` and every scene parameter as ``section.key``
    (`datasets.identity.scene_parameters`)."""
    out = {**identity.run_identity(attrs), "path": os.fspath(path),
           "n_records": int(sizes.get(schema.TIME, 0))}
    for coord, attr in schema.RUN_COORDINATES.items():
        default = "" if coord in _TEXT_RUN_COORDINATES else np.nan
        out[coord] = np.asarray(attrs.get(attr, default)).item()
    for name, value in identity.scene_parameters(attrs).items():
        out[name] = str(value) if isinstance(value, str) else np.asarray(value).item()
    return out


def _common_run_coordinates(runs: list[xr.Dataset]) -> list[xr.Dataset]:
    """Give every run the run coordinates any run has (a scene parameter newer software
    added, say): NaN for numbers, "" for text where a file lacks one."""
    kinds: dict[str, str] = {}
    for ds in runs:
        for name, c in ds.coords.items():
            if c.dims == (schema.RUN,) and name != schema.RUN:
                kinds.setdefault(name, c.dtype.kind)
    out = []
    for ds in runs:
        missing = {name: (schema.RUN, ["" if kind in "OUS" else np.nan])
                   for name, kind in kinds.items() if name not in ds.coords}
        out.append(ds.assign_coords(missing) if missing else ds)
    return out


def _close_all(datasets: list[xr.Dataset]) -> None:
    for ds in datasets:
        ds.close()


def _drop_duplicates(runs: list[xr.Dataset]) -> tuple[list[xr.Dataset], list[dict]]:
    """Keep one file per trajectory (`datasets.identity.trajectory_key`): the one with the
    most records (the first given on a tie). Returns the runs kept, in the order given, and
    one ``{"trajectory", "kept", "dropped"}`` entry per trajectory held more than once.

    Raises ValueError for two different trajectories under one run_id (copies edited by
    hand?): the run index could not tell them apart."""
    groups: dict[str, list[int]] = {}
    for i, ds in enumerate(runs):
        groups.setdefault(str(ds["trajectory"].values[0]), []).append(i)
    keep, duplicates = set(), []
    for trajectory, members in groups.items():
        best = max(members, key=lambda i: (int(runs[i]["n_records"].values[0]), -i))
        keep.add(best)
        if len(members) > 1:
            path = lambda i: str(runs[i]["path"].values[0])  # noqa: E731
            duplicates.append({"trajectory": trajectory, "kept": path(best),
                               "dropped": [path(i) for i in members if i != best]})
    kept = [ds for i, ds in enumerate(runs) if i in keep]
    seen: dict[str, str] = {}
    for ds in kept:
        run_id, path = str(ds["run_id"].values[0]), str(ds["path"].values[0])
        if run_id in seen:
            raise ValueError(f"cannot combine the runs: {seen[run_id]} and {path} have the "
                             f"same run_id {run_id!r} but different scenes or seeds")
        seen[run_id] = path
    return kept, duplicates


def _duplicates_message(duplicates: list[dict]) -> str:
    n = sum(len(d["dropped"]) for d in duplicates)
    parts = [f"{', '.join(d['dropped'])} repeat{'s' if len(d['dropped']) == 1 else ''} "
             f"{d['kept']}" for d in duplicates]
    return (f"counted {n} run file(s) once: same scene and seed (the same trajectory) as "
            f"another file: " + "; ".join(parts))
