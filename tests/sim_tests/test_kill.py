"""Crash safety, tested by stopping sim-run at named moments: SIGKILL, SIGINT or SIGTERM
delivered by the process itself at a fault-injection point (`sim.faults`), so that every
test stops the run at the same place every time. After each stop the files left behind are
readable and hold the run's records, and ``--resume`` gives the dataset of an uninterrupted
run, bit for bit. Random moments: ``scripts/kill_stress.py`` (``-m slow`` runs it here).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import netCDF4
import pytest
import xarray as xr
from kill_stress_module import load_kill_stress

from sim.checkpoint import read_checkpoint
from sim.runfiles import RunFiles

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")

ROOT = Path(__file__).resolve().parents[2]

ks = load_kill_stress()
# ks.SCENE_ARGS: 1000 settling + 4000 measured steps, a record every 100 steps
FRESH = [*ks.SCENE_ARGS, "--checkpoint-every", str(ks.CHECKPOINT_EVERY), "-q"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    ref, _ = ks.reference(tmp_path_factory.mktemp("kill_reference"))
    return ref


def _check_left(ref: Path, out: Path) -> int:
    """The dataset a stopped run leaves is readable and holds the reference's records."""
    files = RunFiles(out)
    assert not (files.out.exists() and files.part.exists())
    path = files.dataset()
    if path is None:
        return 0
    with xr.open_dataset(path, engine="netcdf4", decode_times=False) as ds:
        n = ds.sizes["time"]
    assert ks.check_prefix(ref, path, n) == []
    return n


def _finish(ref: Path, out: Path) -> None:
    res = ks.run_with_fault(["--resume", str(out), "-q"])
    assert res.returncode == 0, res.stderr
    assert ks.compare_runs(ref, out) == []
    assert ks.leftovers(out) == []


# Each moment: the faults of a fresh run, then of each resume after it (all SIGKILL).
KILLS = {
    "while settling": ["step@600:KILL"],
    "at the end of settling": ["step@1000:KILL"],
    "mid-run": ["step@3000:KILL"],
    "in the last interval": ["step@5000:KILL"],
    "while a checkpoint is written": ["checkpoint-tmp@3:KILL"],
    "between append and sync": ["record-appended@17:KILL"],
    "with the header of the dataset just created": ["dataset-created@1:KILL"],
    "after the final rename": ["closed@1:KILL"],
    # a resume killed with its dataset cut back and in place, then again mid-run
    "inside a resume": ["step@2500:KILL", "resume-copied@1:KILL", "step@4000:KILL"],
}


@pytest.mark.parametrize("moment", sorted(KILLS))
def test_sigkill_at_a_named_moment_then_resume_is_identical(tmp_path, reference, moment):
    out = tmp_path / "run.nc"
    for k, fault in enumerate(KILLS[moment]):
        args = ["--out", str(out), *FRESH] if k == 0 else ["--resume", str(out), "-q"]
        res = ks.run_with_fault(args, fault)
        assert res.returncode == -signal.SIGKILL, f"{moment}, stop {k}: {res.returncode}\n{res.stderr}"
        _check_left(reference, out)
    _finish(reference, out)


def test_sigkill_before_anything_exists_then_run_again(tmp_path, reference):
    """Killed while the first checkpoint (before the dataset) is written: only its
    temporary file exists, --resume says so, and running the scene again gives the same
    dataset and replaces the temporary file."""
    out = tmp_path / "run.nc"
    res = ks.run_with_fault(["--out", str(out), *FRESH], "checkpoint-tmp@1:KILL")
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert not RunFiles(out).any_exist()
    res = ks.run_with_fault(["--resume", str(out), "-q"])
    assert res.returncode == 2 and "nothing to resume" in res.stderr
    assert ks.run_with_fault(["--out", str(out), *FRESH]).returncode == 0
    assert ks.compare_runs(reference, out) == []
    assert ks.leftovers(out) == []


@pytest.mark.parametrize("sig", ["INT", "TERM"])
def test_sigint_and_sigterm_stop_cleanly_and_resume_identically(tmp_path, reference, sig):
    """The signal arrives while the run is at step 2300 (a boundary): the run writes that
    record, a checkpoint, closes as interrupted (exit 130) and loses nothing."""
    out = tmp_path / "run.nc"
    res = ks.run_with_fault(["--out", str(out), *FRESH], f"step@2300:{sig}")
    assert res.returncode == 130, res.stderr
    assert "Traceback" not in res.stderr
    assert f"continue with: sim-run --resume {out}" in res.stderr
    with netCDF4.Dataset(out) as ds:
        assert ds.run_status == "interrupted"
        n = len(ds.dimensions["time"])
        assert int(ds["step"][-1]) == 2300
    assert n == _check_left(reference, out) == (2300 - 1000) // 100 + 1
    assert read_checkpoint(RunFiles(out).checkpoint).n_records == n  # nothing to redo
    _finish(reference, out)


def test_a_second_signal_stops_at_once(tmp_path, reference):
    """SIGINT at step 2300 asks for a stop at the end of the interval; a second one, as
    the record is synced, stops there without the checkpoint: the resume goes back to the
    previous checkpoint and writes the same records again."""
    out = tmp_path / "run.nc"
    res = ks.run_with_fault(["--out", str(out), *FRESH], "step@2300:INT,record-synced@14:INT")
    assert res.returncode == 130, res.stderr
    with netCDF4.Dataset(out) as ds:
        assert ds.run_status == "interrupted"
        assert len(ds.dimensions["time"]) == 14
    assert read_checkpoint(RunFiles(out).checkpoint).n_records < 14
    _finish(reference, out)


@pytest.mark.slow
def test_many_kills_at_random_moments_all_resume_identically(tmp_path):
    """scripts/kill_stress.py: at least 24 SIGKILLs (and SIGINTs, SIGTERMs) at random
    moments, fresh runs and resumes alike (``KILL_SEED=n`` repeats a sequence)."""
    seed = int(os.environ.get("KILL_SEED", random.randrange(2**31)))
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "kill_stress.py"), "--kills",
                          "30", "--signals", "KILL,KILL,KILL,INT,TERM", "--seed", str(seed),
                          "--keep", str(tmp_path)], env=ks.sim_env(), cwd=ROOT,
                         capture_output=True, text=True, timeout=3600)
    print(res.stdout[-5000:])
    assert res.returncode == 0, f"seed {seed}:\n{res.stdout[-5000:]}\n{res.stderr[-2000:]}"
