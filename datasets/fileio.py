"""File-level facts and durability helpers, with no netCDF or xarray import.

Shared by the writer and the reader here and by the simulator's checkpoints and its
child-process file probe, which must stay light.
"""

from __future__ import annotations

import os
from pathlib import Path

# File signatures (magic numbers) of the formats netCDF4-python reads.
NETCDF3_MAGIC = (b"CDF\x01", b"CDF\x02", b"CDF\x05")
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
# HDF5 allows a user block before the superblock; the superblock then starts at 512,
# 1024, 2048, ... bytes (HDF5 file format specification, "Format Signature").
HDF5_OFFSETS = (0, 512, 1024, 2048, 4096, 8192)


def unusable_reason(path: Path) -> str | None:
    """Why `path` cannot be a netCDF file (missing, empty, wrong signature), else None.

    Cheap checks done before the HDF5 library sees the file, so the common cases get a
    precise message instead of ``NetCDF: Unknown file format``.
    """
    path = Path(path)
    if not path.exists():
        return "no such file"
    if not path.is_file():
        return "not a regular file"
    size = path.stat().st_size
    if size == 0:
        return "empty file (0 bytes): the writer never wrote its header"
    with open(path, "rb") as fh:
        head = fh.read(8)
        if head[:4] in NETCDF3_MAGIC or head == HDF5_MAGIC:
            return None
        for offset in HDF5_OFFSETS[1:]:
            if offset + 8 > size:
                break
            fh.seek(offset)
            if fh.read(8) == HDF5_MAGIC:
                return None
    return f"not a netCDF file (it starts with {head!r})"


def fsync_dir(directory: Path) -> None:
    """Make a rename in `directory` durable; a no-op where a platform cannot (Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def locked_for_writing(path: Path) -> bool:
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
