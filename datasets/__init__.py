"""The run-dataset contract between `sim` (writer side) and `analysis` (reader side).

Not Hugging Face's `datasets`: this package sets ``__chute_contract__`` so that `sim` and
`analysis` can refuse to run against the wrong package of the same name.

Public API: `RunLayout` and `RunWriter` (write one run file), `open_run` and `open_runs`
(read one or many, lazily), `problems`, `check` and `safe_problems` (validate), and the
exceptions `RunFileError` and `SchemaError`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__chute_contract__ = True

from datasets.schema import SCHEMA_VERSION

# Imported on first use (PEP 562): `import datasets.schema` from the simulator must not
# pull in xarray and dask, and `python -m datasets.validate` must not find its own module
# already imported by the package (runpy warns about that).
_LAZY = {
    "RunLayout": "datasets.writer",
    "RunWriter": "datasets.writer",
    "open_run": "datasets.reader",
    "open_runs": "datasets.reader",
    "problems": "datasets.validate",
    "check": "datasets.validate",
    "safe_problems": "datasets.validate",
    "RunFileError": "datasets.errors",
    "SchemaError": "datasets.errors",
    "SkippedFilesWarning": "datasets.errors",
    "DuplicateRunsWarning": "datasets.errors",
}

__all__ = [
    "SCHEMA_VERSION",
    "DuplicateRunsWarning",
    "RunFileError",
    "RunLayout",
    "RunWriter",
    "SchemaError",
    "SkippedFilesWarning",
    "check",
    "open_run",
    "open_runs",
    "problems",
    "safe_problems",
]

if TYPE_CHECKING:  # static analysers see the real names
    from datasets.errors import (DuplicateRunsWarning, RunFileError, SchemaError,
                                 SkippedFilesWarning)
    from datasets.reader import open_run, open_runs
    from datasets.validate import check, problems, safe_problems
    from datasets.writer import RunLayout, RunWriter


def __getattr__(name: str):
    try:
        module = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'datasets' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
