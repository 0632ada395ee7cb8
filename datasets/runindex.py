"""What each run file holds, read once and remembered: the run index.

Opening a run means reading its global attributes (about 85 of them), the sizes and types
of its variables, its time and layer coordinates, and checking it against the schema; that
costs about 5 ms a file through h5py, 5 s for 1000 runs. The run index keeps the result
for every file in a small JSON file per folder of runs, so that opening the same runs again
costs a stat() a file. An entry is used only while its file's size, modification time,
inode and status-change time are unchanged; a file being written or rewritten (``--resume``,
``--extend``) is therefore read afresh. The data themselves are never cached: they are read
from the run files when a computation needs them (`datasets.stacking`).

Where: ``$CHUTE_RUN_INDEX`` (a folder; ``off`` disables the index), else
``$XDG_CACHE_HOME/chute-segregation/run-index`` (``~/.cache/...``). An index that cannot be
written (a read-only home) only costs the time it would have saved.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import tempfile
from dataclasses import dataclass, field

import h5py
import numpy as np

from datasets import h5files, schema
from datasets.fileio import locked_for_writing, unusable_reason
from datasets.validate import VALUE_CHECKED, header_problems, identity_problems

INDEX_VERSION = 2  # 2: attributes under their current names (schema.current_attrs)
ENV_VAR = "CHUTE_RUN_INDEX"
# Files to read afresh from which child processes pay (about 0.5 s to start one, against
# 10-14 ms a file).
PARALLEL_MIN = 256

LOCKED_REASON = ("is locked by a process writing it (a run in progress?); wait for it, or "
                 "read the records synced so far with the environment variable "
                 "HDF5_USE_FILE_LOCKING=FALSE")


@dataclass
class RunEntry:
    """One run file as the readers need it, without its data.

    ``error`` is set (and nothing else is meaningful) when the file cannot be used at all:
    missing, not netCDF, unreadable, locked. ``problems`` lists its schema problems
    (`datasets.validate.header_problems`); a foreign file or a newer major version has
    exactly one. ``n_records`` counts the records whose time was written (a record cut
    short by a crash is not one).
    """

    path: str
    stamp: list = field(default_factory=list)
    error: str | None = None
    attrs: dict = field(default_factory=dict)
    shapes: dict = field(default_factory=dict)
    dtypes: dict = field(default_factory=dict)
    sizes: dict = field(default_factory=dict)
    time: np.ndarray = field(default_factory=lambda: np.zeros(0))
    layer: np.ndarray = field(default_factory=lambda: np.zeros(0))
    problems: list = field(default_factory=list)

    @property
    def n_records(self) -> int:
        return int(self.time.size)

    @property
    def usable(self) -> bool:
        return self.error is None and not self.problems

    @property
    def reason(self) -> str:
        """Why the file is not usable, one sentence (with the schema problems listed)."""
        if self.error:
            return self.error
        n = len(self.problems)
        return "\n".join([f"{n} schema problem{'s' if n != 1 else ''}",
                          *(f"  - {p}" for p in self.problems)])

    # --- JSON ---------------------------------------------------------------------------

    def to_json(self) -> dict:
        return {"stamp": self.stamp, "error": self.error,
                "attrs": {k: _jsonable(v) for k, v in self.attrs.items()},
                "shapes": {k: list(v) for k, v in self.shapes.items()},
                "dtypes": {k: np.dtype(v).str if np.dtype(v).kind != "O" else "O"
                           for k, v in self.dtypes.items()},
                "sizes": self.sizes, "time": _compact(self.time), "layer": _compact(self.layer),
                "problems": self.problems}

    @classmethod
    def from_json(cls, path: str, data: dict) -> RunEntry:
        return cls(path=path, stamp=data["stamp"], error=data["error"],
                   attrs={k: np.asarray(v) if isinstance(v, list) else v
                          for k, v in data["attrs"].items()},
                   shapes={k: tuple(v) for k, v in data["shapes"].items()},
                   dtypes={k: np.dtype(v) for k, v in data["dtypes"].items()},
                   sizes=data["sizes"], time=_expand(data["time"]), layer=_expand(data["layer"]),
                   problems=list(data["problems"]))


def _compact(values: np.ndarray):
    """Evenly spaced values (records every interval, equal layers) as ``{"start", "step",
    "n"}`` when that reproduces them bit for bit, else the list: a 10,000-run index stays
    tens of megabytes, not hundreds."""
    n = int(values.size)
    if n >= 3:
        start, step = float(values[0]), float(values[1] - values[0])
        if np.array_equal(start + step * np.arange(n), values):
            return {"start": start, "step": step, "n": n}
    return values.tolist()


def _expand(data) -> np.ndarray:
    if isinstance(data, dict):
        return data["start"] + data["step"] * np.arange(int(data["n"]))
    return np.asarray(data, dtype=np.float64)


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def file_stamp(path: str | os.PathLike) -> list | None:
    """What must be unchanged for an entry to be reused; None for a missing file."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]


def read_entry(path: str | os.PathLike) -> RunEntry:
    """Read one run file's entry through h5py (never raises for a bad file: the entry's
    ``error`` or ``problems`` say what is wrong)."""
    path = os.fspath(path)
    entry = RunEntry(path=path, stamp=file_stamp(path) or [])
    reason = unusable_reason(pathlib.Path(path))
    if reason:
        entry.error = reason
        return entry
    try:
        with h5py.File(path, "r") as f:
            header = h5files.read_header(path, f)
            entry.attrs, entry.shapes, entry.sizes = header.attrs, header.shapes, header.sizes
            entry.dtypes = header.dtypes
            entry.problems = identity_problems(header.attrs)
            if entry.problems:
                return entry
            values = {n: h5files.read_values(f, n) for n in VALUE_CHECKED if n in header.shapes}
    except Exception as err:  # HDF5 raises OSError, KeyError, RuntimeError, ...
        text = str(err) or type(err).__name__
        entry.error = (LOCKED_REASON if locked_for_writing(pathlib.Path(path)) else
                       f"cannot be read (truncated or corrupt file?): {text}")
        return entry
    entry.problems = header_problems(header, values)
    entry.attrs = schema.current_attrs(header.attrs)
    entry.time = np.asarray(values.get(schema.TIME, np.zeros(0)), dtype=np.float64)
    entry.layer = np.asarray(values.get(schema.LAYER, np.zeros(0)), dtype=np.float64)
    return entry


def default_directory() -> pathlib.Path | None:
    """The index folder (see the module docstring); None when the index is off."""
    value = os.environ.get(ENV_VAR)
    if value is not None:
        return None if value.strip().lower() in ("off", "0", "") else pathlib.Path(value)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "chute-segregation" / "run-index"


class RunIndex:
    """Entries of run files, kept in one JSON file per folder of runs.

    Parameters
    ----------
    directory : path, False or None
        Where the index files live; None: `default_directory`; False: no index (every
        entry read afresh, nothing written).
    workers : int, optional
        Child processes that read many stale entries at once (default: the cores, at
        most 4; 1: read in this process).
    """

    def __init__(self, directory: str | os.PathLike | None | bool = None, *,
                 workers: int | None = None):
        self.directory = (None if directory is False else
                          default_directory() if directory is None else pathlib.Path(directory))
        self.workers = min(os.cpu_count() or 1, 4) if workers is None else int(workers)
        self._folders: dict[str, dict] = {}  # absolute folder -> {name: entry json}
        self._dirty: set[str] = set()
        self.read_afresh = 0  # entries read from their files by this index (for tests)

    def entries(self, paths) -> list[RunEntry]:
        """The entry of every path, from the index where it is current. Many files to read
        afresh (a first open of a large study) are read by `workers` child processes."""
        paths = [os.fspath(p) for p in paths]
        known = {p: self._known(p) for p in paths}
        stale = [p for p, e in known.items() if e is None]
        fresh = {}
        if len(stale) >= PARALLEL_MIN and self.workers > 1:
            fresh = {e.path: e for e in read_entries_in_children(stale, self.workers)}
        for path in stale:
            known[path] = fresh.get(path) or read_entry(path)
            self._remember(known[path])
        self.save()
        return [known[p] for p in paths]

    def entry(self, path: str | os.PathLike) -> RunEntry:
        """The entry of one path (remembered, but the index file is written by `save`)."""
        path = os.fspath(path)
        entry = self._known(path)
        if entry is None:
            entry = read_entry(path)
            self._remember(entry)
        return entry

    def _known(self, path: str) -> RunEntry | None:
        folder, name = os.path.split(os.path.abspath(path))
        stamp = file_stamp(path)
        known = self._folder(folder).get(name) if stamp else None
        if known is not None and known.get("stamp") == stamp:
            return RunEntry.from_json(path, known)
        return None

    def _remember(self, entry: RunEntry) -> None:
        self.read_afresh += 1
        folder, name = os.path.split(os.path.abspath(entry.path))
        # A lock is a passing state, and a file that changed while it was read (or is
        # gone) has nothing to remember.
        if self.directory is not None and entry.stamp and entry.error != LOCKED_REASON \
                and entry.stamp == file_stamp(entry.path):
            self._folder(folder)[name] = entry.to_json()
            self._dirty.add(folder)

    def save(self) -> None:
        """Write the index files of the folders whose entries changed (atomically)."""
        for folder in sorted(self._dirty):
            target = self._file(folder)
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=target.name, suffix=".tmp")
                with os.fdopen(fd, "w") as fh:
                    json.dump({"version": INDEX_VERSION, "folder": folder,
                               "entries": self._folders[folder]}, fh)
                os.replace(tmp, target)
            except OSError:
                pass  # a cache that cannot be written only costs time
        self._dirty.clear()

    def _file(self, folder: str) -> pathlib.Path:
        digest = hashlib.sha256(folder.encode()).hexdigest()[:20]
        return self.directory / f"{digest}.json"

    def _folder(self, folder: str) -> dict:
        if folder not in self._folders:
            entries: dict = {}
            if self.directory is not None:
                try:
                    with open(self._file(folder)) as fh:
                        data = json.load(fh)
                    if data.get("version") == INDEX_VERSION and data.get("folder") == folder:
                        entries = data["entries"]
                except (OSError, ValueError, KeyError, TypeError):
                    entries = {}
            self._folders[folder] = entries
        return self._folders[folder]


# --- reading many entries in child processes -------------------------------------------


def read_entries_in_children(paths: list[str], workers: int) -> list[RunEntry]:
    """`read_entry` of every path, shared among `workers` child processes
    (``python -m datasets.runindex``: no multiprocessing, so no re-import of the caller's
    main module). A child that fails leaves its files to be read here."""
    import subprocess
    import sys
    import tempfile

    root = str(pathlib.Path(__file__).resolve().parent.parent)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    shares = [share for share in (paths[i::workers] for i in range(workers)) if share]
    # Each child writes to a file of its own, not a pipe: children blocked on a full pipe
    # while the parent drains another's would run one after the other (measured: 1000
    # files, 2 children, 11.7 s through pipes, 6.6 s through files).
    outputs = [tempfile.TemporaryFile(mode="w+", encoding="utf-8") for _ in shares]
    procs = [subprocess.Popen([sys.executable, "-m", "datasets.runindex", *share], env=env,
                              stdout=output, stderr=subprocess.DEVNULL)
             for share, output in zip(shares, outputs)]
    out = []
    for proc, output in zip(procs, outputs):
        with output:
            if proc.wait() != 0:
                continue
            output.seek(0)
            for line in output:
                data = json.loads(line)
                out.append(RunEntry.from_json(data.pop("path"), data))
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m datasets.runindex PATH...``: one JSON entry a line (for
    `read_entries_in_children`)."""
    import sys

    for path in (sys.argv[1:] if argv is None else argv):
        print(json.dumps({"path": path, **read_entry(path).to_json()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
