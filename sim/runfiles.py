"""The files of one run, named in one place.

A run whose dataset is ``OUT`` (``runs/b20.nc``) owns:

==========================  ===========================================================
``OUT``                     the dataset once the run has ended (completed, interrupted,
                            failed)
``OUT.part``                the dataset while the run writes it (`datasets.writer`)
``OUT.ckpt``                the run's latest complete state (`sim.checkpoint`): while it
                            runs, the checkpoint to resume from; once completed, its final
                            state, kept for ``--extend`` and ``--initial-state``
``OUT.lock``                held (flock) by the process writing the run
``OUT.part.tmp``,           a copy or a checkpoint being written (tmp file, fsync,
``OUT.ckpt.tmp``            rename); never left behind by a finished process
``OUT.part.new``            the dataset header before its first sync (`datasets.writer`)
``OUT.part.unreadable``     a ``.part`` that HDF5 could no longer open, set aside by
                            ``--resume`` (kept, not deleted)
``OUT.stale``               a final file of another scene, set aside by a sweep
==========================  ===========================================================

Suffixes the dataset writer owns (``.part``, ``.lock``) come from `datasets.writer`; the
rest are defined here. Nothing else in the simulator builds these names by hand.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from datasets.writer import LOCK_SUFFIX, PART_SUFFIX

CHECKPOINT_SUFFIX = ".ckpt"
TMP_SUFFIX = ".tmp"
UNREADABLE_SUFFIX = ".unreadable"
STALE_SUFFIX = ".stale"
_HEADER_SCRATCH_SUFFIX = ".new"  # datasets.writer.RunWriter.create's scratch name


def with_suffix(path: str | os.PathLike, suffix: str) -> Path:
    """``path`` with ``suffix`` appended (not replacing its own)."""
    return Path(os.fspath(path) + suffix)


def tmp_of(path: str | os.PathLike) -> Path:
    """The temporary name a file is written under before it is renamed to ``path``."""
    return with_suffix(path, TMP_SUFFIX)


def final_name(path: str | os.PathLike) -> Path:
    """The dataset name a user may give for a run: ``OUT`` or ``OUT.part`` -> ``OUT``."""
    return Path(os.fspath(path).removesuffix(PART_SUFFIX))


@dataclass(frozen=True)
class RunFiles:
    """Every file of the run whose final dataset is ``out``."""

    out: Path

    def __init__(self, out: str | os.PathLike):
        object.__setattr__(self, "out", final_name(out))

    @property
    def part(self) -> Path:
        return with_suffix(self.out, PART_SUFFIX)

    @property
    def checkpoint(self) -> Path:
        return with_suffix(self.out, CHECKPOINT_SUFFIX)

    @property
    def lock(self) -> Path:
        return with_suffix(self.out, LOCK_SUFFIX)

    @property
    def part_tmp(self) -> Path:
        return tmp_of(self.part)

    @property
    def checkpoint_tmp(self) -> Path:
        return tmp_of(self.checkpoint)

    @property
    def unreadable_part(self) -> Path:
        return with_suffix(self.part, UNREADABLE_SUFFIX)

    @property
    def stale(self) -> Path:
        return with_suffix(self.out, STALE_SUFFIX)

    @property
    def written(self) -> tuple[Path, ...]:
        """The files that grow while the run writes (for the file size limit)."""
        return (self.part, self.checkpoint, self.checkpoint_tmp, self.part_tmp)

    @property
    def transient(self) -> tuple[Path, ...]:
        """Files that exist only while a process works on the run."""
        return (self.part, self.part_tmp, self.checkpoint_tmp, self.lock,
                with_suffix(self.part, _HEADER_SCRATCH_SUFFIX))

    def dataset(self) -> Path | None:
        """The dataset as it is now: the ``.part`` if there is one (it is newer), else the
        final file, else None."""
        if self.part.exists():
            return self.part
        if self.out.exists():
            return self.out
        return None

    def any_exist(self) -> bool:
        """Whether the run has left anything to continue (a dataset or a checkpoint)."""
        return self.dataset() is not None or self.checkpoint.exists()
