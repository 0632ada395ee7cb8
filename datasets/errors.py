"""Exceptions and warnings of the run-dataset package."""

from __future__ import annotations

import os


class RunFileError(Exception):
    """A file cannot be used as a run file.

    Parameters
    ----------
    path : str or os.PathLike
        The offending file.
    reason : str
        One sentence saying what is wrong (and, where known, what to do).
    """

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = os.fspath(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):
        # Keep the two-argument signature picklable (dask workers, multiprocessing).
        return (type(self), (self.path, self.reason))


class SchemaError(RunFileError):
    """A run file (or dataset) breaks the schema; ``problems`` lists every breach.

    Parameters
    ----------
    path : str or os.PathLike
        The file, or a placeholder such as ``"<dataset>"`` for an in-memory dataset.
    problems : list of str
        Every problem found, one sentence each.
    """

    def __init__(self, path: str | os.PathLike, problems: list[str]):
        self.problems = list(problems)
        n = len(self.problems)
        head = f"{n} schema problem{'s' if n != 1 else ''}"
        super().__init__(path, "\n".join([head, *(f"  - {p}" for p in self.problems)]))

    def __reduce__(self):
        return (type(self), (self.path, self.problems))


class SkippedFilesWarning(UserWarning):
    """`open_runs(..., skip_bad=True)` left out files that could not be used."""


class DuplicateRunsWarning(UserWarning):
    """`open_runs` counted several files once: they hold the same trajectory (same scene
    and seed, or the same parent state), e.g. a rerun or a copy."""
