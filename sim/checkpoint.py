"""Checkpoint files: the complete state of a run, beside its dataset, written atomically.

A checkpoint is ``NAME.nc.ckpt``: an uncompressed ``.npz`` holding every array of the
engine (`sim.engine.Engine.checkpoint_state`) and of the simulation, plus one JSON entry
``__meta__`` with the scalars (step, the random generator's state, counters), the scene,
and the number of records and events the dataset held when it was taken. It is written
as ``NAME.nc.ckpt.tmp``, fsynced and renamed over the old one (DATA.md: a SIGKILL at any
moment leaves the old or the new checkpoint, never a mixture), right after the dataset
was synced, so the two always agree: records written after it are dropped and written
again, bit for bit the same, when the run is resumed (`sim.simulation.Simulation.resume`).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.fileio import fsync_dir

CHECKPOINT_SUFFIX = ".ckpt"
# Intervals (records, or settling intervals) between checkpoints. A checkpoint of the base
# scene is about 1 MB and takes a few ms; resuming repeats at most this many intervals.
DEFAULT_CHECKPOINT_EVERY = 10
FORMAT_NAME = "chute-checkpoint"
FORMAT_VERSION = 1
_META = "__meta__"

# Phases of the protocol a checkpoint can be taken in (sim.simulation).
PHASE_INIT = "init"        # before the dataset exists: resuming starts again
PHASE_START = "start"      # after the dataset's static part and run_start (not stored)
PHASE_SETTLE = "settle"    # after a settle interval
PHASE_MEASURE = "measure"  # after a record


class CheckpointError(Exception):
    """A checkpoint that cannot be used; the message names the file and the reason."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path, self.reason = os.fspath(path), reason
        super().__init__(f"{self.path}: {reason}")


@dataclass
class Checkpoint:
    arrays: dict[str, np.ndarray]
    meta: dict

    @property
    def n_records(self) -> int:
        return int(self.meta["n_records"])

    @property
    def n_events(self) -> int:
        return int(self.meta["n_events"])

    @property
    def phase(self) -> str:
        return str(self.meta["phase"])


def checkpoint_path(out: str | os.PathLike) -> Path:
    """Checkpoint of the run whose final dataset is `out`: ``out + ".ckpt"``."""
    return Path(os.fspath(out) + CHECKPOINT_SUFFIX)


def _tmp_path(path: Path) -> Path:
    return Path(os.fspath(path) + ".tmp")


def write_checkpoint(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> int:
    """Write a checkpoint atomically (tmp file, fsync, rename, fsync of the folder).

    Returns the size in bytes. Any failure (a full disk) leaves the previous checkpoint
    in place and removes the partial temporary file.
    """
    path = Path(path)
    tmp = _tmp_path(path)
    meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **meta}
    if _META in arrays:
        raise ValueError(f"array name {_META!r} is reserved")
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **{_META: np.array(json.dumps(meta))}, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
            size = fh.tell()
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)
    return size


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint; CheckpointError (naming the file and why) if it is unusable."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            if _META not in npz.files:
                raise CheckpointError(path, "not a chute checkpoint (no metadata entry)")
            meta = json.loads(str(npz[_META]))
            arrays = {k: npz[k] for k in npz.files if k != _META}
    except CheckpointError:
        raise
    except FileNotFoundError:
        raise CheckpointError(path, "no such file") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise CheckpointError(path, f"unreadable (truncated or corrupt?): {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise CheckpointError(path, "not a chute checkpoint")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(path, f"checkpoint format {meta.get('format_version')!r}; this "
                                    f"version reads format {FORMAT_VERSION}")
    for key in ("phase", "n_records", "n_events", "scene_json", "run_id", "engine"):
        if key not in meta:
            raise CheckpointError(path, f"checkpoint metadata lacks {key!r}")
    return Checkpoint(arrays, meta)


def remove_checkpoint(path: str | os.PathLike) -> None:
    """Remove a checkpoint and any temporary file of it."""
    path = Path(path)
    for p in (path, _tmp_path(path)):
        try:
            p.unlink(missing_ok=True)
        except OSError:
            pass


# --- reading what a run file says about itself, without risking the caller -----------


@dataclass
class RunFileInfo:
    path: Path
    attrs: dict
    n_records: int
    n_events: int
    event_kinds: list[int]
    records_ok: bool  # time finite and strictly increasing

    @property
    def status(self) -> str:
        return str(self.attrs.get("run_status", ""))

    @classmethod
    def from_probe(cls, path, result: dict) -> RunFileInfo:
        return cls(Path(path), result["attrs"], int(result["n_records"]),
                   int(result["n_events"]), list(result["event_kinds"]),
                   bool(result["records_ok"]))


# Kinds of RunFileProblem (sim.runfile_probe).
UNREADABLE, LOCKED, FOREIGN = "unreadable", "locked", "foreign"


class RunFileProblem(Exception):
    """A run file that cannot serve to resume or rerun; names the file and the reason.
    ``kind``: "unreadable" (missing, empty, truncated, corrupt: it cannot be opened),
    "locked" (another process writes it) or "foreign" (not a run file, another schema)."""

    def __init__(self, path: str | os.PathLike, reason: str, kind: str = UNREADABLE):
        self.path, self.reason, self.kind = os.fspath(path), reason, kind
        super().__init__(f"{self.path}: {reason}")


def run_file_info(path: str | os.PathLike, *, timeout: float = 60) -> RunFileInfo:
    """Global attributes, record and event counts of a run file, read in a child process
    (`sim.runfile_probe`): a corrupt file that hangs or crashes the HDF5 library cannot
    take the caller down. RunFileProblem (with its ``kind``) names the file and why."""
    from sim.runfile_probe import ProbeError, probe

    try:
        return RunFileInfo.from_probe(path, probe(path, timeout=timeout))
    except ProbeError as exc:
        raise RunFileProblem(exc.path, exc.reason, exc.kind) from None
