"""Named fault-injection points: a test stops a run at a moment it chooses, every time.

The environment variable ``CHUTE_FAULT`` holds one or more faults, comma-separated::

    CHUTE_FAULT="step@2300:KILL"                   # SIGKILL at the first interval boundary
                                                   # at or after step 2300
    CHUTE_FAULT="checkpoint-tmp@2:KILL"            # SIGKILL the 2nd time a checkpoint's
                                                   # temporary file is complete
    CHUTE_FAULT="step@1000:HOLD,sweep-outcome@2:INT"

``POINT[@N]:ACTION``: for ``step``, ``N`` is a step (the first boundary at or after it);
for the other points, the ``N``-th time the point is reached (default 1). Each fault fires
once. Actions: ``KILL``, ``INT``, ``TERM`` send that signal to the process itself (SIGINT
and SIGTERM then take the path a signal from outside takes, at a moment that does not
depend on timing); ``HOLD`` is returned to the caller, which stays where it is until it is
asked to stop (`sim.simulation` at a ``step`` boundary). Unset, every point costs one
dictionary look-up. The points are listed in `POINTS`.
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass

ENV = "CHUTE_FAULT"

POINTS = {
    "step": "an interval boundary, the kernel has advanced to the step, its record not yet "
            "written (settling intervals too)",
    "record-appended": "a record appended to the dataset, not yet synced",
    "record-synced": "a record synced to disk",
    "checkpoint-tmp": "a checkpoint's temporary file written and fsynced, not yet renamed",
    "checkpoint-written": "a checkpoint renamed into place",
    "dataset-created": "the dataset's .part created with its header, no static data yet",
    "closed": "the dataset closed and renamed to its final name",
    "resume-copied": "a resume's dataset cut back to the checkpoint and in place, no "
                     "restart event yet",
    "extend-reopened": "an extended run's dataset reopened with its new length, before its "
                       "first checkpoint",
    "sweep-outcome": "the sweep client received the outcome of a run",
}
ACTIONS = {"KILL": signal.SIGKILL, "INT": signal.SIGINT, "TERM": signal.SIGTERM, "HOLD": None}
HOLD = "HOLD"


@dataclass
class Fault:
    point: str
    n: int
    action: str
    fired: bool = False


def parse(text: str) -> list[Fault]:
    """The faults of a ``CHUTE_FAULT`` value; ValueError naming what is wrong."""
    faults = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        where, sep, action = item.rpartition(":")
        point, _, n = where.partition("@")
        if not sep or point not in POINTS or action not in ACTIONS:
            raise ValueError(f"{ENV}: {item!r} must be POINT[@N]:ACTION with POINT one of "
                             f"{', '.join(POINTS)} and ACTION one of {', '.join(ACTIONS)}")
        try:
            count = int(n) if n else 1
        except ValueError:
            raise ValueError(f"{ENV}: {item!r}: N = {n!r} must be an integer") from None
        faults.append(Fault(point, count, action))
    return faults


_faults: list[Fault] | None = None
_counts: dict[str, int] = {}


def _active() -> list[Fault]:
    global _faults
    if _faults is None:
        _faults = parse(os.environ.get(ENV, ""))
    return _faults


def reached(point: str, *, step: int | None = None) -> str | None:
    """Mark `point` as reached; fire a fault set for it. Returns ``"HOLD"`` when the caller
    must hold, else None (a signal fault has been delivered by then; KILL never returns)."""
    faults = _active()
    if not faults:
        return None
    _counts[point] = count = _counts.get(point, 0) + 1
    for f in faults:
        if f.fired or f.point != point:
            continue
        if (step is not None and step >= f.n) if point == "step" else count == f.n:
            f.fired = True
            if f.action == HOLD:
                return HOLD
            os.kill(os.getpid(), ACTIONS[f.action])
    return None


def reset() -> None:
    """Forget the faults and counts (re-read ``CHUTE_FAULT`` at the next point)."""
    global _faults
    _faults = None
    _counts.clear()
