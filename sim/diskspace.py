"""Room on the disk: the estimate before a run, the check before every write, and what a
failed write says.

A write that fails for want of space can leave the whole HDF5 file unreadable (HDF5
records an end of file beyond the data), so a run stops *before* a write that would not
fit, while its dataset and checkpoint are still sound (`check_room`). When a write fails
anyway (another program filled the disk), `failure_message` says whether the disk or the
file size limit was the cause.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

from sim.config import Scene
from sim.runfiles import RunFiles


class OutputError(OSError):
    """Writing the dataset or the checkpoint failed (full disk, file size limit, I/O
    error). ``records_synced`` were safely on disk before it; ``checkpoint_records`` is the
    record count of the last checkpoint (None if none was written)."""

    def __init__(self, message: str, *, records_synced: int, checkpoint_records: int | None):
        super().__init__(message)
        self.records_synced = records_synced
        self.checkpoint_records = checkpoint_records

    def __str__(self) -> str:
        return self.args[0]


def estimated_output_bytes(scene: Scene) -> int:
    """Rough size of the dataset plus two checkpoints (for the free-space check)."""
    g, pr, o = scene.grains, scene.protocol, scene.output
    n = len(g.explicit) if g.explicit else g.n_small + g.n_large
    n_base = scene.chute.n_base
    n_layers = max(int(math.ceil(scene.chute.height / o.layer_width)), 1)
    n_records = pr.steps // o.interval + 1 + (1 if pr.steps % o.interval else 0)
    n_profiles = (5 if scene.rotating else 4) + (7 if o.stress else 0)
    per_record = 8 * (n * len(scene.grain_fields) + n_layers * n_profiles + 19)
    checkpoint = 8 * (40 * (n + n_base) + 5 * n_layers) + 64 * 1024
    return int(1.05 * n_records * per_record + 2 * checkpoint + 256 * 1024)


def free_bytes(folder: Path) -> int | None:
    try:
        return shutil.disk_usage(folder if str(folder) else Path(".")).free
    except OSError:
        return None


def file_size_limit() -> int | None:
    """The soft file size limit (ulimit -f) in bytes, None if unlimited."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return None if soft == resource.RLIM_INFINITY else int(soft)


def largest_output(files: RunFiles) -> int:
    sizes = []
    for p in files.written:
        try:
            sizes.append(p.stat().st_size)
        except OSError:
            pass
    return max(sizes, default=0)


def check_room(files: RunFiles, layout, checkpoint_size: int, what: str, *,
               records_synced: int, checkpoint_records: int | None) -> None:
    """Raise OutputError before `what` if the next records and checkpoint would not fit on
    the disk or under the file size limit."""
    n_profiles = (5 if layout.rotation else 4) + (7 if layout.stress else 0)
    # a new chunk of every per-record variable, the 1-D series' chunks, metadata
    chunk = 8 * layout.chunk_records * (layout.n_grain * len(layout.grain_fields)
                                        + layout.n_layer * n_profiles)
    growth = chunk + 8 * 1024 * 16 + 256 * 1024
    parent = files.out.parent
    free = free_bytes(parent)
    need = growth + 2 * checkpoint_size + 1024 * 1024
    if free is not None and free < need:
        raise OutputError(
            f"stopped before {what}: only {free} bytes are free on {parent or '.'} and the "
            f"next records and checkpoint need about {need} (a write that fails for want of "
            f"space can leave the dataset unreadable)",
            records_synced=records_synced, checkpoint_records=checkpoint_records)
    limit = file_size_limit()
    if limit is not None:
        size = largest_output(files)
        if max(size + growth, int(1.2 * checkpoint_size)) > limit:
            raise OutputError(
                f"stopped before {what}: {files.part.name} would outgrow the file size "
                f"limit (ulimit -f) of {limit} bytes",
                records_synced=records_synced, checkpoint_records=checkpoint_records)


def failure_message(files: RunFiles, what: str, exc: BaseException) -> str:
    """``writing <what> failed: <why>``, naming a full disk or the file size limit."""
    text = str(exc) or type(exc).__name__
    free = free_bytes(files.out.parent)
    errno_ = getattr(exc, "errno", None)
    limit = file_size_limit()
    if errno_ in (28, 122) or (free is not None and free < 1024 * 1024):  # ENOSPC, EDQUOT
        text += f" (the disk is full: {free or 0} bytes free)"
    elif errno_ == 27 or (limit is not None and largest_output(files) >= 0.9 * limit):
        text += f" (the file size limit, ulimit -f, of {limit} bytes is reached)"
    return f"writing {what} failed: {text}"
