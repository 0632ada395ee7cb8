"""Kill ``sim-run`` at random moments and check that ``--resume`` gives the identical dataset.

    python scripts/kill_stress.py --kills 24                  # SIGKILL only
    python scripts/kill_stress.py --kills 30 --signals KILL,INT,TERM --seed 7 --keep /tmp/ks

One trial: a fresh run of a small scene is stopped by a signal at a random moment; then a
resume of it is stopped again (``--chain`` signals a trial in all); then it is resumed to
the end. After every signal the script checks the files left behind:

* SIGKILL: the ``.part`` (if the run got as far as creating it) opens with xarray, holds at
  least every record the run had reported synced (``-v``) and at most one more, so at most
  the interval in progress was lost, and those records equal the reference's bit for bit;
* SIGINT / SIGTERM: exit status 130, the dataset is closed with ``run_status =
  "interrupted"``, and it holds every record reported;

and at the end of the trial that the resumed dataset equals an uninterrupted run of the
same scene bit for bit in every variable (the event log: equal once its "restart" entries
are taken out, and it has one per resume), that the completed run kept its final state
(``.ckpt``) and that no ``.part``, temporary or lock file is left. Prints one line per
signal and a summary; exit status 1 if any check failed. The tests
(tests/sim_tests/test_kill.py, test_restart.py) import this file for `compare_runs`; they
stop runs at named moments instead (`sim.faults`), this script at random ones.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import netCDF4
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from datasets import schema  # noqa: E402
from sim.runfiles import RunFiles  # noqa: E402

# About 200 grains, 1000 settling and 4000 measured steps, a record every 100 steps and a
# checkpoint every 5 records: 1-3 s a run, so that kills land in every phase.
SCENE_ARGS = ["--set", "grains.n_small=200", "--set", "grains.n_large=4",
              "--set", "chute.length=20", "--set", "chute.height=40",
              "--set", "protocol.settle_steps=1000", "--steps", "4000",
              "--set", "output.interval=100", "--seed", "3"]
CHECKPOINT_EVERY = 5
RESTART_KIND = schema.EVENT_KINDS["restart"]
# Attributes that may differ: when and by which command line (the output name) it ran, and
# the id every run file has of its own.
IGNORED_ATTRS = frozenset({"date_created", "date_modified", "history", "command_line",
                           "run_id"})
SIGNALS = {"KILL": signal.SIGKILL, "INT": signal.SIGINT, "TERM": signal.SIGTERM}


def sim_env() -> dict:
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def sim_run(*args: str) -> list[str]:
    return [sys.executable, "-m", "sim.cli", *args]


def run_with_fault(args: list[str], fault: str | None = None,
                   timeout: float = 300) -> subprocess.CompletedProcess:
    """sim-run with `args` to the end, stopped at a named moment if `fault` is given
    (``CHUTE_FAULT``, `sim.faults`)."""
    env = sim_env()
    env.pop("CHUTE_FAULT", None)
    if fault:
        env["CHUTE_FAULT"] = fault
    return subprocess.run(sim_run(*args), env=env, cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def fresh_cmd(out: Path, scene_args=SCENE_ARGS, every: int = CHECKPOINT_EVERY) -> list[str]:
    return sim_run("--out", str(out), *scene_args, "--checkpoint-every", str(every), "-q", "-v")


def resume_cmd(out: Path) -> list[str]:
    return sim_run("--resume", str(out), "-q", "-v")


class Child:
    """A sim-run process whose stderr is read as it comes (the -v lines)."""

    def __init__(self, cmd: list[str]):
        self.cmd = cmd
        self.started = time.monotonic()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True, env=sim_env(), cwd=ROOT)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    @property
    def running(self) -> bool:
        """Whether a -v line from inside the run has appeared (its signal handlers are in
        place from then on)."""
        return any(line.startswith("sim-run: [") for line in list(self.lines))

    def saw(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def wait(self, timeout: float = 300) -> int:
        rc = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=10)
        return rc

    @property
    def last_synced(self) -> int:
        """Index of the last record the run reported synced; -1 if none."""
        last = -1
        for line in self.lines:
            if "[record] " in line and " synced" in line:
                last = int(line.split("[record] ")[1].split()[0])
        return last

    @property
    def stderr(self) -> str:
        return "\n".join(self.lines)


def run_to_end(cmd: list[str], timeout: float = 300) -> Child:
    child = Child(cmd)
    child.wait(timeout)
    return child


@dataclass
class Timing:
    first_line: float  # seconds from the start to the first -v line (handlers in place)
    end: float         # seconds from the start to the exit

    def kill_moment(self, rng: random.Random, sig: str) -> tuple[bool, float]:
        """A random moment in the life of a run, as (count from the first -v line?, delay):
        one SIGKILL in six during the start-up (imports, checks, before any file may
        exist), the others and every SIGINT / SIGTERM after the first -v line, when the run
        is under way (and its signal handlers are in place)."""
        if sig == "KILL" and rng.random() < 1 / 6:
            return False, rng.uniform(0.0, self.first_line)
        return True, rng.uniform(0.0, max(self.end - self.first_line, 0.05))


def reference(workdir: Path, scene_args=SCENE_ARGS) -> tuple[Path, Timing]:
    """An uninterrupted run; returns its path and timing."""
    out = workdir / "reference.nc"
    for p in workdir.glob("reference.nc*"):
        p.unlink()
    child = Child(fresh_cmd(out, scene_args))
    while not child.lines and child.proc.poll() is None:
        time.sleep(0.002)
    first = time.monotonic() - child.started
    child.wait()
    if child.proc.returncode != 0:
        raise RuntimeError(f"reference run failed:\n{child.stderr}")
    return out, Timing(first, time.monotonic() - child.started)


# --- comparing datasets ----------------------------------------------------------------


def _raw(ds: netCDF4.Dataset, name: str):
    v = ds[name]
    if v.dtype is str:
        return list(v[:]) if v.shape[0] else []
    return np.asarray(v[:])


def _same(a, b) -> bool:
    if isinstance(a, list) or isinstance(b, list):
        return list(a) == list(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def compare_runs(ref: Path, got: Path, *, ignored_attrs=IGNORED_ATTRS,
                 events: bool = True, variables=None) -> list[str]:
    """Differences of `got` from `ref`: every variable bit for bit (or those named in
    `variables`), the event log without its restart entries (none of it if not `events`),
    the dimensions and the global attributes (but `ignored_attrs`)."""
    out = []
    with netCDF4.Dataset(ref) as a, netCDF4.Dataset(got) as b:
        a.set_auto_mask(False)
        b.set_auto_mask(False)
        keep = None
        if "event_kind" in b.variables:
            kinds = np.asarray(b["event_kind"][:])
            keep = np.nonzero(kinds != RESTART_KIND)[0]
        dims_a = {k: len(v) for k, v in a.dimensions.items()}
        dims_b = {k: len(v) for k, v in b.dimensions.items()}
        if keep is not None:
            dims_b["event"] = keep.size
        if not events:
            dims_a.pop("event", None)
            dims_b.pop("event", None)
        if dims_a != dims_b:
            out.append(f"dimensions {dims_b} != {dims_a}")
        names = set(a.variables) if variables is None else set(variables)
        if variables is None and set(a.variables) != set(b.variables):
            out.append(f"variables differ: {sorted(set(a.variables) ^ set(b.variables))}")
        for name in sorted(names & set(b.variables)):
            if name.startswith("event_") and not events:
                continue
            va, vb = _raw(a, name), _raw(b, name)
            if name.startswith("event_") and keep is not None:
                vb = [vb[i] for i in keep] if isinstance(vb, list) else vb[keep]
            if not _same(va, vb):
                out.append(f"variable {name} differs")
        attrs_a = {k: a.getncattr(k) for k in a.ncattrs() if k not in ignored_attrs}
        attrs_b = {k: b.getncattr(k) for k in b.ncattrs() if k not in ignored_attrs}
        if set(attrs_a) != set(attrs_b):
            out.append(f"attributes differ: {sorted(set(attrs_a) ^ set(attrs_b))}")
        for k in sorted(set(attrs_a) & set(attrs_b)):
            if not np.array_equal(np.asarray(attrs_a[k]), np.asarray(attrs_b[k])):
                out.append(f"attribute {k}: {attrs_b[k]!r} != {attrs_a[k]!r}")
    return out


def attrs(path: Path) -> dict:
    """The global attributes of a run file."""
    with netCDF4.Dataset(path) as ds:
        return {k: ds.getncattr(k) for k in ds.ncattrs()}


def events(path: Path) -> tuple[list[int], list[str]]:
    """The event log of a run file: kinds and messages."""
    with netCDF4.Dataset(path) as ds:
        return [int(k) for k in ds["event_kind"][:]], list(ds["event_message"][:])


def n_restarts(path: Path) -> int:
    with netCDF4.Dataset(path) as ds:
        return int(np.sum(np.asarray(ds["event_kind"][:]) == RESTART_KIND))


def check_prefix(ref: Path, got: Path, n: int) -> list[str]:
    """Whether the first `n` records of `got` equal the reference's, bit for bit."""
    out = []
    with netCDF4.Dataset(ref) as a, netCDF4.Dataset(got) as b:
        a.set_auto_mask(False)
        b.set_auto_mask(False)
        for name, v in a.variables.items():
            if v.dimensions[:1] == ("time",):
                if not _same(np.asarray(v[:n]), np.asarray(b[name][:n])):
                    out.append(f"record prefix of {name} differs")
    return out


# --- one signal --------------------------------------------------------------------------


@dataclass
class Outcome:
    signal: str
    delivered: bool           # the process was alive when the signal was sent
    phase: str = ""           # what the files said afterwards
    records: int | None = None
    problems: list[str] = field(default_factory=list)


def stop_once(cmd: list[str], out: Path, ref: Path, sig: str, delay: float,
              from_running: bool = True) -> Outcome:
    """Start `cmd`, send `sig` after `delay` s (counted from the run's first -v line if
    `from_running`) and check the files left behind."""
    n_before = _records_in(out)
    files = RunFiles(out)
    child = Child(cmd)
    t0 = time.monotonic()
    if from_running or sig != "KILL":
        while not child.running and child.proc.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.002)
        t0 = time.monotonic()
    while time.monotonic() - t0 < delay and child.proc.poll() is None:
        time.sleep(0.002)
    delivered = child.proc.poll() is None
    if delivered:
        try:
            child.proc.send_signal(SIGNALS[sig])
        except ProcessLookupError:
            delivered = False
    rc = child.wait()
    res = Outcome(sig, delivered)
    part = files.part
    if rc == -SIGNALS[sig] and sig != "KILL" and child.saw("[run_end]") and \
            child.saw(": completed") and out.exists() and not part.exists():
        rc = 0  # it arrived as the interpreter shut down, after the run had completed
    if rc == 0:
        res.delivered = False  # it finished first (or a resume found it complete)
        res.phase = "completed before the signal"
        return res
    if sig == "KILL":
        if rc != -signal.SIGKILL:
            res.problems.append(f"exit status {rc}, expected -9:\n{child.stderr[-2000:]}")
            return res
        # the .part; or the final file if it was killed after the rename, before its exit
        target = part if part.exists() else out if out.exists() else None
    else:
        if rc != 130:
            res.problems.append(f"exit status {rc}, expected 130:\n{child.stderr[-2000:]}")
            return res
        if any("Traceback" in line for line in child.lines):
            res.problems.append(f"traceback on {sig}:\n{child.stderr[-2000:]}")
        target = out if out.exists() else part if part.exists() else None
    if target is None:
        res.phase = "killed before the dataset existed"
        if child.saw("[run_start]"):
            res.problems.append("the run had started but no dataset is left")
        return res
    res.problems += _check_partial(target, ref, child, sig, n_before)
    try:
        with netCDF4.Dataset(target) as ds:
            res.records = len(ds.dimensions["time"])
            res.phase = f"{target.suffix or target.name}: {res.records} records, run_status " \
                        f"{ds.getncattr('run_status')}"
    except OSError as exc:
        res.phase = f"{target.name} unreadable: {exc}"
    return res


def _records_in(out: Path) -> int:
    """Records of the run's dataset before a process starts on it (0 if none)."""
    for path in (RunFiles(out).part, out):
        if path.exists():
            try:
                with netCDF4.Dataset(path) as ds:
                    return len(ds.dimensions["time"])
            except OSError:
                return 0
    return 0


def _check_partial(path: Path, ref: Path, child: Child, sig: str, n_before: int) -> list[str]:
    import xarray as xr

    problems = []
    try:
        with xr.open_dataset(path, engine="netcdf4", decode_times=False) as ds:
            ds.load()
            n = ds.sizes["time"]
            status = ds.attrs.get("run_status")
    except Exception as exc:  # the file must always be readable
        return [f"{path} is not readable with xarray: {exc}"]
    # At most the interval in progress is lost: every record reported synced is there,
    # and at most one more (synced, not yet reported). A process that reported none may
    # have cut the file back to its checkpoint, or not yet touched it.
    last = child.last_synced
    if n < last + 1:
        problems.append(f"{path} holds {n} records but the run had synced {last + 1}")
    most = last + 2 if last >= 0 else n_before
    if sig == "KILL" and n > most:
        problems.append(f"{path} holds {n} records, more than the {most} possible")
    if sig != "KILL" and status != "interrupted" and child.saw("[run_start]"):
        problems.append(f"run_status is {status!r}, expected 'interrupted'")
    problems += check_prefix(ref, path, n)
    return problems


# --- a trial -----------------------------------------------------------------------------


@dataclass
class Trial:
    outcomes: list[Outcome]
    problems: list[str]
    restarts: int = 0


def trial(workdir: Path, ref: Path, timing: Timing, rng: random.Random, signals: list[str],
          chain: int = 2, scene_args=SCENE_ARGS) -> Trial:
    """A fresh run stopped `chain` times (its resumes too), then resumed to the end."""
    out = workdir / "run.nc"
    files = RunFiles(out)
    for p in workdir.glob("run.nc*"):
        p.unlink()
    outcomes: list[Outcome] = []
    problems: list[str] = []
    started = False
    resumes_with_file = 0
    for _ in range(chain):
        sig = rng.choice(signals)
        from_running, delay = timing.kill_moment(rng, sig)
        cmd = resume_cmd(out) if started else fresh_cmd(out, scene_args)
        had_file = files.any_exist()
        res = stop_once(cmd, out, ref, sig, delay, from_running)
        outcomes.append(res)
        problems += res.problems
        if started and had_file and res.delivered:
            resumes_with_file += 1
        started = started or files.any_exist()
        if res.phase == "completed before the signal":
            break
    if not files.any_exist():
        child = run_to_end(fresh_cmd(out, scene_args))  # stopped before anything existed
    else:
        child = run_to_end(resume_cmd(out))
    if child.proc.returncode != 0:
        problems.append(f"final resume failed ({child.proc.returncode}):\n{child.stderr[-3000:]}")
        return Trial(outcomes, problems)
    problems += compare_runs(ref, out)
    problems += leftovers(out)
    return Trial(outcomes, problems, n_restarts(out))


def leftovers(out: Path) -> list[str]:
    """Problems with the files beside a completed run: it keeps its final state (the
    checkpoint after its last record) and nothing else."""
    files = RunFiles(out)
    left = sorted(p.name for p in out.parent.glob(out.name + "*")
                  if p not in (files.out, files.checkpoint))
    problems = [f"files left behind: {left}"] if left else []
    if not files.checkpoint.exists():
        return problems + [f"the completed run did not keep its final state "
                           f"{files.checkpoint.name}"]
    from sim.checkpoint import read_checkpoint

    kept = read_checkpoint(files.checkpoint).n_records
    with netCDF4.Dataset(out) as ds:
        n = len(ds.dimensions["time"])
    if kept != n:
        problems.append(f"the kept state covers {kept} records, the run has {n}")
    return problems


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=24, help="signals to deliver (default 24)")
    p.add_argument("--signals", default="KILL", help="comma list of KILL, INT, TERM")
    p.add_argument("--chain", type=int, default=2, help="signals per trial (default 2)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: random)")
    p.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it")
    args = p.parse_args(argv)
    signals = [s.strip().upper() for s in args.signals.split(",") if s.strip()]
    bad = [s for s in signals if s not in SIGNALS]
    if bad:
        p.error(f"unknown signals {bad}; choose from {sorted(SIGNALS)}")
    seed = args.seed if args.seed is not None else random.randrange(2**31)
    rng = random.Random(seed)
    ctx = tempfile.TemporaryDirectory() if args.keep is None else None
    workdir = Path(ctx.name) if ctx else args.keep
    workdir.mkdir(parents=True, exist_ok=True)
    print(f"kill_stress: seed {seed}, work folder {workdir}")
    ref, timing = reference(workdir)
    print(f"reference run: {timing.end:.2f} s, first line after {timing.first_line:.2f} s")
    delivered = failures = trials = 0
    by_signal: dict[str, int] = {}
    while delivered < args.kills:
        trials += 1
        t = trial(workdir, ref, timing, rng, signals, chain=args.chain)
        for o in t.outcomes:
            if o.delivered:
                delivered += 1
                by_signal[o.signal] = by_signal.get(o.signal, 0) + 1
            print(f"  trial {trials}: SIG{o.signal} {'delivered' if o.delivered else 'missed'}: "
                  f"{o.phase}")
        status = "identical" if not t.problems else "FAILED"
        print(f"trial {trials}: {status} after {t.restarts} restart(s)")
        for prob in t.problems:
            print(f"    {prob}")
        failures += bool(t.problems)
    print(f"kill_stress: {delivered} signals delivered ({by_signal}) in {trials} trials; "
          f"{trials - failures} trials identical, {failures} failed (seed {seed})")
    if ctx:
        ctx.cleanup()
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
