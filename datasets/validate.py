"""Check a run file (or an opened run dataset) against the schema, listing every problem.

Command line::

    python -m datasets.validate FILE... [--json]

prints ``FILE: ok`` or the file's problems, and exits with 0 when every file is fine, 1
otherwise. `safe_problems` runs exactly that in a subprocess, so that a corrupt file that
hangs or crashes the HDF5 library cannot take the caller down.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys

import dask
import numpy as np
import xarray as xr
from dask.base import is_dask_collection

from datasets import schema
from datasets._files import open_dataset
from datasets.errors import RunFileError, SchemaError

__all__ = ["SchemaError", "check", "header_problems", "identity_problems", "problems",
           "safe_problems"]

_IN_MEMORY = "<dataset>"


def _name_of(target) -> str:
    if isinstance(target, xr.Dataset):
        return str(target.encoding.get("source", _IN_MEMORY))
    return os.fspath(target)


def identity_problems(attrs: dict) -> list[str]:
    """Whether these global attributes belong to a run file this reader understands.

    Returns a single problem for a foreign file (no or another ``schema_name``) or a newer
    major schema version, else an empty list. Nothing else can be judged in those cases.
    """
    name = attrs.get("schema_name")
    if name is None:
        return ["not a chute run file: no schema_name attribute (a netCDF file from "
                "elsewhere?)"]
    if name != schema.SCHEMA_NAME:
        return [f"not a chute run file: schema_name is {name!r}, expected "
                f"{schema.SCHEMA_NAME!r}"]
    version = attrs.get("schema_version")
    if version is None:
        return ["schema_version attribute is missing"]
    try:
        major, _ = schema.parse_schema_version(version)
    except ValueError:
        return [f"schema_version {version!r} is not of the form MAJOR.MINOR"]
    if major > schema.SCHEMA_MAJOR:
        return [f"schema_version {version} is newer than this reader "
                f"({schema.SCHEMA_MAJOR}.x); upgrade chute-segregation"]
    if major < schema.SCHEMA_MAJOR:
        return [f"schema_version {version} is older than this reader "
                f"({schema.SCHEMA_MAJOR}.x) and no converter exists"]
    return []


def problems(target: str | os.PathLike | xr.Dataset) -> list[str]:
    """Every way `target` breaks the run-file schema.

    Parameters
    ----------
    target : path or xarray.Dataset
        A run file (``.nc`` or an unfinished ``.nc.part``), or a dataset opened from one.

    Returns
    -------
    list of str
        One sentence per problem; empty when the file is valid. A file that cannot be
        opened at all gives one problem saying why.
    """
    if isinstance(target, xr.Dataset):
        return _dataset_problems(target)
    try:
        ds = open_dataset(target)
    except RunFileError as err:
        return [err.reason]
    with ds:
        return _dataset_problems(ds)


def check(target: str | os.PathLike | xr.Dataset) -> None:
    """Raise `SchemaError` listing every problem of `target`; return None if it is valid."""
    found = problems(target)
    if found:
        raise SchemaError(_name_of(target), found)


def safe_problems(path: str | os.PathLike, timeout: float = 30) -> list[str]:
    """`problems` run in a fresh Python process, immune to hangs and crashes of HDF5.

    Parameters
    ----------
    path : str or os.PathLike
        The file to check.
    timeout : float, default 30
        Seconds before the check is abandoned (the subprocess is killed).

    Returns
    -------
    list of str
        As `problems`; a crash or timeout of the reader is reported as a problem.
    """
    name = os.fspath(path)
    env = dict(os.environ)
    # Make the child import this very package, not a same-named one (Hugging Face's
    # `datasets`) that might come first on its path.
    root = str(pathlib.Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, "-m", "datasets.validate", "--json", name]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return [f"reader timed out after {timeout:g} s (corrupt file?)"]
    if proc.returncode < 0:
        sig = -proc.returncode
        try:
            label = f" ({signal.Signals(sig).name})"
        except ValueError:
            label = ""
        return [f"reader crashed with signal {sig}{label} (corrupt file?)"]
    try:
        return list(json.loads(proc.stdout)[name])
    except (ValueError, KeyError, TypeError):
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return [f"reader failed with exit code {proc.returncode}: {tail[0]}"]


# --- the checks -----------------------------------------------------------------------


def _dataset_problems(ds: xr.Dataset) -> list[str]:
    found, expected = _content_problems(ds.attrs, [str(n) for n in ds.variables])
    if expected is None:
        return found
    for var in expected:
        if var.name in ds.variables:
            found += _variable_problems(ds[var.name], var)
    if schema.NV in ds.sizes and ds.sizes[schema.NV] != 2:
        found.append(f"dimension {schema.NV} has length {ds.sizes[schema.NV]}, expected 2")
    return found + _value_problems(_read_checked_values(ds))


def header_problems(header, values: dict[str, np.ndarray]) -> list[str]:
    """The checks of `problems` that need no netCDF metadata, on a file read through h5py
    (`datasets.h5files.Header`, with the `VALUE_CHECKED` variables in `values`): identity
    and version, required attributes and their values, which variables exist, their
    stored types and sizes, and the values of the small variables. The units, long names
    and flag attributes of each variable are `problems`' alone (the run-file readers use
    this check; ``python -m datasets.validate`` makes the whole one)."""
    found, expected = _content_problems(header.attrs, list(header.shapes))
    if expected is None:
        return found
    for var in expected:
        if var.name in header.shapes:
            found += _stored_problems(var, header.shapes[var.name], header.dtypes[var.name],
                                      header.sizes)
    return found + _value_problems(values)


def _content_problems(attrs: dict, variables: list[str]) -> tuple[list[str], list | None]:
    """Problems of the attributes and of the set of variables; with the variables the file
    must hold (None when the file is foreign or of another major version)."""
    identity = identity_problems(attrs)
    if identity:
        return identity, None
    out: list[str] = []
    version = schema.parse_schema_version(attrs["schema_version"])
    missing = [a for a in schema.required_attrs(version) if a not in attrs]
    if missing:
        out.append(f"missing global attributes: {', '.join(missing)}")
    out += _attribute_value_problems(attrs)

    if "rotation" in attrs:
        rotation = bool(attrs["rotation"])
    else:  # reported above; guess from the content so the variable checks stay useful
        rotation = "omega_layer" in variables
    fields = [f for f in schema.GRAIN_FIELDS if f in variables]
    # stresses: all of them or none, and only since 1.2
    stress = any(v.when == schema.STRESS and v.name in variables for v in schema.VARIABLES)
    if stress and version < (1, 2):
        out.append(f"stress variables in a schema {attrs['schema_version']} file (they came "
                   f"with 1.2)")
    expected = schema.expected_variables(rotation=rotation, grain_fields=fields, stress=stress)
    names = {v.name for v in expected}
    absent = [v.name for v in expected if v.name not in variables]
    extra = sorted(n for n in variables if n not in names)
    if absent:
        out.append(f"missing variables: {', '.join(absent)}")
    if extra:
        why = " (rotation is off)" if not rotation and {"omega"} & set(extra) else ""
        out.append(f"unexpected variables: {', '.join(extra)}{why}")
    return out, expected


def _stored_problems(var: schema.Var, shape: tuple, dtype: np.dtype, sizes: dict) -> list[str]:
    """Type and size of one variable as HDF5 stores it."""
    name = var.name
    if var.dtype == "str":
        # 1.0: variable-length strings (h5py: object); 1.1: characters along event_chars
        fixed = dtype.kind == "S" and dtype.itemsize == 1 and len(shape) == len(var.dims) + 1
        if not (fixed or (dtype.kind == "O" and len(shape) == len(var.dims))):
            return [f"{name}: stored as {dtype} {shape}, expected text"]
        shape = shape[:len(var.dims)]
    elif dtype != np.dtype(var.dtype):
        return [f"{name}: dtype {dtype}, expected {np.dtype(var.dtype)}"]
    if len(shape) != len(var.dims):
        return [f"{name}: {len(shape)} dimensions, expected {var.dims}"]
    # Along the unlimited dimensions a variable may be shorter (a record cut short by a
    # crash): readers pad it, as netCDF does.
    wrong = [f"{d} = {n} (the file's {d} has {sizes.get(d)})" for d, n in zip(var.dims, shape)
             if d not in (schema.TIME, schema.EVENT) and n != sizes.get(d)]
    return [f"{name}: size {', '.join(wrong)}"] if wrong else []


def _attribute_value_problems(attrs: dict) -> list[str]:
    out = []
    conv = attrs.get("Conventions")
    if conv is not None and schema.CONVENTIONS not in str(conv).split():
        out.append(f"Conventions is {conv!r}, expected {schema.CONVENTIONS!r}")
    status = attrs.get("run_status")
    if status is not None and not schema.is_run_status(str(status)):
        out.append(f"run_status {status!r} is not running, completed, interrupted or "
                   f"failed: <reason>")
    rot = attrs.get("rotation")
    if rot is not None and np.asarray(rot).item() not in (0, 1):
        out.append(f"rotation attribute is {rot!r}, expected 0 or 1")
    scene = attrs.get("scene_json")
    if scene is not None:
        try:
            json.loads(scene)
        except (TypeError, ValueError):
            out.append("scene_json is not valid JSON")
    return out


def _variable_problems(da: xr.DataArray, var: schema.Var) -> list[str]:
    out = []
    name = var.name
    if tuple(da.dims) != var.dims:
        out.append(f"{name}: dimensions {tuple(da.dims)}, expected {var.dims}")
    if var.dtype == "str":
        if da.dtype.kind not in "OUS":
            out.append(f"{name}: dtype {da.dtype}, expected strings")
    elif da.dtype != np.dtype(var.dtype):
        out.append(f"{name}: dtype {da.dtype}, expected {np.dtype(var.dtype)}")
    if name in schema.BOUNDS_VARIABLES:
        return out  # long_name and units come from the parent coordinate (CF 7.1)
    units = da.attrs.get("units")
    if var.units is not None and units != var.units:
        out.append(f"{name}: units {units!r}, expected {var.units!r}")
    if not str(da.attrs.get("long_name", "")).strip():
        out.append(f"{name}: long_name missing")
    for key in ("flag_values", "flag_meanings"):
        if key in var.attrs:
            want = _flags(var.attrs[key])
            have = da.attrs.get(key)
            # Flags are only ever appended: a file written before a flag existed lists
            # the leading ones (e.g. event kinds before "extend").
            if have is None or _flags(have) != want[: len(_flags(have))] or not _flags(have):
                out.append(f"{name}: {key} {_show(have)}, expected {_show(var.attrs[key])}")
    return out


def _flags(value) -> list:
    """flag_values as a list; flag_meanings (one string) as a list of words."""
    if isinstance(value, str):
        return value.split()
    return np.atleast_1d(np.asarray(value)).tolist()


def _show(value) -> str:
    return "missing" if value is None else repr(np.asarray(value).tolist())


# The variables whose values (not only their metadata) are checked; all small.
VALUE_CHECKED = (schema.TIME, "step", "species", "event_kind", "diameter", "mass",
                 "layer_bounds", schema.LAYER)


def _read_checked_values(ds: xr.Dataset) -> dict[str, np.ndarray]:
    """The `VALUE_CHECKED` variables present in `ds`, read in one pass.

    One synchronous dask compute for all of them instead of one threaded compute each:
    on a dask-backed file the per-compute overhead (~7 ms here) dominated opening many
    small runs (eight computes a file, 100 files: 6 s of the 16 s it took)."""
    names = [n for n in VALUE_CHECKED if n in ds.variables]
    arrays = [ds.variables[n].data for n in names]
    if any(is_dask_collection(a) for a in arrays):
        arrays = dask.compute(*arrays, scheduler="synchronous")
    return {n: np.asarray(a) for n, a in zip(names, arrays)}


def _value_problems(values: dict[str, np.ndarray]) -> list[str]:
    out = []
    time = values.get(schema.TIME)
    if time is not None and time.dtype.kind == "f" and time.size:
        if not np.all(np.isfinite(time)):
            out.append(f"time has {int(np.sum(~np.isfinite(time)))} missing or non-finite "
                       f"values")
        elif np.any(np.diff(time) <= 0):
            i = int(np.argmax(np.diff(time) <= 0))
            out.append(f"time is not strictly increasing (record {i + 1}: {time[i + 1]!r} "
                       f"after {time[i]!r})")
    step = values.get("step")
    if step is not None and step.dtype.kind in "iu" and np.any(np.diff(step) < 0):
        out.append("step decreases")
    for name, allowed in (("species", (schema.SMALL, schema.LARGE)),
                          ("event_kind", tuple(schema.EVENT_KINDS.values()))):
        vals = values.get(name)
        if vals is not None:
            bad = np.setdiff1d(vals[~_isnan(vals)], allowed)
            if bad.size or np.any(_isnan(vals)):
                shown = bad.tolist() + (["NaN"] if np.any(_isnan(vals)) else [])
                out.append(f"{name} holds {shown}, allowed {list(allowed)}")
    for name in ("diameter", "mass"):
        vals = values.get(name)
        if vals is not None and vals.dtype.kind == "f" and not np.all(vals > 0):
            out.append(f"{name} has missing or non-positive values (write_static not "
                       f"called?)")
    out += _layer_problems(values)
    return out


def _isnan(a: np.ndarray) -> np.ndarray:
    return np.isnan(a) if a.dtype.kind == "f" else np.zeros(a.shape, bool)


def _layer_problems(values: dict[str, np.ndarray]) -> list[str]:
    bounds = values.get("layer_bounds")
    layer = values.get(schema.LAYER)
    if bounds is None or layer is None or bounds.ndim != 2 or bounds.shape[1] != 2:
        return []
    if bounds.shape[0] != layer.shape[0] or bounds.dtype.kind != "f" or not bounds.size:
        return []
    out = []
    lo, hi = bounds[:, 0], bounds[:, 1]
    if not np.all(np.isfinite(bounds)):
        out.append("layer_bounds has missing values (write_static not called?)")
        return out
    if not np.all(hi > lo):
        out.append("layer_bounds: an upper bound does not exceed its lower bound")
    if not np.allclose(lo[1:], hi[:-1], rtol=1e-12, atol=1e-12):
        out.append("layer_bounds: layers are not contiguous (upper bound of each layer "
                   "must equal the lower bound of the next)")
    if not np.allclose(layer, 0.5 * (lo + hi), rtol=1e-12, atol=1e-12):
        out.append("layer: centres are not the means of layer_bounds")
    return out


# --- command line ---------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m datasets.validate``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m datasets.validate",
        description="Check chute run files against the schema.")
    parser.add_argument("files", nargs="+", metavar="FILE")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object {FILE: [problems]} instead of text")
    args = parser.parse_args(argv)
    results = {f: problems(f) for f in args.files}
    if args.json:
        print(json.dumps(results))
    else:
        for f, found in results.items():
            if found:
                print(f"{f}: {len(found)} problem{'s' if len(found) != 1 else ''}")
                for p in found:
                    print(f"  - {p}")
            else:
                print(f"{f}: ok")
    return 1 if any(results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
