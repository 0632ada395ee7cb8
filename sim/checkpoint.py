"""Checkpoint files: the complete state of a run, beside its dataset, written atomically.

A checkpoint is ``NAME.nc.ckpt`` (`sim.runfiles`): an uncompressed ``.npz`` holding every
array of the engine (`sim.engine.Engine.checkpoint_state`) and of the simulation, plus one
JSON entry ``__meta__`` with the scalars (step, the random generator's state, counters),
the scene, the software and machine that wrote it, and the number of records and events
the dataset held when it was taken. It is written as ``NAME.nc.ckpt.tmp``, fsynced and
renamed over the old one (a rename is atomic: a SIGKILL at any moment leaves the old or
the new checkpoint, never a mixture), right after the dataset was synced, so the two always agree:
records written after it are dropped and written again, bit for bit the same, when the run
is resumed (`sim.resume`). A completed run keeps its last checkpoint, taken after its last
record: its final state, from which ``--extend`` continues it bit for bit.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.fileio import fsync_dir
from datasets.schema import current_scene
from sim import faults
from sim.runfiles import tmp_of
# Intervals (records, or settling intervals) between checkpoints. A checkpoint of the base
# scene is about 1 MB and takes a few ms; resuming repeats at most this many intervals.
DEFAULT_CHECKPOINT_EVERY = 10
FORMAT_NAME = "chute-checkpoint"
FORMAT_VERSION = 1
_META = "__meta__"
# Array name prefixes: the engine's arrays and the simulation's own (sim.simulation).
ENGINE_PREFIX, SIM_PREFIX = "engine:", "sim:"

# Phases of the protocol a checkpoint can be taken in (sim.simulation).
PHASE_INIT = "init"        # before the dataset exists: resuming starts again
PHASE_START = "start"      # after the dataset's static part and run_start (not stored)
PHASE_SETTLE = "settle"    # after a settle interval
PHASE_MEASURE = "measure"  # after a record (the last one: a completed run's final state)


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

    @property
    def step(self) -> int:
        return int(self.meta.get("step", 0))

    @property
    def scene_data(self) -> dict:
        return current_scene(json.loads(self.meta["scene_json"]))

    @property
    def saved_by(self) -> dict:
        """The software and machine that wrote it (`sim.provenance.continuation_record`)."""
        return dict(self.meta.get("provenance", {}))

    def engine_state(self) -> tuple[dict[str, np.ndarray], dict]:
        """The engine's part, as `sim.engine.Engine.restore_state` takes it."""
        return ({k[len(ENGINE_PREFIX):]: v for k, v in self.arrays.items()
                 if k.startswith(ENGINE_PREFIX)}, self.meta["engine"])


def write_checkpoint(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> int:
    """Write a checkpoint atomically (tmp file, fsync, rename, fsync of the folder).

    Returns the size in bytes. Any failure (a full disk) leaves the previous checkpoint
    in place and removes the partial temporary file.
    """
    path = Path(path)
    tmp = tmp_of(path)
    meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **meta}
    if _META in arrays:
        raise ValueError(f"array name {_META!r} is reserved")
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **{_META: np.array(json.dumps(meta))}, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
            size = fh.tell()
        faults.reached("checkpoint-tmp")
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)
    faults.reached("checkpoint-written")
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
    for p in (path, tmp_of(path)):
        try:
            p.unlink(missing_ok=True)
        except OSError:
            pass
