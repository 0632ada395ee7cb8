"""Crash safety, tested by killing: sim-run is stopped by SIGKILL, SIGINT or SIGTERM at
random moments; after each signal the files left behind are readable and lost at most the
interval in progress, and ``--resume`` gives the dataset of an uninterrupted run, bit for
bit (scripts/kill_stress.py does the work; ``-m slow`` runs the long loop, and
``KILL_SEED=n`` repeats a sequence of moments).
"""

from __future__ import annotations

import os
import random
import sys
from pathlib import Path

import pytest
from kill_stress_module import load_kill_stress

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")

ROOT = Path(__file__).resolve().parents[2]


ks = load_kill_stress()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return ks.reference(tmp_path_factory.mktemp("kill_reference"))


def _seed() -> int:
    return int(os.environ.get("KILL_SEED", random.randrange(2**31)))


def _kill_until(tmp_path, reference, signals, *, want: dict[str, int], chain: int,
                max_trials: int):
    """Trials until `want` signals of each kind were delivered to a live sim-run."""
    ref, timing = reference
    seed = _seed()
    rng = random.Random(seed)
    delivered: dict[str, int] = {}
    report = []
    for n in range(1, max_trials + 1):
        t = ks.trial(tmp_path, ref, timing, rng, signals, chain=chain)
        for o in t.outcomes:
            if o.delivered:
                delivered[o.signal] = delivered.get(o.signal, 0) + 1
            report.append(f"trial {n}: SIG{o.signal} "
                          f"{'delivered' if o.delivered else 'missed'}: {o.phase}")
        assert t.problems == [], f"seed {seed}, trial {n}:\n" + "\n".join(report + t.problems)
        if all(delivered.get(s, 0) >= k for s, k in want.items()):
            return delivered, report
    pytest.fail(f"seed {seed}: only {delivered} signals landed in {max_trials} trials, "
                f"wanted {want}:\n" + "\n".join(report))


def test_sigkill_at_random_moments_then_resume_is_identical(tmp_path, reference):
    _kill_until(tmp_path, reference, ["KILL"], want={"KILL": 3}, chain=2, max_trials=8)


@pytest.mark.parametrize("sig", ["INT", "TERM"])
def test_sigint_and_sigterm_stop_cleanly_and_resume_identically(tmp_path, reference, sig):
    _kill_until(tmp_path, reference, [sig], want={sig: 1}, chain=1, max_trials=6)


@pytest.mark.slow
def test_many_kills_all_resume_identically(tmp_path, reference):
    """At least 20 SIGKILLs (and SIGINTs, SIGTERMs) at random moments, fresh runs and
    resumes alike; every trial ends bit for bit identical to the uninterrupted run."""
    delivered, report = _kill_until(
        tmp_path, reference, ["KILL", "KILL", "KILL", "INT", "TERM"],
        want={"KILL": 24, "INT": 3, "TERM": 3}, chain=2, max_trials=80)
    print("\n".join(report))
    print(f"delivered: {delivered}")


# --- a SIGKILL at each delicate moment, deterministically -----------------------------------

# Runs sim-run with one function wrapped so that its n-th call SIGKILLs the process first.
HOOKED = """
import importlib, os, signal, sys
target, nth, args = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
module, attr = target.split(":")
owner = importlib.import_module(module)
*path, name = attr.split(".")
for p in path:
    owner = getattr(owner, p)
original, calls = getattr(owner, name), [0]
def hooked(*a, **k):
    calls[0] += 1
    if calls[0] == nth:
        os.kill(os.getpid(), signal.SIGKILL)
    return original(*a, **k)
setattr(owner, name, hooked)
from sim.cli import main
sys.exit(main(args))
"""


def _hooked_run(target: str, nth: int, args: list[str]):
    import subprocess

    return subprocess.run([sys.executable, "-c", HOOKED, target, str(nth), *args],
                          env=ks.sim_env(), cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


MOMENTS = {
    # while the dataset's header is being defined (before its first sync)
    "defining the dataset": [("datasets.writer:_define", 1)],
    # before a checkpoint's data are written (its .tmp exists, the old one stays)
    "writing a checkpoint": [("numpy:savez", 4)],
    # a record appended, not yet synced
    "between append and sync": [("datasets.writer:RunWriter.sync", 17)],
    # completed and renamed, the checkpoint not yet removed
    "after the final rename": [("sim.simulation:remove_checkpoint", 1)],
    # resuming: the dataset cut back and in place, no restart event yet; then killed again
    # in the middle of the resumed run
    "inside a resume": [("datasets.writer:RunWriter.sync", 23),
                        ("datasets.writer:RunWriter.set_attributes", 1),
                        ("datasets.writer:RunWriter.sync", 9)],
}


@pytest.mark.parametrize("moment", sorted(MOMENTS))
def test_sigkill_at_a_delicate_moment(tmp_path, reference, moment):
    ref, _ = reference
    out = tmp_path / "run.nc"
    fresh = ["--out", str(out), *ks.SCENE_ARGS, "--checkpoint-every", str(ks.CHECKPOINT_EVERY),
             "-q"]
    for k, (target, nth) in enumerate(MOMENTS[moment]):
        res = _hooked_run(target, nth, fresh if k == 0 else ["--resume", str(out), "-q"])
        assert res.returncode == -9, f"{moment}, step {k}: {res.returncode}\n{res.stderr}"
        part = Path(f"{out}.part")
        assert not (out.exists() and part.exists()) or moment == "inside a resume"
        if part.exists():  # whatever is left is readable, and holds the run's records
            import xarray as xr

            with xr.open_dataset(part, engine="netcdf4", decode_times=False) as ds:
                n = ds.sizes["time"]
            assert ks.check_prefix(ref, part, n) == []
    res = _hooked_run("sim.cli:main", 0, ["--resume", str(out), "-q"])  # no kill: to the end
    assert res.returncode == 0, res.stderr
    assert ks.compare_runs(ref, out) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.nc"]
