"""The sweep client: plan what is left to do, run it on dask.distributed, show progress.

A run whose final file is complete (same reuse key, `sim.sweep.state`) is skipped; a
completed run of the same key anywhere else under the output root is hard-linked instead
of run again (sweeps that share runs compute them once), and so are runs of one key within
one call. Anything else (a ``.part`` left by a kill, an ``interrupted`` or ``failed`` file)
is run again, from its checkpoint where it has one; a final file of another run is moved
aside to ``NAME.nc.stale`` first. Settled piles (settle once) run first; each slope is
submitted when its pile has finished (and settles itself if the pile failed). A failed run
is reported with its reason and does not stop the others.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from sim import faults
from sim.sweep.spec import PILE, RunSpec, Sweep
from sim.sweep.state import (COMPLETE, FAILED, INTERRUPTED, MISSING, STALE, UNREADABLE,
                             completed_index, file_states, link_run, set_aside, write_status)
from sim.sweep.task import execute_run

# Outcomes of a run in this call.
COMPLETED, SKIPPED, LINKED = "completed", "skipped", "linked"
DONE = (COMPLETED, SKIPPED, LINKED)
# Scheduling priority of the piles: their slopes wait for them.
_PILE_PRIORITY = 10


@dataclass
class RunOutcome:
    run: RunSpec
    status: str                  # completed | skipped | linked | failed | interrupted
    reason: str = ""
    wall_s: float = math.nan

    def to_json(self) -> dict:
        return {**self.run.to_json(), "status": self.status, "reason": self.reason,
                "wall_s": None if math.isnan(self.wall_s) else round(self.wall_s, 3)}


@dataclass
class SweepReport:
    outcomes: list[RunOutcome]
    wall_s: float
    n_workers: int

    def count(self, *statuses: str, role: str | None = None) -> int:
        return sum(o.status in statuses and (role is None or o.run.role == role)
                   for o in self.outcomes)

    @property
    def failed(self) -> list[RunOutcome]:
        return [o for o in self.outcomes if o.status not in DONE]

    @property
    def ok(self) -> bool:
        return not self.failed


class _Display:
    """tqdm bar on a terminal; otherwise one plain line per change (at most every few s)."""

    def __init__(self, total: int, enabled: bool, stream=None):
        self.total, self.enabled = total, enabled
        self.stream = stream or sys.stderr
        self.bar = None
        self.last_line, self.last_time = "", 0.0
        if enabled and self.stream.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="run", file=self.stream, dynamic_ncols=True)

    def update(self, done: int, running: int, failed: int, skipped: int, force=False):
        if not self.enabled:
            return
        text = f"done {done}/{self.total}, running {running}, failed {failed}" + (
            f" (skipped {skipped} finished)" if skipped else "")
        if self.bar is not None:
            self.bar.n = done + failed
            self.bar.set_postfix_str(f"running {running}, failed {failed}", refresh=True)
            return
        now = time.monotonic()
        if force or (text != self.last_line and now - self.last_time > 5.0):
            print(f"sim-sweep: {text}", file=self.stream, flush=True)
            self.last_line, self.last_time = text, now

    def message(self, text: str):
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, n_workers: int | None = None):
    """A Client on `scheduler` (an address), or on a LocalCluster of single-threaded
    worker processes (one per core by default) that is closed afterwards. The local
    cluster's scheduler and dashboard listen on localhost only."""
    from distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler, timeout="30s")
        try:
            yield client
        finally:
            client.close()
        return
    env = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1"}
    for name in ("NUMBA_CACHE_DIR", faults.ENV):
        if name in os.environ:
            env[name] = os.environ[name]
    cluster = LocalCluster(n_workers=n_workers or default_workers(), threads_per_worker=1,
                           processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0",
                           scheduler_port=0, env=env, memory_limit=0)
    client = Client(cluster)
    try:
        yield client
    finally:
        with contextlib.suppress(Exception):
            client.close()
        with contextlib.suppress(Exception):
            cluster.close()


def plan(sweeps: Iterable[Sweep], out_root: str | os.PathLike | None = None,
         *, reuse: bool = True) -> tuple[list[RunSpec], list[RunOutcome]]:
    """Split the runs into those to do and those already done (skipped or linked). The
    piles to do come first; a pile is planned only when a run to do starts from it."""
    sweeps = list(sweeps)
    runs = [r for sw in sweeps for r in sw.runs]
    piles = {p.path: p for sw in sweeps for p in sw.piles}
    index = completed_index(out_root) if (reuse and out_root and Path(out_root).exists()) else {}
    todo, done = _split(runs, index)
    wanted = {r.pile for r in todo if r.pile}
    pile_todo, pile_done = _split([piles[p] for p in piles if p in wanted], index)
    return pile_todo + todo, pile_done + done


def _split(runs: list[RunSpec], index: dict[str, str]) -> tuple[list[RunSpec], list[RunOutcome]]:
    todo: list[RunSpec] = []
    done: list[RunOutcome] = []
    states = file_states([(r.path, r.key) for r in runs])
    for run in runs:
        state, _ = states[run.path]
        if state == COMPLETE:
            done.append(RunOutcome(run, SKIPPED, "already complete"))
            continue
        if state == STALE:
            set_aside(run.path)
        src = index.get(run.key)
        if src and Path(src).resolve() != Path(run.path).resolve() and state in (
                MISSING, STALE, UNREADABLE, FAILED, INTERRUPTED):
            link_run(src, run.path)
            done.append(RunOutcome(run, LINKED, f"same run as {src}"))
            continue
        todo.append(run)
    return todo, done


def run_sweeps(sweeps: list[Sweep], *, scheduler: str | None = None,
               n_workers: int | None = None, progress: bool = True, reuse: bool = True,
               out_root: str | os.PathLike | None = None, stream=None) -> SweepReport:
    """Run every run of `sweeps` that is not already complete; return what happened.

    A failed run never raises here: it is an outcome with its reason. KeyboardInterrupt
    stops the runs in progress cleanly (their files say ``interrupted``) and re-raises.
    """
    start = time.perf_counter()
    stream = stream or sys.stderr
    todo, outcomes = plan(sweeps, out_root, reuse=reuse)
    # Runs of the same key within this call are computed once and linked.
    primary: dict[str, RunSpec] = {}
    followers: dict[str, list[RunSpec]] = {}
    for run in todo:
        if run.key in primary:
            followers.setdefault(run.key, []).append(run)
        else:
            primary[run.key] = run
    total = len(todo) + len(outcomes)
    skipped = len(outcomes)
    display = _Display(total, progress, stream)
    for o in outcomes:
        if o.status == LINKED:
            display.message(f"sim-sweep: {o.run.sweep}/{o.run.label}: {o.reason}")
    n_used = 0
    if primary:
        with dask_client(scheduler, n_workers) as client:
            n_used = sum(w.get("nthreads", 1) for w in
                         client.scheduler_info().get("workers", {}).values())
            _execute(client, primary, followers, outcomes, display, skipped)
    else:
        display.update(total, 0, 0, skipped, force=True)
        display.close()
    report = SweepReport(outcomes, time.perf_counter() - start, n_used)
    write_status(sweeps, report)
    return report


def _execute(client, primary: dict[str, RunSpec], followers: dict[str, list[RunSpec]],
             outcomes: list[RunOutcome], display: _Display, skipped: int) -> None:
    from distributed import Event, wait

    cancel_name = f"sim-sweep-stop-{uuid.uuid4().hex}"
    cancel = Event(cancel_name, client=client)
    by_path = {r.path: r for rs in followers.values() for r in rs}
    by_path.update({r.path: r for r in primary.values()})
    waiting: dict[str, list[RunSpec]] = {}  # pile to run -> the slopes that start from it
    futures = {}

    def submit(run: RunSpec, pile: str | None):
        fut = client.submit(execute_run, run, cancel_name, pile, pure=False,
                            key=f"{run.sweep}/{run.label}-{uuid.uuid4().hex[:8]}",
                            priority=_PILE_PRIORITY if run.role == PILE else 0)
        futures[fut] = run
        return fut

    # Runs are handed to the scheduler only as worker threads free up (`top_up`): given
    # all at once, dask assigned two to one worker while the other sat idle until work
    # stealing moved one (seen for minutes in a 2-worker sweep of runs minutes long); a run
    # not yet handed out is also simply not started when the sweep is stopped.
    # Piles first (their slopes wait for them), then the longest runs first, so that the
    # last runs to finish are short ones and the workers idle little at the end.
    def order(item):
        run, pile = item
        return run.role != PILE, -run.steps_computed(from_pile=pile is not None)

    ready: list[tuple[RunSpec, str | None]] = []
    for run in primary.values():
        pile = by_path.get(run.pile) if run.pile else None
        if pile is not None:  # the pile runs in this call (or one equal to it does)
            waiting.setdefault(primary[pile.key].path, []).append(run)
        else:
            ready.append((run, run.pile if run.pile and _pile_usable(run.pile) else None))
    pending: set = set()

    def top_up():
        ready.sort(key=order)  # stable: plan order among equals
        free = _threads(client) - len(pending)
        while ready and free > 0:
            pending.add(submit(*ready.pop(0)))
            free -= 1

    top_up()
    failed = 0
    try:
        while pending or ready:
            finished, pending = _wait_some(wait, pending)
            for fut in finished:
                run = futures[fut]
                outcome = _outcome(fut, run)
                outcomes.append(outcome)
                for other in followers.get(run.key, []):
                    outcomes.append(_follow(outcome, other))
                if outcome.status != COMPLETED:
                    failed += 1 + len(followers.get(run.key, []))
                    display.message(f"sim-sweep: FAILED {run.sweep}/{run.label}: "
                                    f"{outcome.reason.splitlines()[-1] if outcome.reason else '?'}")
                ok = outcome.status == COMPLETED
                for slope in waiting.pop(run.path, []):  # a pile: its slopes may start
                    ready.append((slope, slope.pile if ok else None))
                top_up()
                faults.reached("sweep-outcome")
            top_up()  # workers may have joined (an external cluster scaling up)
            done = sum(o.status in DONE for o in outcomes)
            display.update(done, _running(client, pending), failed, skipped)
    except KeyboardInterrupt:
        display.message("sim-sweep: stopping: runs in progress are marked interrupted")
        with contextlib.suppress(Exception):
            cancel.set()  # each task stops at its next record, file "interrupted"
            _wait_some(wait, pending, timeout=60.0)
        raise
    done = sum(o.status in DONE for o in outcomes)
    display.update(done, 0, failed, skipped, force=True)
    display.close()


def _threads(client) -> int:
    """Worker threads of the cluster now (at least 1: a cluster still starting its
    workers gets one run, the rest as they join)."""
    try:
        return max(sum(client.nthreads().values()), 1)
    except Exception:  # noqa: BLE001 - scheduler busy or gone: the loop notices
        return 1


def _pile_usable(path: str) -> bool:
    """Whether a pile planned as done (skipped or linked) left its saved state."""
    from sim.runfiles import RunFiles

    return RunFiles(path).checkpoint.exists()


def _wait_some(wait, pending, timeout: float = 1.0):
    """(finished, still pending) after at most `timeout` seconds."""
    try:
        finished, rest = wait(list(pending), timeout=timeout,
                              return_when="FIRST_COMPLETED" if timeout <= 1.0 else "ALL_COMPLETED")
    except TimeoutError:
        return set(), pending
    return set(finished), set(rest)


def _running(client, pending) -> int:
    """Runs executing now: tasks being processed, at most one per worker thread."""
    try:
        keys = {f.key for f in pending}
        info = client.scheduler_info().get("workers", {})
        processing = client.processing()
        return sum(min(len([k for k in processing.get(addr, ()) if k in keys]),
                       w.get("nthreads", 1)) for addr, w in info.items())
    except Exception:  # noqa: BLE001
        return 0


def _outcome(fut, run: RunSpec) -> RunOutcome:
    if fut.status == "error":
        exc = fut.exception()
        return RunOutcome(run, "failed", f"the worker died or the task could not run: "
                                         f"{type(exc).__name__}: {exc}")
    if fut.status == "cancelled":
        return RunOutcome(run, "interrupted", "cancelled")
    res = fut.result()
    return RunOutcome(run, res["status"], res.get("reason", ""), float(res.get("wall_s", math.nan)))


def _follow(outcome: RunOutcome, other: RunSpec) -> RunOutcome:
    if outcome.status != COMPLETED:
        return RunOutcome(other, outcome.status, f"same run as {outcome.run.path}: "
                                                 f"{outcome.reason}")
    link_run(outcome.run.path, other.path)
    return RunOutcome(other, LINKED, f"same run as {outcome.run.path}")
