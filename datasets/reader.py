"""Lazy, validated reading of one run file or many (stacked along a new ``run`` dimension).

What each file holds comes from the run index (`datasets.runindex`: read once through h5py,
remembered while the file is unchanged); the data stay in the files until a computation
needs them, and then only the variables and records it uses are read
(`datasets.stacking`). No file handle stays open between computations, and netCDF-C is
not used to read, so opening the same files again while other datasets of them are open is
safe (the netCDF4 engine crashes on that sequence for schema-1.0 files).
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

from datasets import identity, schema, stacking
from datasets.errors import (DuplicateRunsWarning, RunFileError, SchemaError,
                             SkippedFilesWarning)
from datasets.runindex import RunEntry, RunIndex

__all__ = ["RunFileError", "expand_paths", "open_run", "open_runs", "run_coordinates"]

# Run coordinates holding text; the rest are numbers (NaN when a file lacks the attribute).
_TEXT_RUN_COORDINATES = frozenset({"run_status"})

_GLOB_CHARS = frozenset("*?[")


def open_run(path: str | os.PathLike, *, validate: bool = True, chunks=None,
             index: RunIndex | str | os.PathLike | bool | None = None) -> xr.Dataset:
    """Open one run file lazily.

    Parameters
    ----------
    path : str or os.PathLike
        A run file; an unfinished ``NAME.nc.part`` is accepted (``run_status`` then says
        ``"running"``, or the run was killed).
    validate : bool, default True
        Check the file against the schema (`datasets.validate.header_problems`: its
        structure and values; ``python -m datasets.validate`` also checks every variable's
        netCDF metadata). Foreign files and newer major schema versions are refused even
        when False.
    chunks : dict, optional
        Dask chunks by dimension name; by default one chunk per variable.
    index : RunIndex, folder, False or None
        The run index to use (`datasets.runindex`); None: the default one, False: none.

    Returns
    -------
    xarray.Dataset
        Dimensions ``time``, ``grain``, ``layer``, ``nv``, ``base``, ``event``; dask-backed;
        the file's global attributes.

    Raises
    ------
    RunFileError
        If the file is missing, not netCDF, truncated or corrupt, locked by its writer,
        foreign, of a newer schema, or (with `validate`) breaks the schema -- then a
        `SchemaError` listing every problem.
    """
    entry = _usable(_index(index).entries([path])[0], validate)
    ds = stacking.stack([entry], [str(entry.attrs.get("run_id", ""))],
                        chunks=_per_file(chunks)).isel({schema.RUN: 0}, drop=True)
    # as xarray reads a file: dimensions without a coordinate variable have no index
    ds = ds.drop_vars([schema.BASE, schema.EVENT], errors="ignore")
    ds.attrs = dict(entry.attrs)
    ds.encoding["source"] = os.fspath(path)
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
              skip_bad: bool = False, chunks=None,
              index: RunIndex | str | os.PathLike | bool | None = None) -> xr.Dataset:
    """Open many run files lazily as one dataset with a leading ``run`` dimension.

    Parameters
    ----------
    paths_or_globs : path, glob pattern, or an iterable of them
        Patterns are expanded and sorted; one file is one run.
    skip_bad : bool, default False
        Leave out files that cannot be opened or break the schema, warn
        (`SkippedFilesWarning`) and list them in ``attrs["skipped_files"]`` (JSON list of
        ``{"path", "reason"}``). If False the first bad file raises.
    chunks : dict, optional
        Dask chunks by dimension name (``run``: runs a chunk); by default whole
        dimensions, and along ``run`` blocks of about 16 MB (a power of two of runs).
    index : RunIndex, folder, False or None
        The run index (`datasets.runindex`); None: the default one, False: none.

    Returns
    -------
    xarray.Dataset
        Every data variable gains a leading ``run`` dimension (the per-grain statics too,
        since grains may differ between runs). The ``run`` index holds the ``run_id``s.
        Coordinates along ``run`` (`run_coordinates`): ``run_id``, ``scene_key``,
        ``trajectory``, ``parent_run_id``, ``path``, ``n_records``, the parameters of
        `schema.RUN_COORDINATES` and every scene parameter as ``section.key`` (NaN, or
        "" for text, where a file lacks one). ``time`` and ``layer`` are the union of the
        runs' own, ``grain``, ``base`` and ``event`` as long as the longest run: runs of
        different length or size are NaN-padded. Attributes equal in all runs are kept.
        Files holding the same trajectory (`datasets.identity`: same scene and seed, e.g.
        a rerun or a copy) count once: the one with the most records is kept, the others
        are named in a `DuplicateRunsWarning` and in ``attrs["duplicate_files"]``.

    Raises
    ------
    FileNotFoundError
        If no file matches.
    RunFileError
        For the first bad file (``skip_bad=False``), or when every file is bad.
    ValueError
        If two different trajectories carry the same run_id.
    """
    paths = expand_paths(paths_or_globs)
    entries, skipped = [], []
    for entry in _index(index).entries(paths):
        try:
            entries.append(_usable(entry, validate=True))
        except RunFileError as err:
            if not skip_bad:
                raise
            skipped.append({"path": entry.path, "reason": err.reason})
    if not entries:
        raise RunFileError(paths[0], f"none of the {len(paths)} files is usable: "
                                     + "; ".join(f"{s['path']}: {s['reason']}" for s in skipped))
    coords = [run_coordinates(e.attrs, e.path, {schema.TIME: e.n_records}) for e in entries]
    keep, duplicates = _one_per_trajectory(coords)
    entries, coords = [entries[i] for i in keep], [coords[i] for i in keep]
    ds = stacking.stack(entries, [c["run_id"] for c in coords], chunks=chunks)
    ds = ds.assign_coords(_along_run(coords))
    ds.attrs = _common_attrs([e.attrs for e in entries])
    if duplicates:
        ds.attrs["duplicate_files"] = json.dumps(duplicates)
        warnings.warn(_duplicates_message(duplicates), DuplicateRunsWarning, stacklevel=2)
    if skipped:
        ds.attrs["skipped_files"] = json.dumps(skipped)
        warnings.warn(f"skipped {len(skipped)} bad run file(s): "
                      + "; ".join(f"{s['path']} ({s['reason'].splitlines()[0]})"
                                  for s in skipped),
                      SkippedFilesWarning, stacklevel=2)
    return ds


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


# --- helpers --------------------------------------------------------------------------


def _index(index) -> RunIndex:
    return index if isinstance(index, RunIndex) else RunIndex(index)


def _per_file(chunks):
    if chunks is None or isinstance(chunks, dict):
        return chunks
    raise TypeError(f"chunks = {chunks!r}: give a dict of dimension name -> chunk length")


def _usable(entry: RunEntry, validate: bool) -> RunEntry:
    """`entry` if the file can be read (and, with `validate`, obeys the schema)."""
    if entry.error:
        raise RunFileError(entry.path, entry.error)
    found = entry.problems if validate else [
        p for p in entry.problems if p.startswith(("not a chute run file", "schema_version"))]
    if found:
        raise SchemaError(entry.path, found)
    return entry


def _along_run(coords: list[dict]) -> dict:
    """Per-run scalars -> coordinates along ``run``; a name some runs lack gets NaN (or
    "" for text) there (a scene parameter that newer software added, say)."""
    names = list(dict.fromkeys(n for c in coords for n in c))
    out = {}
    for name in names:
        values = [c.get(name) for c in coords]
        text = any(isinstance(v, str) for v in values)
        fill = "" if text else np.nan
        column = [fill if v is None else (str(v) if text else v) for v in values]
        out[name] = (schema.RUN, np.asarray(column, dtype=object if text else None))
    return out


def _common_attrs(all_attrs: list[dict]) -> dict:
    """The global attributes with one value in every run (xarray's drop_conflicts)."""
    first = all_attrs[0]
    out = {}
    for key, value in first.items():
        if all(key in a and _same(a[key], value) for a in all_attrs[1:]):
            out[key] = value
    return out


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)


def _one_per_trajectory(coords: list[dict]) -> tuple[list[int], list[dict]]:
    """Indices of the runs to keep, one per trajectory (`datasets.identity`): the one with
    the most records, the first given on a tie; and one ``{"trajectory", "kept",
    "dropped"}`` entry per trajectory held more than once.

    Raises ValueError for two different trajectories under one run_id (copies edited by
    hand?): the run index could not tell them apart."""
    groups: dict[str, list[int]] = {}
    for i, c in enumerate(coords):
        groups.setdefault(c["trajectory"], []).append(i)
    keep, duplicates = [], []
    for trajectory, members in groups.items():
        best = max(members, key=lambda i: (coords[i]["n_records"], -i))
        keep.append(best)
        if len(members) > 1:
            duplicates.append({"trajectory": trajectory, "kept": coords[best]["path"],
                               "dropped": [coords[i]["path"] for i in members if i != best]})
    keep.sort()
    seen: dict[str, str] = {}
    for i in keep:
        run_id, path = coords[i]["run_id"], coords[i]["path"]
        if run_id in seen:
            raise ValueError(f"cannot combine the runs: {seen[run_id]} and {path} have the "
                             f"same run_id {run_id!r} but different scenes or seeds")
        seen[run_id] = path
    return keep, duplicates


def _duplicates_message(duplicates: list[dict]) -> str:
    n = sum(len(d["dropped"]) for d in duplicates)
    parts = [f"{', '.join(d['dropped'])} repeat{'s' if len(d['dropped']) == 1 else ''} "
             f"{d['kept']}" for d in duplicates]
    return (f"counted {n} run file(s) once: same scene and seed (the same trajectory) as "
            f"another file: " + "; ".join(parts))
