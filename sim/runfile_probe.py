"""Look into (and cut back) a run file in a child process, so that a corrupt file that
hangs or crashes the HDF5 library cannot take sim-run down.

The parent side is `probe` (what a file says about itself) and `prepare_resume` (the
same, and when the file fits the checkpoint, its copy cut back to the checkpoint's
records and events, `datasets.writer.truncated_copy`). Both run

    python -m sim.runfile_probe info PATH
    python -m sim.runfile_probe resume PATH PART N_RECORDS N_EVENTS RUN_ID

which print one JSON object. Only netCDF4 is imported there (no xarray, no numba): a
probe costs a few tenths of a second. A crash, a hang (past the timeout) or any failure to
open the file is reported as an "unreadable" file.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from datasets.fileio import locked_for_writing, unusable_reason

UNREADABLE, LOCKED, FOREIGN, STOPPED = "unreadable", "locked", "foreign", "stopped"
# Signals by which a reader dies when the file broke it; any other signal stopped it from
# outside (the file may be fine).
_CRASH_SIGNALS = {signal.SIGSEGV, signal.SIGBUS, signal.SIGABRT, signal.SIGFPE, signal.SIGILL}


class ProbeError(Exception):
    """The file cannot serve; ``kind`` is "unreadable", "locked", "foreign", or "stopped"
    (the child was killed from outside: nothing is known about the file)."""

    def __init__(self, path, reason: str, kind: str):
        self.path, self.reason, self.kind = os.fspath(path), reason, kind
        super().__init__(f"{self.path}: {reason}")


# --- parent side -----------------------------------------------------------------------


def probe(path: str | os.PathLike, *, timeout: float = 60) -> dict:
    """``{"attrs", "n_records", "n_events", "event_kinds", "records_ok"}`` of a run file
    (attributes JSON-ready); ProbeError if it cannot be opened or is not a run file."""
    return _child(["info", os.fspath(path)], path, timeout)


def prepare_resume(path: str | os.PathLike, part: str | os.PathLike, *, n_records: int,
                   n_events: int, run_id: str, timeout: float = 600) -> dict:
    """`probe`, and if the file belongs to run `run_id`, is not completed and holds at
    least `n_records` records and `n_events` events: its copy cut back to them written to
    `part` (tmp, fsync, rename). The result has ``"copied"`` and the copy's problems."""
    return _child(["resume", os.fspath(path), os.fspath(part), str(n_records), str(n_events),
                   run_id], path, timeout)


def _child(args: list[str], path, timeout: float) -> dict:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, "-m", "sim.runfile_probe", *args]
    try:
        # A session of its own: a Ctrl-C at the terminal stops sim-run (at its next record),
        # not the reader in the middle of a copy.
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                              start_new_session=True, preexec_fn=_die_with_parent)
    except subprocess.TimeoutExpired:
        raise ProbeError(path, f"reading it timed out after {timeout:g} s (corrupt file?)",
                         UNREADABLE) from None
    if proc.returncode < 0:
        try:
            name = f" ({signal.Signals(-proc.returncode).name})"
        except ValueError:
            name = ""
        if -proc.returncode not in _CRASH_SIGNALS:
            raise ProbeError(path, f"the reader was stopped by signal {-proc.returncode}"
                                   f"{name}; try again", STOPPED)
        raise ProbeError(path, f"reading it crashed the reader with signal "
                               f"{-proc.returncode}{name} (corrupt file?)", UNREADABLE)
    try:
        result = json.loads(proc.stdout)
    except ValueError:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise ProbeError(path, f"the reader failed with exit code {proc.returncode}: "
                               f"{tail[0]}", UNREADABLE) from None
    if "error" in result:
        raise ProbeError(path, result["error"], result.get("kind", UNREADABLE))
    return result


def _die_with_parent() -> None:
    """In the child (Linux): be killed when sim-run dies, so that a killed sim-run leaves
    no reader behind still copying its file while the next one starts."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


# --- child side --------------------------------------------------------------------------


def _plain(value):
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return value


def _info(path: Path) -> dict:
    import netCDF4
    import numpy as np

    from datasets import schema

    reason = unusable_reason(path)
    if reason:
        return {"error": reason, "kind": UNREADABLE}
    try:
        ds = netCDF4.Dataset(path, mode="r")
    except Exception as exc:  # netCDF4/HDF5 raise OSError, RuntimeError, ...
        if locked_for_writing(path):
            return {"error": "is locked by a process writing it (a run in progress?)",
                    "kind": LOCKED}
        return {"error": f"cannot be read (truncated or corrupt file?): {exc}",
                "kind": UNREADABLE}
    try:
        attrs = {k: _plain(ds.getncattr(k)) for k in ds.ncattrs()}
        name = attrs.get("schema_name")
        if name != schema.SCHEMA_NAME:
            what = "no schema_name attribute" if name is None else f"schema_name is {name!r}"
            return {"error": f"not a chute run file: {what}", "kind": FOREIGN}
        try:
            major, _ = schema.parse_schema_version(attrs.get("schema_version"))
        except (ValueError, AttributeError):
            return {"error": f"schema_version {attrs.get('schema_version')!r} is not of the "
                             f"form MAJOR.MINOR", "kind": FOREIGN}
        if major != schema.SCHEMA_MAJOR:
            newer = "newer" if major > schema.SCHEMA_MAJOR else "older"
            return {"error": f"schema_version {attrs['schema_version']} is {newer} than this "
                             f"software ({schema.SCHEMA_MAJOR}.x)", "kind": FOREIGN}
        missing = [d for d in (schema.TIME, schema.EVENT) if d not in ds.dimensions]
        if missing or "event_kind" not in ds.variables or schema.TIME not in ds.variables:
            return {"error": f"not a complete run file: lacks {missing or 'its event log'}",
                    "kind": FOREIGN}
        ds.set_auto_mask(False)
        n = len(ds.dimensions[schema.TIME])
        time = np.asarray(ds[schema.TIME][:], dtype=float)
        return {"attrs": attrs, "n_records": n, "n_events": len(ds.dimensions[schema.EVENT]),
                "event_kinds": [int(k) for k in ds["event_kind"][:]],
                "records_ok": bool(np.all(np.isfinite(time)) and np.all(np.diff(time) > 0))}
    except Exception as exc:
        return {"error": f"cannot be read (truncated or corrupt file?): {exc}",
                "kind": UNREADABLE}
    finally:
        ds.close()


def _resume(path: Path, part: Path, n_records: int, n_events: int, run_id: str) -> dict:
    result = _info(path)
    if "error" in result:
        return result
    result["copied"] = False
    attrs = result["attrs"]
    if attrs.get("run_id") != run_id or attrs.get("run_status") == "completed":
        return result
    if n_records > result["n_records"] or n_events > result["n_events"]:
        return result
    import netCDF4
    import numpy as np

    from datasets.writer import truncated_copy

    try:
        truncated_copy(path, part, n_records=n_records, n_events=n_events)
    except Exception as exc:
        result["copy_error"] = f"{type(exc).__name__}: {exc}"
        return result
    result["copied"] = True
    problems = []
    with netCDF4.Dataset(part) as ds:
        time = np.asarray(ds["time"][:], dtype=float)
        step = np.asarray(ds["step"][:])
    if not (np.all(np.isfinite(time)) and np.all(np.diff(time) > 0)):
        problems.append("time is not finite and strictly increasing")
    if np.any(np.diff(step) < 0):
        problems.append("step decreases")
    result["copy_problems"] = problems
    result["copy_last_step"] = int(step[-1]) if step.size else None
    return result


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["info"] and len(args) == 2:
        out = _info(Path(args[1]))
    elif args[:1] == ["resume"] and len(args) == 6:
        out = _resume(Path(args[1]), Path(args[2]), int(args[3]), int(args[4]), args[5])
    else:
        print("usage: python -m sim.runfile_probe info PATH | resume PATH PART N_RECORDS "
              "N_EVENTS RUN_ID", file=sys.stderr)
        return 2
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
