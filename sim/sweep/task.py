"""The task of one run, on a dask worker: run (or continue) its scene into its file.

A run with a checkpoint of the same run continues from it (`sim.resume`); a slope of a
settle-once sweep starts from its settled pile (`sim.initial_state.PileStart`); anything
else runs from step 0. A failed run never raises: the task returns its reason.
"""

from __future__ import annotations

import math
import os
import time
import traceback
from pathlib import Path
from typing import Callable

from sim.runfiles import RunFiles
from sim.sweep.spec import RunSpec
from sim.sweep.state import COMPLETE, file_state, reuse_key

# How often (wall seconds) a task looks whether the client asked it to stop.
CANCEL_POLL_S = 2.0


def execute_run(run: RunSpec, cancel_name: str | None = None,
                pile: str | None = None) -> dict:
    """Run one scene into its file, starting from the settled pile at `pile` if given.
    Never raises for a failed run: returns its reason."""
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    start = time.perf_counter()
    result = {"label": run.label, "path": run.path, "key": run.key, "status": "failed",
              "reason": "", "wall_s": math.nan, "host": os.uname().nodename}
    try:
        from sim.config import scene_from_dict
        from sim.initial_state import PileStart
        from sim.simulation import FreshStart, Simulation

        scene = scene_from_dict(run.scene)
        out = Path(run.path)
        out.parent.mkdir(parents=True, exist_ok=True)
        if file_state(out, run.key)[0] == COMPLETE:
            result.update(status="completed", reason="already complete")
            return result
        holder: dict = {}
        check = _cancel_check(cancel_name, holder)
        command = f"sim-sweep task {run.sweep}/{run.label}"
        sim = _resumable(out, run, check, command)
        if sim is not None:
            result["resumed"] = True
        else:
            begin = PileStart(pile) if pile else FreshStart()
            sim = Simulation(scene, out, overwrite=True, command_line=command, progress=check,
                             start=begin)
        holder["sim"] = sim
        sim.run()
        result.update(status="completed", settled=sim.settles)
    except KeyboardInterrupt as exc:
        result.update(status="interrupted", reason=str(exc) or "interrupted")
    except BaseException as exc:  # noqa: BLE001 - report, do not kill the worker
        lines = traceback.format_exception_only(type(exc), exc)
        result.update(reason="".join(lines).strip(),
                      traceback="".join(traceback.format_exception(exc))[-4000:])
    finally:
        result["wall_s"] = time.perf_counter() - start
    return result


def _resumable(out: Path, run: RunSpec, progress, command: str):
    """A Simulation continuing this run from its checkpoint (left by a kill or a stop), or
    None when there is none of the same run; then the run starts from step 0."""
    files = RunFiles(out)
    if not files.checkpoint.exists() or files.dataset() is None:
        return None  # nothing to continue (a state without its dataset is replaced)
    try:
        from sim.resume import resume

        sim = resume(out, progress=progress, command_line=command)
    except Exception:  # noqa: BLE001 - no usable checkpoint: run it again
        return None
    if reuse_key(sim.scene) != run.key:
        return None
    return sim


def _cancel_check(cancel_name: str | None, holder: dict) -> Callable[[str, int, int], None] | None:
    """A Simulation progress callback that stops the run once the client has set the dask
    Event `cancel_name` (looked at every CANCEL_POLL_S seconds): through
    ``holder["sim"].request_stop()``, which ends the run at the next record boundary WITH a
    checkpoint, as Ctrl-C does in sim-run; before the Simulation exists, by raising
    KeyboardInterrupt."""
    if not cancel_name:
        return None
    try:
        from distributed import Event, get_client

        event = Event(cancel_name, client=get_client())
    except Exception:  # noqa: BLE001 - not inside a dask worker: nothing to poll
        return None
    last = [-math.inf]  # look at the first record, then every CANCEL_POLL_S

    def check(phase: str, done: int, total: int) -> None:
        now = time.monotonic()
        if now - last[0] < CANCEL_POLL_S:
            return
        last[0] = now
        try:
            stop = event.is_set()
        except Exception:  # noqa: BLE001 - scheduler gone: stop as well
            stop = True
        if stop:
            sim = holder.get("sim")
            if sim is None:
                raise KeyboardInterrupt("the sweep was stopped")
            if not sim.stop_requested:
                sim.request_stop()

    return check
