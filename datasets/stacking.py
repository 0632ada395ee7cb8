"""Many run files as one lazy Dataset: each variable a dask array over (run, ...) whose
chunks read their runs' slices straight from the files when computed.

Why not ``xarray.open_mfdataset`` / ``combine_nested`` (what the reader first did): opening
every file through xarray costs 13 ms (netCDF4 engine) to 89 ms (h5netcdf) a file before
anything is read, and yields one dask chunk per file and variable, so a profile over 1000
runs was a graph of tens of thousands of tasks (measured: 49 s to open 1000 base-size runs,
23 s for one profile). Here the combined layout is computed from the run index
(`datasets.runindex`: sizes, times and layers of every run) and each variable becomes one
`dask.array.from_array` over a `StackedVariable`, chunked along ``run`` only, in blocks of
a few megabytes: a few tasks per variable for any number of runs. Virtual-reference tools
(kerchunk, VirtualiZarr) were not used: they map each HDF5 chunk of each file to a chunk
of the combined array (the profiles are stored in chunks of 16 records), i.e. even more
tasks, and they would add three dependencies.

The combination is xarray's ``join="outer"``: the ``time`` and ``layer`` coordinates of the
result are the union of the runs' own, ``grain``, ``base`` and ``event`` run to the largest
run; a run has NaN (integers become float, text "") where it has no record, layer or grain.
"""

from __future__ import annotations

import math

import dask.array as da
import h5py
import numpy as np
import xarray as xr

from datasets import cf, h5files, schema

#: Bytes of one chunk a variable aims at (a whole number of runs, at least one).
CHUNK_BYTES = 16 * 2**20
#: Dimensions whose coordinate is the union of the runs' values (others are positions).
_VALUED_DIMS = (schema.TIME, schema.LAYER)


class StackedVariable:
    """One variable of many run files as a read-only array of shape (run, *dims).

    Indexing reads, for each run asked for, only its part from its file (h5py), and places
    it at the run's positions along the combined dimensions. Picklable (paths and index
    maps only), so the tasks can run in other processes.

    Parameters
    ----------
    name : str
        The variable (a schema name).
    paths : list of str
        One file per run.
    positions : dict
        For each dimension of the variable, a list (one per run) of int arrays: the
        combined index of each of the run's own entries along it.
    shape : tuple
        Combined (run, *dims) shape.
    dtype : numpy dtype
        Of the result (float where padding needs NaN).
    present : list of bool
        Whether each run's file holds the variable at all.
    token : str
        Names the files' contents (their stamps), for the dask key.
    """

    def __init__(self, name, paths, positions, shape, dtype, present, token=""):
        self.name = name
        self.token = token
        self.paths = list(paths)
        self.positions = positions
        self.shape = tuple(shape)
        self.dtype = np.dtype(dtype)
        self.present = list(present)
        self.ndim = len(self.shape)
        self.dims = schema.VARIABLES_BY_NAME[name].dims

    def __getitem__(self, key):
        key = key if isinstance(key, tuple) else (key,)
        key = key + (slice(None),) * (self.ndim - len(key))
        wanted = [np.arange(n)[k] for n, k in zip(self.shape, key)]
        drop = [np.ndim(w) == 0 for w in wanted]
        wanted = [np.atleast_1d(w) for w in wanted]
        out = np.full([w.size for w in wanted], _fill(self.dtype), dtype=self.dtype)
        for row, run in enumerate(wanted[0]):
            if self.present[run]:
                self._read_run(int(run), wanted[1:], out[row])
        return out[tuple(0 if d else slice(None) for d in drop)]

    def _read_run(self, run: int, wanted: list[np.ndarray], out: np.ndarray) -> None:
        """Fill `out` (the combined cells `wanted` along each dim) from one file."""
        local, targets = [], []
        for axis, (dim, cells) in enumerate(zip(self.dims, wanted)):
            own_positions = self.positions[dim][run]
            n = self.shape[axis + 1]
            if own_positions.size == n and (n == 0 or own_positions[-1] == n - 1):
                own = cells  # the run has every cell of this dimension (the common case)
            else:
                inverse = np.full(n, -1)   # combined cell -> own entry
                inverse[own_positions] = np.arange(own_positions.size)
                own = inverse[cells]
            keep = np.flatnonzero(own >= 0)
            if keep.size == 0:
                return
            local.append(own[keep])
            targets.append(keep)
        ranges = [_as_range(ix) for ix in local]
        if all(r is not None for r in ranges) and self.dtype.kind != "O":
            block = _read_block(self.paths[run], self.name, ranges)
            if block is not None:
                out[np.ix_(*targets)] = block
                return
        with h5py.File(self.paths[run], "r") as f:
            values = _read(f, self.name, local)
        out[np.ix_(*targets)] = values


def _as_range(ix: np.ndarray) -> tuple[int, int] | None:
    """(start, count) if `ix` is a run of consecutive indices, else None."""
    if ix.size and ix[-1] - ix[0] + 1 == ix.size and (ix.size < 3 or np.all(np.diff(ix) == 1)):
        return int(ix[0]), int(ix.size)
    return None


def _read_block(path: str, name: str, ranges: list[tuple[int, int]]) -> np.ndarray | None:
    """A hyperslab of one numeric variable through h5py's low-level API (a third cheaper
    than ``File(path)[name][slices]``, which matters at thousands of reads); None when the
    file holds fewer rows than asked (then `_read` pads them)."""
    # h5py's default file access (HDF5 refuses a second open of a file with another close
    # degree); the file closes when this function's identifiers go
    fid = h5py.h5f.open(path.encode(), h5py.h5f.ACC_RDONLY)
    try:
        dset = h5py.h5d.open(fid, name.encode())
        space = dset.get_space()
        stored = space.shape
        if any(start + count > n for (start, count), n in zip(ranges, stored)):
            return None
        starts = tuple(r[0] for r in ranges) + (0,) * (len(stored) - len(ranges))
        counts = tuple(r[1] for r in ranges) + tuple(stored[len(ranges):])
        block = np.empty(counts, dtype=dset.dtype)
        if block.size:
            space.select_hyperslab(starts, counts)
            dset.read(h5py.h5s.create_simple(counts), space, block)
        return block
    finally:
        fid.close()


def _read(f: h5py.File, name: str, local: list[np.ndarray]) -> np.ndarray:
    """The cells `local` (own indices along each dim) of one variable, rows the file lacks
    (an unlimited dimension written short) as fill."""
    ds = f[name]
    stored = ds.shape[: len(local)]
    inside = [ix < n for ix, n in zip(local, stored)]
    sel = [ix[ok] for ix, ok in zip(local, inside)]
    raw = _take(ds, sel) if all(s.size for s in sel) else None
    if schema.VARIABLES_BY_NAME[name].dtype == "str":
        raw = None if raw is None else h5files.decode_text(raw)
        dtype = object
    else:
        dtype = ds.dtype
    if all(ok.all() for ok in inside) and raw is not None:
        return raw
    full = np.full([ix.size for ix in local], _fill(np.dtype(dtype)), dtype=np.result_type(
        dtype, np.float64) if np.dtype(dtype).kind in "iub" else dtype)
    if raw is not None:
        full[np.ix_(*[np.flatnonzero(ok) for ok in inside])] = raw
    return full


def _take(ds: h5py.Dataset, sel: list[np.ndarray]) -> np.ndarray:
    """``ds[sel]`` reading contiguous ranges as slices (h5py allows one index array per
    read, and slices are faster)."""
    key = []
    for ix in sel:
        if ix.size and np.array_equal(ix, np.arange(ix[0], ix[0] + ix.size)):
            key.append(slice(int(ix[0]), int(ix[0]) + ix.size))
        else:
            key.append(ix)
    arrays = [k for k in key if not isinstance(k, slice)]
    if len(arrays) <= 1:
        return ds[tuple(key)]
    # several scattered index arrays: read the bounding box, then pick
    box = tuple(slice(int(k.min()), int(k.max()) + 1) if not isinstance(k, slice) else k
                for k in key)
    block = ds[box]
    pick = tuple(k - b.start if not isinstance(k, slice) else slice(None)
                 for k, b in zip(key, box))
    return block[np.ix_(*[p if not isinstance(p, slice) else np.arange(block.shape[i])
                          for i, p in enumerate(pick)])]


def _fill(dtype: np.dtype):
    if dtype.kind == "f":
        return np.nan
    if dtype.kind == "O":
        return ""
    return 0


def combined_layout(entries) -> tuple[dict[str, np.ndarray], dict[str, list[np.ndarray]]]:
    """The combined coordinate of each dimension and, per run, where its own entries sit.

    Returns ``coords`` (dim -> combined values: the union of times and layers, positions
    for grain, base, event and nv) and ``positions`` (dim -> one int array per run)."""
    coords: dict[str, np.ndarray] = {}
    positions: dict[str, list[np.ndarray]] = {}
    for dim in (schema.TIME, schema.LAYER):
        own = [e.time if dim == schema.TIME else e.layer for e in entries]
        first = own[0]
        if all(o.shape == first.shape and np.array_equal(o, first) for o in own):
            union = first  # the common case: one set of times for every run
            positions[dim] = [np.arange(first.size)] * len(own)
        else:
            union = np.unique(np.concatenate(own))
            shared: dict[bytes, np.ndarray] = {}  # runs with equal coordinates share one
            positions[dim] = [shared.setdefault(o.tobytes(), np.searchsorted(union, o))
                              for o in own]
        coords[dim] = union
    for dim in (schema.GRAIN, schema.BASE, schema.EVENT, schema.NV):
        sizes = [int(e.sizes.get(dim, 0)) for e in entries]
        ranges: dict[int, np.ndarray] = {}  # one array per size, shared by the runs
        coords[dim] = np.arange(max(sizes, default=0))
        positions[dim] = [ranges.setdefault(n, np.arange(n)) for n in sizes]
    return coords, positions


def stack(entries, run_index: list[str], *, chunks: dict | None = None) -> xr.Dataset:
    """The lazy combined Dataset of the runs `entries` (`datasets.runindex.RunEntry`),
    with ``run`` indexed by `run_index`; data variables only (the caller adds the run
    coordinates and attributes)."""
    coords, positions = combined_layout(entries)
    n_run = len(entries)
    paths = [e.path for e in entries]
    token = da.core.tokenize(paths, [e.stamp for e in entries])
    data_vars = {}
    for var in schema.VARIABLES:
        if var.name in coords and var.dims == (var.name,):
            continue  # a dimension coordinate: its union is the coordinate itself
        if var.name == schema.GRAIN:
            continue
        present = [var.name in e.shapes for e in entries]
        if not any(present):
            continue
        shape = (n_run, *(coords[d].size for d in var.dims))
        dtype = _combined_dtype(var, entries, positions, coords, present)
        arr = StackedVariable(var.name, paths, {d: positions[d] for d in var.dims}, shape,
                              dtype, present, token)
        data_vars[var.name] = ((schema.RUN, *var.dims),
                               _dask(arr, var, shape, dtype, chunks),
                               cf.variable_attributes(var))
    out_coords = {schema.RUN: run_index, schema.GRAIN: coords[schema.GRAIN].astype(np.int32)}
    for dim in (schema.TIME, schema.LAYER):
        v = schema.VARIABLES_BY_NAME[dim]
        out_coords[dim] = (dim, coords[dim], cf.variable_attributes(v))
    for dim in (schema.BASE, schema.EVENT):
        if coords[dim].size:
            out_coords[dim] = coords[dim]
    ds = xr.Dataset(data_vars, coords=out_coords)
    ds[schema.GRAIN].attrs = cf.variable_attributes(schema.VARIABLES_BY_NAME[schema.GRAIN])
    return ds


def _combined_dtype(var, entries, positions, coords, present) -> np.dtype:
    if var.dtype == "str":
        return np.dtype(object)
    dtype = np.dtype(var.dtype)
    if dtype.kind == "f":
        return dtype
    full = all(present) and all(
        positions[d][r].size == coords[d].size
        and (d != schema.TIME or entries[r].shapes[var.name][0] >= entries[r].n_records)
        for r in range(len(entries)) for d in var.dims)
    return dtype if full else np.dtype(np.float64)  # NaN needs floats, as in xarray


def _dask(arr: StackedVariable, var, shape, dtype, chunks: dict | None) -> da.Array:
    per_run = max(1, math.prod(shape[1:]) * (8 if dtype.kind == "O" else dtype.itemsize))
    rows = chunks.get(schema.RUN) if chunks else None
    if rows in (None, -1):
        # A power of two, so that the chunks of all variables nest (no rechunking when
        # they meet in one computation).
        rows = 2 ** int(math.log2(max(1, CHUNK_BYTES // per_run)))
        rows = shape[0] if (chunks and chunks.get(schema.RUN) == -1) else min(rows, shape[0])
    dim_chunks = [chunks.get(d, -1) if chunks else -1 for d in var.dims]
    return da.from_array(arr, chunks=(rows, *dim_chunks), lock=False, asarray=True,
                         fancy=True, meta=np.empty((0,) * len(shape), dtype=dtype),
                         name=f"read-{var.name}-{da.core.tokenize(arr.token, shape, rows, dim_chunks)}")
