"""Look into (and cut back) run files in a child process, so that a corrupt file that
hangs or crashes the HDF5 library cannot take sim-run or the sweep client down.

The parent side is `probe` / `run_file_info` (what a file says about itself),
`prepare_resume` (the same, and when the file fits the checkpoint, its copy cut back to
the checkpoint's records and events, `datasets.writer.truncated_copy`), `read_record`
(the per-grain state of one record, for ``--initial-state``) and `headers` (the global
attributes of many files, for the sweeps). They run

    python -m sim.runfile_probe info PATH
    python -m sim.runfile_probe resume PATH PART N_RECORDS N_EVENTS RUN_ID [completed]
    python -m sim.runfile_probe record PATH TIME|last OUT.npz
    python -m sim.runfile_probe headers            (paths as a JSON list on stdin)

which print JSON (`headers`: one line a file, as it goes). Only netCDF4 or h5py are
imported there (no xarray, no numba): a probe costs a few tenths of a second. A crash, a
hang (past the timeout) or any failure to open a file is reported as an "unreadable" file.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from dataclasses import dataclass

from datasets.fileio import locked_for_writing, unusable_reason
from sim.runfiles import PART_SUFFIX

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


@dataclass
class RunFileInfo:
    """What a run file says about itself (`run_file_info`)."""

    path: Path
    attrs: dict
    n_records: int
    n_events: int
    event_kinds: list[int]
    records_ok: bool  # time finite and strictly increasing

    @property
    def status(self) -> str:
        return str(self.attrs.get("run_status", ""))

    @classmethod
    def from_probe(cls, path, result: dict) -> RunFileInfo:
        return cls(Path(path), result["attrs"], int(result["n_records"]),
                   int(result["n_events"]), list(result["event_kinds"]),
                   bool(result["records_ok"]))


class RunFileProblem(Exception):
    """A run file that cannot serve to resume or rerun; names the file and the reason.
    ``kind``: "unreadable" (missing, empty, truncated, corrupt: it cannot be opened),
    "locked" (another process writes it) or "foreign" (not a run file, another schema)."""

    def __init__(self, path: str | os.PathLike, reason: str, kind: str = UNREADABLE):
        self.path, self.reason, self.kind = os.fspath(path), reason, kind
        super().__init__(f"{self.path}: {reason}")


def run_file_info(path: str | os.PathLike, *, timeout: float = 60) -> RunFileInfo:
    """Global attributes, record and event counts of a run file, read in a child process:
    a corrupt file that hangs or crashes the HDF5 library cannot take the caller down.
    RunFileProblem (with its ``kind``) names the file and why."""
    try:
        return RunFileInfo.from_probe(path, probe(path, timeout=timeout))
    except ProbeError as exc:
        raise RunFileProblem(exc.path, exc.reason, exc.kind) from None


# --- parent side -----------------------------------------------------------------------


def probe(path: str | os.PathLike, *, timeout: float = 60) -> dict:
    """``{"attrs", "n_records", "n_events", "event_kinds", "records_ok"}`` of a run file
    (attributes JSON-ready); ProbeError if it cannot be opened or is not a run file."""
    return _child(["info", os.fspath(path)], path, timeout)


def prepare_resume(path: str | os.PathLike, part: str | os.PathLike, *, n_records: int,
                   n_events: int, run_id: str, completed: bool = False,
                   timeout: float = 600) -> dict:
    """`probe`, and if the file belongs to run `run_id`, is not completed (unless
    `completed`: a run being extended) and holds at least `n_records` records and
    `n_events` events: its copy cut back to them written to `part` (tmp, fsync, rename).
    The result has ``"copied"`` and the copy's problems."""
    return _child(["resume", os.fspath(path), os.fspath(part), str(n_records), str(n_events),
                   run_id, *(["completed"] if completed else [])], path, timeout)


def read_record(path: str | os.PathLike, time: float | None, npz: str | os.PathLike, *,
                timeout: float = 600) -> dict:
    """The record at `time` (None: the last) of a run file: its per-grain values and the
    static ones written to `npz`; returns the file's attributes and the record's index,
    time, step and the grain fields found. ProbeError if the file cannot serve."""
    return _child(["record", os.fspath(path), "last" if time is None else repr(float(time)),
                   os.fspath(npz)], path, timeout)


def _child_env() -> dict:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return env


def _child(args: list[str], path, timeout: float) -> dict:
    env = _child_env()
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


# The reader `headers` starts (python's arguments), and how long one file may take.
HEADERS_CHILD = ("-m", "sim.runfile_probe", "headers")
HEADER_TIMEOUT_S = 30.0


def headers(paths: list[str | os.PathLike], *, timeout: float | None = None) -> dict[str, dict]:
    """Global attributes and record counts of many run files, read with h5py in one child
    process: ``{path: {"attrs", "n_records", "n_events"}}`` or ``{path: {"error",
    "kind"}}``. A file that crashes the reader, or takes longer than `timeout` seconds, is
    reported unreadable and the reader starts again with the files after it."""
    import selectors
    import time as _time

    timeout = HEADER_TIMEOUT_S if timeout is None else timeout
    todo = [os.fspath(p) for p in paths]
    out: dict[str, dict] = {}
    while todo:
        proc = subprocess.Popen([sys.executable, *HEADERS_CHILD],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True, env=_child_env(),
                                start_new_session=True, preexec_fn=_die_with_parent)
        proc.stdin.write(json.dumps(todo))
        proc.stdin.close()
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        done = 0
        deadline = _time.monotonic() + timeout
        try:
            while done < len(todo):
                if not sel.select(timeout=max(deadline - _time.monotonic(), 0)):
                    out[todo[done]] = {"error": f"reading it timed out after {timeout:g} s "
                                                f"(corrupt file?)", "kind": UNREADABLE}
                    done += 1
                    break
                line = proc.stdout.readline()
                if not line:  # the reader died on this file
                    rc = proc.wait()
                    out[todo[done]] = {"error": f"reading it crashed the reader (exit "
                                                f"status {rc}; corrupt file?)",
                                       "kind": UNREADABLE}
                    done += 1
                    break
                item = json.loads(line)
                out[item.pop("path")] = item
                done += 1
                deadline = _time.monotonic() + timeout
        finally:
            sel.close()
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            proc.stdout.close()
        todo = todo[done:]
    return out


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


def _resume(path: Path, part: Path, n_records: int, n_events: int, run_id: str,
            completed: bool = False) -> dict:
    from datasets import schema

    result = _info(path)
    if "error" in result:
        return result
    result["copied"] = False
    attrs = result["attrs"]
    # a .part is unfinished whatever its attribute says (an extension killed as it began)
    finished = (attrs.get("run_status") == schema.RUN_STATUS_COMPLETED
                and not path.name.endswith(PART_SUFFIX))
    if attrs.get("run_id") != run_id or (finished and not completed):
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


def _record(path: Path, when: str, npz: Path) -> dict:
    """The per-grain state of one record (child side of `read_record`)."""
    import h5py
    import numpy as np

    from datasets import schema
    from datasets.h5files import read_header

    result = _info(path)
    if "error" in result:
        return result
    try:
        with h5py.File(path, "r") as f:
            header = read_header(path, f)
            times = np.asarray(f[schema.TIME][:], dtype=float)
            if not times.size:
                return {"error": "holds no record", "kind": FOREIGN}
            if when == "last":
                k = times.size - 1
            else:
                t = float(when)
                k = int(np.argmin(np.abs(times - t)))
                dt = float(header.attrs.get("dt", 0.0))
                if abs(times[k] - t) > max(0.5 * dt, 1e-9 * max(1.0, abs(t))):
                    i = int(np.searchsorted(times, t))
                    near = " and ".join(f"{v:.6g}" for v in times[max(i - 1, 0):i + 1])
                    return {"error": f"has no record at t = {t:g} (its {times.size} records "
                                     f"run from t = {times[0]:.6g} to {times[-1]:.6g}; the "
                                     f"nearest {'are' if ' and ' in near else 'is'} at {near})",
                            "kind": "no_record"}
            arrays = {name: np.asarray(f[name][()]) for name in ("diameter", "species", "base_x")
                      if name in f}
            fields = [n for n in schema.GRAIN_FIELDS if n in f]
            for name in fields:
                arrays[name] = np.asarray(f[name][k, :])
            step = int(f["step"][k])
        np.savez(npz, **arrays)
    except Exception as exc:  # noqa: BLE001 - any failure: the file cannot serve
        return {"error": f"cannot be read (truncated or corrupt file?): {exc}",
                "kind": UNREADABLE}
    return {"attrs": result["attrs"], "index": k, "n_records": int(times.size),
            "time": float(times[k]), "step": step, "fields": fields}


def _headers(paths: list[str]) -> None:
    """One JSON line a file (child side of `headers`), flushed as it goes."""
    from datasets import schema
    from datasets.h5files import read_header

    for p in paths:
        item: dict = {"path": p}
        reason = unusable_reason(Path(p))
        if reason:
            item.update(error=reason, kind=UNREADABLE)
        else:
            try:
                h = read_header(p)
            except OSError as exc:
                locked = locked_for_writing(Path(p))
                item.update(error="is locked by a process writing it" if locked else
                            f"cannot be read (truncated or corrupt file?): {exc}",
                            kind=LOCKED if locked else UNREADABLE)
            else:
                attrs = {k: _plain(v) for k, v in h.attrs.items()}
                if attrs.get("schema_name") != schema.SCHEMA_NAME:
                    item.update(error="not a chute run file", kind=FOREIGN)
                else:
                    item.update(attrs=attrs, n_records=h.n_records, n_events=h.n_events)
        print(json.dumps(item), flush=True)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["info"] and len(args) == 2:
        out = _info(Path(args[1]))
    elif args[:1] == ["resume"] and len(args) in (6, 7):
        out = _resume(Path(args[1]), Path(args[2]), int(args[3]), int(args[4]), args[5],
                      completed=args[6:] == ["completed"])
    elif args[:1] == ["record"] and len(args) == 4:
        out = _record(Path(args[1]), args[2], Path(args[3]))
    elif args[:1] == ["headers"] and len(args) == 1:
        _headers(json.loads(sys.stdin.read()))
        return 0
    else:
        print("usage: python -m sim.runfile_probe info PATH | resume PATH PART N_RECORDS "
              "N_EVENTS RUN_ID [completed] | record PATH TIME|last OUT.npz | headers",
              file=sys.stderr)
        return 2
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
