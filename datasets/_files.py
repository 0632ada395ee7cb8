"""Opening a file as an xarray Dataset, with a clear reason when that is impossible.

Shared by the validator and the reader; not public API.
"""

from __future__ import annotations

import os
import pathlib

import xarray as xr

from datasets.errors import RunFileError

# File signatures (magic numbers) of the formats netCDF4-python reads.
_NETCDF3_MAGIC = (b"CDF\x01", b"CDF\x02", b"CDF\x05")
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
# HDF5 allows a user block before the superblock; the superblock then starts at 512,
# 1024, 2048, ... bytes (HDF5 file format specification, "Format Signature").
_HDF5_OFFSETS = (0, 512, 1024, 2048, 4096, 8192)


def unusable_reason(path: pathlib.Path) -> str | None:
    """Why `path` cannot be a netCDF file (missing, empty, wrong signature), else None.

    Cheap checks done before the HDF5 library sees the file, so the common cases get a
    precise message instead of ``NetCDF: Unknown file format``.
    """
    if not path.exists():
        return "no such file"
    if not path.is_file():
        return "not a regular file"
    size = path.stat().st_size
    if size == 0:
        return "empty file (0 bytes): the writer never wrote its header"
    with open(path, "rb") as fh:
        head = fh.read(8)
        if head[:4] in _NETCDF3_MAGIC or head == _HDF5_MAGIC:
            return None
        for offset in _HDF5_OFFSETS[1:]:
            if offset + 8 > size:
                break
            fh.seek(offset)
            if fh.read(8) == _HDF5_MAGIC:
                return None
    return f"not a netCDF file (it starts with {head!r})"


def open_dataset(path: str | os.PathLike, *, chunks=None) -> xr.Dataset:
    """Open `path` with xarray's netCDF4 engine; any failure becomes `RunFileError`.

    Parameters
    ----------
    path : str or os.PathLike
        Any file name; ``.part`` files are fine (the engine is named, not guessed from the
        suffix).
    chunks : optional
        Passed to `xarray.open_dataset`; None reads eagerly on access (numpy).
    """
    path = pathlib.Path(path)
    reason = unusable_reason(path)
    if reason:
        raise RunFileError(path, reason)
    try:
        # Run files carry no CF time units; not decoding also keeps foreign files with odd
        # time units from failing here instead of in the schema check.
        return xr.open_dataset(path, engine="netcdf4", chunks=chunks, decode_times=False,
                               decode_timedelta=False)
    except Exception as err:  # netCDF4/HDF5 raise OSError, RuntimeError, ValueError, ...
        text = str(err) or type(err).__name__
        if _locked_for_writing(path):
            reason = ("is locked by a process writing it (a run in progress?); wait for it, "
                      "or read the records synced so far with the environment variable "
                      "HDF5_USE_FILE_LOCKING=FALSE")
        else:
            reason = f"cannot be read (truncated or corrupt file?): {text}"
        raise RunFileError(path, reason) from err


def _locked_for_writing(path: pathlib.Path) -> bool:
    """Whether another process holds HDF5's exclusive lock on `path`.

    HDF5 takes an flock() on every file it opens, exclusive for writers, and netCDF4 then
    reports only "NetCDF: HDF error"; probing with a shared lock tells the cases apart.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)
