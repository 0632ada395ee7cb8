"""What a sweep finds on disk: which runs are finished, which can be reused, and the status
file it keeps.

A finished run is reused (skipped where it is, hard-linked from elsewhere under the output
root) when its **reuse key** matches: the run's trajectory (`datasets.identity`: the scene
key, i.e. the physics, and the seed, or the state it started from), its length
(``protocol.steps``) and the output settings that change what the file holds
(``output.interval``, ``layer_width``, ``profile_stride``, the per-grain fields written).
Not in it: the scene's ``name``, ``parallel.threads``, the neighbour-list settings,
checkpointing. Identical scenes named differently are therefore shared.

Files are read through `datasets` (`datasets.h5files.read_header`, schema constants) in a
child process (`sim.runfile_probe.headers`): a corrupt file under the output root is
reported unreadable, and cannot hang or crash the sweep client.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
from pathlib import Path

from datasets import identity, schema
from sim.config import ConfigError, Scene, scene_from_dict
from sim.runfile_probe import headers
from sim.runfiles import RunFiles

STATUS_FILE = "sweep_status.json"

# States of a run's final path (file_states)
COMPLETE, MISSING, PARTIAL, INTERRUPTED, FAILED, STALE, UNREADABLE = (
    "complete", "missing", "partial", "interrupted", "failed", "stale", "unreadable")


def reuse_key(scene: Scene, trajectory: str | None = None) -> str:
    """The key a finished file must match to stand for a run of `scene` (module doc).
    `trajectory` (a file's, `identity.run_identity`) replaces the scene's own."""
    o = scene.output
    traj = trajectory or identity.trajectory_key(identity.scene_key(scene.to_json()),
                                                 seed=scene.seed)
    fields = [traj, scene.protocol.steps, o.interval, o.layer_width, o.profile_stride,
              list(scene.grain_fields)]
    if o.stress:  # (files written before stresses existed keep their keys)
        fields.append(["stress", o.stress_stride])
    text = json.dumps(fields)
    return hashlib.sha256(text.encode()).hexdigest()[:identity.KEY_LENGTH]


def reuse_key_of(attrs: dict) -> str | None:
    """The reuse key of a run file (its global attributes); None if it has no valid scene."""
    try:
        scene = scene_from_dict(json.loads(attrs["scene_json"]), validate=False)
    except (KeyError, TypeError, ValueError, ConfigError):
        return None
    return reuse_key(scene, identity.run_identity(attrs)["trajectory"])


def file_states(runs: list[tuple[str | os.PathLike, str | None]]) -> dict[str, tuple[str, str]]:
    """``{path: (state, detail)}`` for runs given as (final path, reuse key or None):
    "complete" | "missing" | "partial" | "interrupted" | "failed" | "stale" | "unreadable";
    a ``.part`` counts as partial. All files are read in one child process."""
    out: dict[str, tuple[str, str]] = {}
    present = []
    for path, _ in runs:
        p = os.fspath(path)
        if os.path.exists(p):
            present.append(p)
        elif RunFiles(p).part.exists():
            out[p] = (PARTIAL, "a .part file (the run was killed or is still running)")
        else:
            out[p] = (MISSING, "")
    found = headers(present) if present else {}
    for path, key in runs:
        p = os.fspath(path)
        if p in out:
            continue
        item = found[p]
        if "error" in item:
            out[p] = (UNREADABLE, item["error"])
            continue
        attrs = item["attrs"]
        if key is not None and reuse_key_of(attrs) != key:
            out[p] = (STALE, f"a run of another scene, length or output (run_id "
                             f"{attrs.get('run_id')})")
            continue
        status = str(attrs.get("run_status", ""))
        if status == schema.RUN_STATUS_COMPLETED:
            out[p] = (COMPLETE, "")
        elif status == schema.RUN_STATUS_INTERRUPTED:
            out[p] = (INTERRUPTED, status)
        elif status.startswith(schema.RUN_STATUS_FAILED_PREFIX):
            out[p] = (FAILED, status)
        else:
            out[p] = (PARTIAL, f"run_status = {status!r}")
    return out


def file_state(path: str | os.PathLike, key: str | None = None) -> tuple[str, str]:
    """`file_states` of one run."""
    return file_states([(path, key)])[os.fspath(path)]


def completed_index(root: str | os.PathLike) -> dict[str, str]:
    """reuse key -> path of every completed run file under `root` (for reuse)."""
    paths = [os.fspath(p) for p in sorted(Path(root).rglob("*.nc"))]
    index: dict[str, str] = {}
    for path, item in headers(paths).items() if paths else ():
        attrs = item.get("attrs")
        if attrs and attrs.get("run_status") == schema.RUN_STATUS_COMPLETED:
            key = reuse_key_of(attrs)
            if key:
                index.setdefault(key, path)
    return index


def link_run(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Make `dst` the finished run `src` (a hard link, or a copy where links fail), with
    its saved final state (so that --extend works on either)."""
    a, b = RunFiles(src), RunFiles(dst)
    b.out.parent.mkdir(parents=True, exist_ok=True)
    for s, d in ((a.out, b.out), (a.checkpoint, b.checkpoint)):
        with contextlib.suppress(FileNotFoundError):
            os.remove(d)
        if not s.exists():
            continue
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)


def set_aside(path: str | os.PathLike) -> None:
    """Move a final file of another run (and its saved state) aside: ``NAME.nc.stale``."""
    f = RunFiles(path)
    os.replace(f.out, f.stale)
    if f.checkpoint.exists():
        os.replace(f.checkpoint, RunFiles(f.stale).checkpoint)


def write_status(sweeps, report) -> None:
    """OUT/<sweep>/sweep_status.json: every run (and pile) of the sweep with its latest
    outcome."""
    by_path = {o.run.path: o for o in report.outcomes}
    for sw in sweeps:
        sw.out_dir.mkdir(parents=True, exist_ok=True)
        status_path = sw.out_dir / STATUS_FILE
        previous = {}
        with contextlib.suppress(Exception):
            previous = {r["path"]: r for r in json.loads(status_path.read_text())["runs"]}
        runs = []
        for run in [*sw.piles, *sw.runs]:
            o = by_path.get(run.path)
            if o is None and run in sw.piles:
                continue  # a pile not needed this time
            entry = o.to_json() if o else {**run.to_json(), "status": "not run"}
            old = previous.get(run.path)
            if o and o.status == "skipped" and old and old.get("wall_s"):
                entry["wall_s"] = old["wall_s"]  # keep the cost measured when it ran
            runs.append(entry)
        doc = {"sweep": sw.name, "description": sw.description, "spec": sw.spec_path,
               "mode": sw.mode, "figures": sw.figures, "settle_once": sw.settle_once,
               "runs": runs, "updated": time.strftime("%Y-%m-%dT%H:%M:%S")}
        tmp = status_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, status_path)
