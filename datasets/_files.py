"""Opening a file as an xarray Dataset, with a clear reason when that is impossible.

Shared by the validator and the reader; not public API.
"""

from __future__ import annotations

import os
import pathlib

import xarray as xr

from datasets.errors import RunFileError
from datasets.fileio import locked_for_writing, unusable_reason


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
        if locked_for_writing(path):
            reason = ("is locked by a process writing it (a run in progress?); wait for it, "
                      "or read the records synced so far with the environment variable "
                      "HDF5_USE_FILE_LOCKING=FALSE")
        else:
            reason = f"cannot be read (truncated or corrupt file?): {text}"
        raise RunFileError(path, reason) from err

