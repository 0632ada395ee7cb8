"""Fixtures of the datasets tests; the helpers live in runfile_factory.py."""

from __future__ import annotations

import pathlib

import pytest
from runfile_factory import write_run


@pytest.fixture
def run_file(tmp_path) -> pathlib.Path:
    """A valid, closed, rotating run file with every grain field."""
    return write_run(tmp_path / "run.nc")[0]
