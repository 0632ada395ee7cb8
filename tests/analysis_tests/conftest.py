"""Fixtures of the analysis tests: synthetic run files with planted answers, written through
`datasets.writer.RunWriter` (via `analysis.synthetic`) once per session."""

from __future__ import annotations

import dataclasses
import pathlib

import matplotlib
import pytest
from analysis_plants import BETA_PLANTS, N_SEEDS, SMALL, beta_run

from analysis import synthetic as syn

matplotlib.use("Agg")


@pytest.fixture(scope="session")
def beta_runs(tmp_path_factory) -> list[pathlib.Path]:
    """8 noisy runs: beta 20 and 26, 4 seeds each (files sorted by beta, then seed)."""
    d = tmp_path_factory.mktemp("beta")
    runs = [beta_run(b, s, noise=0.02) for b in BETA_PLANTS for s in range(N_SEEDS)]
    return syn.write_runs(d, runs)


@pytest.fixture(scope="session")
def exact_run(tmp_path_factory) -> tuple[pathlib.Path, syn.SyntheticRun]:
    """One noise-free run (beta 26), with its planted parameters."""
    run = beta_run(26.0, 0)
    return run.write(tmp_path_factory.mktemp("exact") / "exact.nc"), run


@pytest.fixture(scope="session")
def climb_runs(tmp_path_factory) -> tuple[list[pathlib.Path], dict[float, float]]:
    """Single-large-grain runs, D = 2, 3, 4, three seeds each, steady planted climb rates."""
    rates = {2.0: 0.02, 3.0: 0.05, 4.0: 0.08}
    runs = [syn.SyntheticRun(d_large=d, n_large=1, rise_rate=r, seed=s, noise=0.05, h0=3.0,
                             **{k: v for k, v in SMALL.items() if k != "n_large"})
            for d, r in rates.items() for s in range(3)]
    return syn.write_runs(tmp_path_factory.mktemp("climb"), runs), rates


@pytest.fixture(scope="session")
def norot_run(tmp_path_factory) -> pathlib.Path:
    """A run without rotation (no omega_layer)."""
    run = dataclasses.replace(beta_run(20.0, 0), rotation=False, run_id="norot")
    return run.write(tmp_path_factory.mktemp("norot") / "norot.nc")


class _Opener:
    """Opens run files through datasets.reader and closes them when the test ends.

    Every test closes what it opened: xarray keeps at most 128 netCDF handles
    (file_cache_maxsize) and evicting one while another handle of the same file is still
    open can crash libhdf5 (pydata/xarray#11581; seen here as a segfault once the
    100-file test had pushed the cache over its limit).
    """

    def __init__(self):
        self._open = []

    def run(self, path, **kw):
        from datasets.reader import open_run

        self._open.append(ds := open_run(path, **kw))
        return ds

    def runs(self, paths, **kw):
        from datasets.reader import open_runs

        self._open.append(ds := open_runs(paths, **kw))
        return ds

    def close(self):
        while self._open:
            self._open.pop().close()


@pytest.fixture
def opened():
    """`opened.run(path)` / `opened.runs(paths)`: open, and close at teardown."""
    op = _Opener()
    yield op
    op.close()
