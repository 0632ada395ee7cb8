"""Reading run files through h5py: global attributes, sizes, and the values of chosen
variables, without netCDF-C.

A run file is a netCDF-4 file, i.e. an HDF5 file whose variables are HDF5 datasets of the
same names and whose global attributes are HDF5 attributes of the root group. Reading it
with h5py directly is what makes many runs cheap to open: measured on base-size runs
(2020 grains, 201 records, 40 layers), an h5py open costs 0.24 ms against 5.7 ms for
``netCDF4.Dataset``, 13 ms for ``xarray.open_dataset`` (netCDF4 engine) and 89 ms with the
h5netcdf engine, which builds the whole netCDF data model first. It also stays clear of a
netCDF-C/HDF5 crash: opening a schema-1.0 file (variable-length strings) again while
another handle of it is open, closing one and reopening kills the process with netCDF4;
h5py survives the same sequence.

Only what the run-file schema defines is read here; `datasets.validate` (through xarray)
remains the full check of a file's netCDF metadata.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import h5py
import numpy as np

from datasets import schema

# Attributes the netCDF library keeps for itself (netCDF4-python hides them too).
_HIDDEN_ATTRS = frozenset({"_NCProperties", "_Netcdf4Coordinates", "_Netcdf4Dimid",
                           "_nc3_strict", "DIMENSION_LIST", "REFERENCE_LIST", "CLASS",
                           "NAME"})


def decode_attr(value):
    """An HDF5 attribute as netCDF4-python returns it: text as str, a one-element array
    as a scalar, longer arrays as arrays."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO":
            value = np.array([v.decode("utf-8", errors="replace") if isinstance(v, bytes)
                              else v for v in value.ravel()], dtype=object)
        if value.size == 1:
            return value.reshape(()).item() if value.dtype.kind != "O" else value.ravel()[0]
        return value
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass(frozen=True)
class Header:
    """What a run file holds, read without its data: global attributes, the shape and
    dtype of every variable, and the dimension sizes implied by the schema."""

    path: str
    attrs: dict
    shapes: dict      # variable name -> shape (as stored; event_message 1.1: (n, chars))
    dtypes: dict      # variable name -> numpy dtype (as stored)
    sizes: dict       # dimension name -> length

    @property
    def n_records(self) -> int:
        return int(self.sizes.get(schema.TIME, 0))

    @property
    def n_events(self) -> int:
        return int(self.sizes.get(schema.EVENT, 0))


def read_header(path: str | os.PathLike, file: h5py.File | None = None) -> Header:
    """Global attributes and variable shapes of a run file (raises OSError for a file
    HDF5 cannot open). Pass an open `file` to reuse it."""
    if file is None:
        with h5py.File(path, "r") as f:
            return read_header(path, f)
    attrs = {k: decode_attr(v) for k, v in file.attrs.items() if k not in _HIDDEN_ATTRS}
    shapes, dtypes = {}, {}
    for raw in file.id:  # the low-level API: 2.5x faster than file.items() here
        name = raw.decode() if isinstance(raw, bytes) else raw
        if name in schema.VARIABLES_BY_NAME:
            try:
                obj = h5py.h5d.open(file.id, raw)
            except (KeyError, TypeError, ValueError):  # a group of that name: not a variable
                continue
            shapes[name], dtypes[name] = obj.shape, obj.dtype
    sizes: dict[str, int] = {}
    for name, shape in shapes.items():
        for dim, n in zip(schema.VARIABLES_BY_NAME[name].dims, shape):
            sizes[dim] = max(sizes.get(dim, 0), int(n))
    return Header(os.fspath(path), attrs, shapes, dtypes, sizes)


def read_values(file: h5py.File, name: str, index=()) -> np.ndarray:
    """Values of one variable (text decoded to an object array of str), `index` applied
    as h5py slicing."""
    ds = file[name]
    if schema.VARIABLES_BY_NAME[name].dtype == "str":
        raw = ds[index] if index != () else ds[()]
        return decode_text(raw)
    return ds[index] if index != () else ds[()]


def decode_text(raw: np.ndarray) -> np.ndarray:
    """Event messages as stored (1.0: variable-length bytes; 1.1: fixed-length UTF-8
    characters along a last axis) -> object array of str."""
    if raw.dtype.kind == "S" and raw.ndim >= 1 and raw.dtype.itemsize == 1:
        rows = raw.reshape(-1, raw.shape[-1]) if raw.ndim > 1 else raw.reshape(1, -1)
        text = [r.tobytes().rstrip(b"\0").decode("utf-8", errors="replace") for r in rows]
        return np.array(text, dtype=object).reshape(raw.shape[:-1])
    return np.array([v.decode("utf-8", errors="replace") if isinstance(v, bytes) else str(v)
                     for v in raw.ravel()], dtype=object).reshape(raw.shape)
