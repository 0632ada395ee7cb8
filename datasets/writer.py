"""Crash-safe writer of one run file (netCDF4-python directly; xarray only reads).

A run is written to ``NAME.nc.part`` and renamed to ``NAME.nc`` by `RunWriter.close`, so a
file without the suffix is always a closed file. Measured behaviour this relies on (and
`tests/datasets_tests/test_dataset_crash.py` checks): uncompressed NETCDF4 with explicit chunks keeps exactly the records
up to the last `RunWriter.sync` through a SIGKILL.

Also here: `truncated_copy` (a run file cut back to its first records and events, for
resuming from a checkpoint) and `OutputLock` (one writer per output name).
"""

from __future__ import annotations

import difflib
import os
import pathlib
from dataclasses import dataclass

import netCDF4
import numpy as np

from datasets import cf, identity, schema
from datasets.fileio import fsync_dir

PART_SUFFIX = ".part"
LOCK_SUFFIX = ".lock"

# Provenance attributes a caller may add besides schema.OPTIONAL_ATTRS: what is needed to
# rerun a dataset exactly (sim.provenance fills them).
PROVENANCE_ATTRS = ("software_commit", "python_version", "numpy_version", "numba_version",
                    "netcdf4_version", "hdf5_version", "netcdf_library_version", "platform")

# Chunk length of 1-D time series and of the event log. They are a few bytes a record, so
# a long chunk keeps HDF5's chunk index short; syncing inside a chunk is safe because the
# file is uncompressed (measured: records up to the last sync survive a SIGKILL).
_SERIES_CHUNK = 1024
_EVENT_CHUNK = 64


@dataclass(frozen=True)
class RunLayout:
    """Sizes and optional content of one run file.

    Parameters
    ----------
    n_grain : int
        Number of mobile grains (length of the ``grain`` dimension).
    n_layer : int
        Number of horizontal layers of the profiles.
    n_base : int
        Number of fixed base disks; 0 for a scene without a base (the ``base`` dimension is
        then an empty unlimited one: netCDF cannot store a fixed dimension of length 0).
    rotation : bool
        Whether grains rotate (transverse force on); without it the angular variables are
        absent.
    grain_fields : tuple of str
        Per-grain series to store, a subset of `schema.GRAIN_FIELDS`. Normalised to schema
        order; ``omega`` is dropped when `rotation` is false.
    stress : bool, default False
        Whether the layer stresses and the base traction are stored (``output.stress``).
    chunk_records : int, default 16
        Time-chunk length of the per-grain and profile variables. Measured: 16-128 records a
        chunk keeps dask task counts low when reading, and uncompressed chunks stay readable
        after a kill whether or not a sync falls inside a chunk.
    """

    n_grain: int
    n_layer: int
    n_base: int
    rotation: bool
    grain_fields: tuple[str, ...] = ()
    chunk_records: int = 16
    stress: bool = False

    def __post_init__(self):
        problems = [f"{name} = {getattr(self, name)!r} must be an integer >= 1"
                    for name in ("n_grain", "n_layer", "chunk_records")
                    if not _is_positive_int(getattr(self, name))]
        if not (_is_positive_int(self.n_base) or self.n_base == 0):
            problems.append(f"n_base = {self.n_base!r} must be an integer >= 0")
        unknown = [f for f in self.grain_fields if f not in schema.GRAIN_FIELDS]
        if unknown:
            problems.append(f"unknown grain_fields {unknown}; allowed: {list(schema.GRAIN_FIELDS)}")
        if problems:
            raise ValueError("invalid RunLayout: " + "; ".join(problems))
        fields = tuple(f for f in schema.GRAIN_FIELDS
                       if f in self.grain_fields and (f != "omega" or self.rotation))
        # Frozen dataclass: normalise through object.__setattr__ once, here.
        object.__setattr__(self, "grain_fields", fields)
        object.__setattr__(self, "rotation", bool(self.rotation))
        object.__setattr__(self, "stress", bool(self.stress))

    @property
    def variables(self) -> list[schema.Var]:
        """Every variable a file of this layout holds."""
        return schema.expected_variables(rotation=self.rotation, grain_fields=self.grain_fields,
                                         stress=self.stress)

    def size(self, dim: str) -> int | None:
        """Length of a dimension; None for the unlimited ones."""
        return {schema.GRAIN: self.n_grain, schema.LAYER: self.n_layer,
                schema.BASE: self.n_base, schema.NV: 2}.get(dim)


def _is_positive_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1


def part_path_for(path: str | os.PathLike) -> pathlib.Path:
    """The in-progress name of a run file: ``path`` + ``".part"``."""
    return pathlib.Path(os.fspath(path) + PART_SUFFIX)


def _rename_no_clobber(src: pathlib.Path, dst: pathlib.Path) -> None:
    """Rename `src` to `dst`; FileExistsError if `dst` exists (atomically where the file
    system has hard links)."""
    try:
        os.link(src, dst)
    except FileExistsError:
        raise FileExistsError(f"{dst} appeared while this run was being created: another "
                              f"writer of the same output?") from None
    except OSError:  # no hard links here (FAT, some network file systems)
        if dst.exists():
            raise FileExistsError(f"{dst} appeared while this run was being created: another "
                                  f"writer of the same output?") from None
        os.replace(src, dst)
        return
    os.unlink(src)


class RunWriter:
    """Append-only writer of one run file.

    Create with `RunWriter.create` (new run) or `RunWriter.reopen` (existing ``.part``);
    then `write_static` once, `append` one record per sample, `sync` when a record must
    survive a crash, `log_event` as things happen and `close` with the final status.
    As a context manager, an exception closes the file with ``run_status = "failed: ..."``
    (``"interrupted"`` for Ctrl-C) and a normal exit closes it as ``"completed"``.
    """

    def __init__(self, ds: netCDF4.Dataset, layout: RunLayout, part_path: pathlib.Path,
                 *, static_written: bool, n_records: int = 0):
        # Private: use create() or reopen().
        self._ds = ds
        self.layout = layout
        self._part_path = part_path
        self._final_path = pathlib.Path(os.fspath(part_path)[: -len(PART_SUFFIX)])
        self._records = {v.name: v for v in schema.record_variables(
            rotation=layout.rotation, grain_fields=layout.grain_fields, stress=layout.stress)}
        self._static_written = static_written
        self._n_records = n_records
        self._last_time = float(ds[schema.TIME][n_records - 1]) if n_records else -np.inf
        self._last_step = int(ds["step"][n_records - 1]) if n_records else None
        self._closed = False

    # --- construction -----------------------------------------------------------------

    @classmethod
    def create(cls, path: str | os.PathLike, layout: RunLayout, attrs: dict, *,
               overwrite: bool = False) -> RunWriter:
        """Start a new run file at ``path + ".part"``.

        Parameters
        ----------
        path : str or os.PathLike
            Final name of the run file (``.nc``); parent directories are created.
        layout : RunLayout
            Dimensions and optional content.
        attrs : dict
            Global attributes: every name of `schema.REQUIRED_ATTRS` that the writer does
            not set itself (``run_id``, ``seed``, ``scene_json``, ``command_line``,
            ``software_version``, ``dt``, ``layer_width``, ``chute_length``,
            ``base_diameter``, ``base_pitch``; ``rotation`` may be omitted and then comes
            from `layout`), any ``param_*`` scene parameters, optional names of
            `schema.OPTIONAL_ATTRS`, and overrides of `schema.DEFAULTED_ATTRS`.
        overwrite : bool, default False
            Replace an existing file or ``.part``. The old final file stays in place until
            `close` renames the new one over it.

        Returns
        -------
        RunWriter

        Raises
        ------
        FileExistsError
            If `path` or its ``.part`` exists and `overwrite` is false.
        ValueError
            For missing, unknown or writer-owned attributes, or unstorable values; every
            problem is listed.
        """
        final = pathlib.Path(path)
        if final.name.endswith(PART_SUFFIX):
            raise ValueError(f"{final}: give the final file name; the writer adds {PART_SUFFIX!r}")
        part = part_path_for(final)
        if not overwrite:
            if final.exists():
                raise FileExistsError(
                    f"{final} already exists; choose another output name or pass "
                    f"overwrite=True (sim-run --force) to replace it")
            if part.exists():
                raise FileExistsError(
                    f"{part} exists: an unfinished run (crashed, or still being written); "
                    f"remove it, continue it with RunWriter.reopen, or pass overwrite=True")
        global_attrs = _global_attributes(attrs, layout)
        final.parent.mkdir(parents=True, exist_ok=True)
        # The header is written under a scratch name and the file renamed to the .part
        # once it is on disk: a kill while it is being defined leaves no .part at all
        # (rather than one HDF5 cannot open). The open handle follows the rename. A second
        # creator racing for the scratch name fails on HDF5's lock; os.link refuses to
        # replace a .part another writer made meanwhile (NC_NOCLOBBER's guarantee).
        scratch = pathlib.Path(os.fspath(part) + ".new")
        ds = netCDF4.Dataset(scratch, mode="w", format="NETCDF4")
        try:
            _define(ds, layout, global_attrs)
            ds.sync()  # header on disk: a kill before the first record leaves a valid file
            with open(scratch, "rb+") as fh:
                os.fsync(fh.fileno())
            if overwrite:
                os.replace(scratch, part)
            else:
                _rename_no_clobber(scratch, part)
        except BaseException:
            ds.close()
            scratch.unlink(missing_ok=True)
            raise
        fsync_dir(part.parent)
        return cls(ds, layout, part, static_written=False)

    @classmethod
    def reopen(cls, part_path: str | os.PathLike) -> RunWriter:
        """Open an existing ``.part`` file to append more records (e.g. to resume a run).

        Sets ``run_status`` back to ``"running"``; everything else is kept.
        """
        part = pathlib.Path(part_path)
        if not part.name.endswith(PART_SUFFIX):
            raise ValueError(f"{part}: reopen takes an unfinished run ({PART_SUFFIX} file)")
        if not part.exists():
            raise FileNotFoundError(f"{part}: no such file")
        ds = netCDF4.Dataset(part, mode="a")
        try:
            if ds.getncattr("schema_name") != schema.SCHEMA_NAME:
                raise ValueError(f"{part}: not a {schema.SCHEMA_NAME} file")
            layout = _layout_of(ds)
            ds.setncattr("run_status", schema.RUN_STATUS_RUNNING)
            n = len(ds.dimensions[schema.TIME])
        except BaseException:
            ds.close()
            raise
        return cls(ds, layout, part, static_written=True, n_records=n)

    # --- writing ----------------------------------------------------------------------

    def write_static(self, *, diameter, mass, species, base_x, layer_bounds) -> None:
        """Write the per-grain, base and layer data that do not change in time.

        Parameters
        ----------
        diameter, mass : (n_grain,) float
            Grain diameters and masses (reduced units).
        species : (n_grain,) int
            `schema.SMALL` or `schema.LARGE` per grain.
        base_x : (n_base,) float
            Downstream positions of the base disk centres.
        layer_bounds : (n_layer, 2) float
            Lower and upper height of each layer; the ``layer`` coordinate is their mean.

        Also writes the ``grain`` index coordinate (0 .. n_grain - 1).
        """
        self._require_open()
        lo = self.layout
        arrays = {
            "diameter": _as_array("diameter", diameter, (lo.n_grain,), np.float64),
            "mass": _as_array("mass", mass, (lo.n_grain,), np.float64),
            "species": _as_array("species", species, (lo.n_grain,), np.int8),
            "base_x": _as_array("base_x", base_x, (lo.n_base,), np.float64),
            "layer_bounds": _as_array("layer_bounds", layer_bounds, (lo.n_layer, 2),
                                      np.float64),
        }
        bad = np.setdiff1d(arrays["species"], [schema.SMALL, schema.LARGE])
        if bad.size:
            raise ValueError(f"species holds {bad.tolist()}; allowed: "
                             f"{schema.SMALL} (small), {schema.LARGE} (large)")
        bounds = arrays["layer_bounds"]
        if not np.all(bounds[:, 1] > bounds[:, 0]):
            raise ValueError("layer_bounds: every upper bound must exceed its lower bound")
        arrays["layer"] = bounds.mean(axis=1)
        arrays["grain"] = np.arange(lo.n_grain, dtype=np.int32)
        for name, value in arrays.items():
            self._ds[name][:] = value
        self._static_written = True

    def append(self, *, time: float, step: int, **values) -> int:
        """Write one record (sample); does not sync.

        Parameters
        ----------
        time : float
            Time since the tilt; must exceed the previous record's.
        step : int
            Integration step; must not decrease.
        **values
            Exactly the record variables of this layout
            (`schema.record_variables`), each of shape ``(n_grain,)``, ``(n_layer,)`` or
            scalar according to its dimensions.

        Returns
        -------
        int
            Index of the record just written.
        """
        self._require_open()
        if not self._static_written:
            raise RuntimeError("write_static() must be called before the first append()")
        missing = sorted(set(self._records) - set(values))
        unknown = sorted(set(values) - set(self._records))
        if missing or unknown:
            parts = []
            if missing:
                parts.append(f"missing {missing}")
            if unknown:
                parts.append(f"unexpected {unknown}" + _did_you_mean(unknown, self._records))
            raise ValueError("append(): " + "; ".join(parts))
        time = float(time)
        if not np.isfinite(time) or time <= self._last_time:
            raise ValueError(f"append(): time {time} must be finite and exceed the previous "
                             f"record's time {self._last_time}")
        if not isinstance(step, (int, np.integer)) or isinstance(step, bool):
            raise TypeError(f"append(): step must be an integer, not {type(step).__name__}")
        if self._last_step is not None and step < self._last_step:
            raise ValueError(f"append(): step {step} is before the previous step "
                             f"{self._last_step}")
        arrays = {}
        for name, var in self._records.items():
            shape = tuple(self.layout.size(d) for d in var.dims[1:])
            arrays[name] = _as_array(name, values[name], shape, np.dtype(var.dtype))
        i = self._n_records
        for name, value in arrays.items():
            self._ds[name][i] = value
        self._ds["step"][i] = step
        self._ds[schema.TIME][i] = time
        self._n_records = i + 1
        self._last_time, self._last_step = time, int(step)
        return i

    def log_event(self, kind: str, message: str, *, time: float, step: int) -> None:
        """Append one entry to the event log.

        Parameters
        ----------
        kind : str
            One of `schema.EVENT_KINDS`.
        message : str
            Free text.
        time : float
            Time since the tilt.
        step : int
            Integration step.
        """
        self._require_open()
        if kind not in schema.EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r}"
                             + _did_you_mean([kind], schema.EVENT_KINDS)
                             + f"; allowed: {list(schema.EVENT_KINDS)}")
        i = len(self._ds.dimensions[schema.EVENT])
        self._ds["event_time"][i] = float(time)
        self._ds["event_step"][i] = int(step)
        self._ds["event_kind"][i] = schema.EVENT_KINDS[kind]
        _write_message(self._ds["event_message"], i, str(message))

    def sync(self) -> None:
        """Flush everything written so far to disk (survives a crash of this process)."""
        self._require_open()
        self._ds.sync()

    def close(self, status: str) -> pathlib.Path:
        """Set ``run_status``, close the file and rename ``.part`` to the final name.

        Parameters
        ----------
        status : str
            ``"completed"``, ``"interrupted"`` or ``"failed: <reason>"``.

        Returns
        -------
        pathlib.Path
            The final path. Calling `close` again returns it and does nothing else.
        """
        if self._closed:
            return self._final_path
        if not schema.is_run_status(status) or status == schema.RUN_STATUS_RUNNING:
            raise ValueError(f"close(): status {status!r} must be 'completed', "
                             f"'interrupted' or 'failed: <reason>'")
        try:
            self._ds.setncattr("run_status", status)
        finally:
            # Close and rename even if the attribute write failed: records already on disk
            # are worth keeping under the final name.
            self._closed = True
            self._ds.close()
        os.replace(self._part_path, self._final_path)
        fsync_dir(self._final_path.parent)
        return self._final_path

    # --- state ------------------------------------------------------------------------

    @property
    def n_records(self) -> int:
        """Number of records written (synced or not)."""
        return self._n_records

    @property
    def n_events(self) -> int:
        """Number of entries in the event log (synced or not)."""
        self._require_open()
        return len(self._ds.dimensions[schema.EVENT])

    def set_attributes(self, **attrs) -> None:
        """Set or replace global attributes (``history`` is extended by one line)."""
        self._require_open()
        for key, value in attrs.items():
            if key == "history":
                value = cf.append_history(self._ds.getncattr("history")
                                          if "history" in self._ds.ncattrs() else None, value)
            else:
                value = cf.coerce_attr(key, value)
            self._ds.setncattr(key, value)

    @property
    def part_path(self) -> pathlib.Path:
        """Path of the file while it is being written (``NAME.nc.part``)."""
        return self._part_path

    @property
    def final_path(self) -> pathlib.Path:
        """Path the file gets when closed (``NAME.nc``)."""
        return self._final_path

    @property
    def closed(self) -> bool:
        """Whether `close` has run."""
        return self._closed

    def _require_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self._final_path}: the writer is closed")

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.close(schema.RUN_STATUS_COMPLETED)
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close(schema.RUN_STATUS_INTERRUPTED)
        else:
            reason = str(exc) or exc_type.__name__
            self.close(f"{schema.RUN_STATUS_FAILED_PREFIX}: {reason}")
        # Returning None re-raises the exception.

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{self._n_records} records"
        return f"RunWriter({str(self._part_path)!r}, {state})"


# --- resuming: a copy holding the first records and events --------------------------


def truncated_copy(source: str | os.PathLike, part_path: str | os.PathLike, *,
                   n_records: int, n_events: int) -> pathlib.Path:
    """Write the first `n_records` records and `n_events` events of the run file `source`
    to the ``.part`` file `part_path`, with the same definitions and attributes.

    netCDF cannot shrink an unlimited dimension, so a run resumed from a checkpoint taken
    before its last records continues from such a copy. It is written as ``part_path +
    ".tmp"``, fsynced and renamed over `part_path` (which may be `source` itself), so a crash
    at any moment leaves either the old file or the complete copy.

    Raises
    ------
    ValueError
        If `source` holds fewer records or events than asked for, or is not a run file.
    """
    source, part = pathlib.Path(source), pathlib.Path(part_path)
    if not part.name.endswith(PART_SUFFIX):
        raise ValueError(f"{part}: the copy must be an unfinished run ({PART_SUFFIX} file)")
    tmp = pathlib.Path(os.fspath(part) + ".tmp")
    try:
        _copy_prefix(source, tmp, n_records, n_events)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, part)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(part.parent)
    return part


def _copy_prefix(source: pathlib.Path, tmp: pathlib.Path, n_records: int, n_events: int) -> None:
    with netCDF4.Dataset(source, mode="r") as src:
        if "schema_name" not in src.ncattrs() or src.getncattr("schema_name") != schema.SCHEMA_NAME:
            raise ValueError(f"{source}: not a {schema.SCHEMA_NAME} file")
        have_records = len(src.dimensions[schema.TIME])
        have_events = len(src.dimensions[schema.EVENT])
        if n_records > have_records or n_events > have_events:
            raise ValueError(f"{source}: holds {have_records} records and {have_events} events, "
                             f"fewer than the {n_records} and {n_events} asked for")
        layout = _layout_of(src)
        attrs = {k: src.getncattr(k) for k in src.ncattrs()}
        # The copy is written in this version of the schema (a run begun by older
        # software and resumed by this one): fixed-length event messages, a scene_key.
        attrs["schema_version"] = schema.SCHEMA_VERSION
        if "scene_key" not in attrs and isinstance(attrs.get("scene_json"), str):
            attrs["scene_key"] = identity.scene_key(attrs["scene_json"])
        dst = netCDF4.Dataset(tmp, mode="w", format="NETCDF4")
        try:
            _define(dst, layout, attrs)
            # raw values both ways: masking would turn every NaN into the fill NaN, whose
            # bits may differ from the NaN computed (the copy must be bit for bit)
            src.set_auto_mask(False)
            dst.set_auto_mask(False)
            for var in layout.variables:
                dims = var.dims
                if dims and dims[0] == schema.TIME:
                    rows = n_records
                elif dims and dims[0] == schema.EVENT:
                    rows = n_events
                else:
                    rows = None
                if rows is None:
                    if all(layout.size(d) for d in dims):  # not the empty unlimited base
                        dst[var.name][:] = src[var.name][:]
                elif var.dtype == "str":
                    for i in range(rows):
                        _write_message(dst[var.name], i, str(src[var.name][i]))
                elif rows:
                    dst[var.name][:rows] = src[var.name][:rows]
            dst.sync()
        finally:
            dst.close()


def _layout_of(ds: netCDF4.Dataset) -> RunLayout:
    return RunLayout(
        n_grain=len(ds.dimensions[schema.GRAIN]),
        n_layer=len(ds.dimensions[schema.LAYER]),
        n_base=len(ds.dimensions[schema.BASE]),
        rotation=bool(ds.getncattr("rotation")),
        grain_fields=tuple(f for f in schema.GRAIN_FIELDS if f in ds.variables),
        chunk_records=ds["vx_layer"].chunking()[0],
        stress="stress_yy_layer" in ds.variables,
    )


# --- one writer per output -------------------------------------------------------------


class OutputLockedError(RuntimeError):
    """Another process is writing (or resuming) the same output."""


class OutputLock:
    """An exclusive advisory lock on one output name, held for the whole of a run.

    A lock file ``NAME.nc.lock`` (holding the owner's pid) is locked with ``flock``; the
    operating system releases it when its process ends, even by SIGKILL, so a stale lock
    file never blocks a later run. Use as a context manager or `acquire` / `release`.
    On systems without ``fcntl`` (Windows) the lock is a no-op.
    """

    def __init__(self, final_path: str | os.PathLike):
        self.path = pathlib.Path(os.fspath(final_path) + LOCK_SUFFIX)
        self._fd: int | None = None

    def acquire(self) -> OutputLock:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return self
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                owner = _read_pid(fd)
                os.close(fd)
                who = f" (pid {owner})" if owner else ""
                raise OutputLockedError(
                    f"{self.path.name[: -len(LOCK_SUFFIX)]} is being written by another "
                    f"process{who}; refusing to write it too (lock file {self.path})") from None
            # The holder before us may have removed the file after we opened it: then our
            # lock is on a dead inode, and we try again on the new file.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # while still holding it (see acquire)
        finally:
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode().strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


# --- helpers --------------------------------------------------------------------------


def _did_you_mean(names, allowed) -> str:
    hints = [f"{n!r} -> {m[0]!r}" for n in names
             if (m := difflib.get_close_matches(n, list(allowed), n=1))]
    return f" (did you mean {', '.join(hints)}?)" if hints else ""


def _write_message(var: netCDF4.Variable, i: int, message: str) -> None:
    """Store one event message: fixed-length UTF-8 text (1.1), or a variable-length string
    in a file begun by older software (1.0) and reopened to resume it."""
    if var.dtype is str:
        var[i] = message
    else:
        var[i] = np.array([schema.fit_event_message(message)],
                          dtype=f"U{schema.EVENT_MESSAGE_BYTES}")


def _as_array(name: str, value, shape: tuple, dtype) -> np.ndarray:
    """`value` as an array of `shape` and `dtype`; refuses floats for integer variables."""
    arr = np.asarray(value)
    if arr.shape != shape:
        raise ValueError(f"{name}: shape {arr.shape}, expected {shape}")
    dtype = np.dtype(dtype)
    if dtype.kind in "iu" and arr.dtype.kind not in "iub":
        raise TypeError(f"{name}: integer variable given {arr.dtype} values")
    if arr.dtype.kind not in "iubf":
        raise TypeError(f"{name}: numeric values expected, got {arr.dtype}")
    return arr.astype(dtype, copy=False)


def _global_attributes(attrs: dict, layout: RunLayout) -> dict:
    """Merge caller attributes with the writer's, checking every name; ValueError lists all."""
    attrs = dict(attrs)
    problems = []
    owned = sorted(set(attrs) & set(schema.WRITER_ATTRS))
    if owned:
        problems.append(f"set by the writer, do not pass: {owned}")
    if "rotation" in attrs and bool(attrs["rotation"]) != layout.rotation:
        problems.append(f"rotation = {attrs['rotation']!r} contradicts layout.rotation = "
                        f"{layout.rotation}")
    attrs.setdefault("rotation", layout.rotation)
    if "scene_key" not in attrs and isinstance(attrs.get("scene_json"), str):
        try:
            attrs["scene_key"] = identity.scene_key(attrs["scene_json"])
        except ValueError:
            problems.append("scene_json is not valid JSON")
    defaults = cf.global_defaults()
    allowed = (set(schema.REQUIRED_ATTRS) | set(schema.OPTIONAL_ATTRS) | set(PROVENANCE_ATTRS)
               | set(defaults))
    unknown = sorted(k for k in attrs
                     if k not in allowed and not k.startswith(schema.PARAM_PREFIX))
    if unknown:
        problems.append(f"unknown attributes {unknown}" + _did_you_mean(unknown, allowed)
                        + f"; scene parameters go in {schema.PARAM_PREFIX}<section>_<key>")
    provided = set(attrs) | set(defaults) | set(schema.WRITER_ATTRS) | {"history"}
    missing = [k for k in schema.REQUIRED_ATTRS if k not in provided]
    if missing:
        problems.append(f"missing required attributes {missing}")
    out = dict(defaults)
    for key, value in attrs.items():
        if key in owned or key == "history":
            continue
        try:
            out[key] = cf.coerce_attr(key, value)
        except (TypeError, ValueError) as err:
            problems.append(str(err))
    if problems:
        raise ValueError("RunWriter.create(): " + "; ".join(problems))
    now = cf.utc_now()
    line = cf.history_line(str(attrs.get("command_line", "")), when=now)
    out.update(
        Conventions=schema.CONVENTIONS,
        schema_name=schema.SCHEMA_NAME,
        schema_version=schema.SCHEMA_VERSION,
        run_status=schema.RUN_STATUS_RUNNING,
        date_created=now,
        history=cf.append_history(attrs.get("history"), line),
    )
    return out


def _define(ds: netCDF4.Dataset, layout: RunLayout, global_attrs: dict) -> None:
    """Define every dimension, variable and attribute before any data (growing
    the header after data exist rewrites netCDF-3 files and fragments HDF5 ones)."""
    for dim in (schema.TIME, schema.GRAIN, schema.LAYER, schema.NV, schema.BASE, schema.EVENT):
        ds.createDimension(dim, layout.size(dim))
    ds.createDimension(schema.EVENT_CHARS, schema.EVENT_MESSAGE_BYTES)
    for var in layout.variables:
        if var.dtype == "str":
            # Fixed-length UTF-8 text (schema 1.1; see datasets.schema): readers decode it
            # to strings by the _Encoding attribute.
            v = ds.createVariable(var.name, "S1", (*var.dims, schema.EVENT_CHARS), zlib=False,
                                  chunksizes=(_EVENT_CHUNK, schema.EVENT_MESSAGE_BYTES))
            v.setncatts({**cf.variable_attributes(var), "_Encoding": "utf-8"})
            continue
        dtype = np.dtype(var.dtype)
        kwargs: dict = {}
        if var.dims and var.dims[0] == schema.TIME:
            per_record = [layout.size(d) for d in var.dims[1:]]
            rows = layout.chunk_records if per_record else _SERIES_CHUNK
            kwargs["chunksizes"] = (rows, *per_record)
        elif var.dims and var.dims[0] == schema.EVENT:
            kwargs["chunksizes"] = (_EVENT_CHUNK,)
        if var.role == schema.COORD:
            # CF: coordinates may not have missing values, so no _FillValue on them.
            kwargs["fill_value"] = False
        elif dtype.kind == "f":
            # Unwritten entries (e.g. a profile that has no sample yet) read back as NaN.
            kwargs["fill_value"] = np.nan
        v = ds.createVariable(var.name, dtype, var.dims, zlib=False, **kwargs)
        v.setncatts(cf.variable_attributes(var))
    ds.setncatts(global_attrs)
