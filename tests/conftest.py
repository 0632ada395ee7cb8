"""Settings for the whole suite."""

from __future__ import annotations

import os
import shutil
import tempfile

_OWN_INDEX: list[str] = []  # the run-index folder this process made (removed at the end)


def pytest_configure(config):
    # The readers remember what each run file holds in a run index (datasets.runindex);
    # the tests keep theirs in a folder of their own, not in the user's cache. Test
    # workers inherit the folder of the process that started them.
    if "CHUTE_RUN_INDEX" not in os.environ:
        os.environ["CHUTE_RUN_INDEX"] = tempfile.mkdtemp(prefix="chute-run-index-")
        _OWN_INDEX.append(os.environ["CHUTE_RUN_INDEX"])


def pytest_unconfigure(config):
    for folder in _OWN_INDEX:
        shutil.rmtree(folder, ignore_errors=True)
