"""Settings for the whole suite."""

from __future__ import annotations

import os
import tempfile


def pytest_configure(config):
    # The readers remember what each run file holds in a run index (datasets.runindex);
    # the tests keep theirs in a folder of their own, not in the user's cache.
    os.environ.setdefault("CHUTE_RUN_INDEX", tempfile.mkdtemp(prefix="chute-run-index-"))
