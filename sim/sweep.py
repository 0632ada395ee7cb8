"""Sweeps: a base scene, a parameter grid and a number of seeds, one dask task per run.

A sweep spec is a TOML file::

    name = "beta"                      # output folder OUT/<name>/
    description = "Figs. 1-4: several inclinations"
    preset = "base"                    # built-in scene (sim-run --list-presets) ...
    scene = "my_scene.toml"            # ... and/or a scene file (relative to the spec)
    seeds = 4                          # 1..4, or an explicit list [1, 5, 9]

    [set]                              # overrides for every run (TOML dotted keys work)
    protocol.steps = 1_000_000
    output.interval = 2000

    [grid]                             # every combination of these lists is one point
    protocol.beta_deg = [16, 18, 20, 22, 24]

    [[variants]]                       # optional named variants, crossed with the grid
    name = "rot"
    set = { contact.rotation = true }

    [quick]                            # merged over the spec when run with mode="quick"
    seeds = 2
    set.protocol.steps = 20_000

Keys are those of `sim-run --set` (``section.key``, a bare unique key, or the aliases
``beta``, ``D``, ``dt``, ``g``, ``steps``). Every scene of the sweep is built and validated
before anything runs, so a typo fails at once and names the run.

Each run is written to ``OUT/<sweep>/<label>.nc`` (``label`` = variant, grid values, seed),
by `sim.simulation.Simulation`, inside a dask.distributed task (`execute_run`). A run whose
final file exists with ``run_status = "completed"`` and the same ``run_id`` (the hash of
the scene) is skipped; a completed file of the same scene anywhere else under OUT is
hard-linked instead of run again (sweeps that share runs compute them once). Anything else
(a ``.part`` left by a kill, an ``interrupted`` or ``failed`` file) is run again; a final
file of a different scene is moved aside to ``NAME.nc.stale`` first. A failed run is
reported with its reason and does not stop the others. ``OUT/<sweep>/sweep_status.json``
lists every run with its status, reason and wall time.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from sim.config import ConfigError, merge, parse_assignment, scene_from_dict
from sim.presets import preset_data

STATUS_FILE = "sweep_status.json"
SPEC_KEYS = {"name", "description", "figures", "preset", "scene", "seeds", "set", "grid",
             "variants", "quick"}
VARIANT_KEYS = {"name", "set"}
MODES = ("full", "quick")
# How often (wall seconds) a task looks whether the client asked it to stop.
CANCEL_POLL_S = 2.0


class SweepError(ValueError):
    """A sweep spec that cannot run; one line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


# ---------------------------------------------------------------------------------------
# the spec
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: plain, picklable data for the task."""

    sweep: str
    label: str
    seed: int
    params: dict              # the grid values and variant of this run, for tables
    scene: dict               # plain scene data (validated)
    run_id: str
    path: str                 # final output file

    def to_json(self) -> dict:
        return {"sweep": self.sweep, "label": self.label, "seed": self.seed,
                "params": self.params, "run_id": self.run_id, "path": self.path}


@dataclass
class Sweep:
    name: str
    description: str
    spec_path: str
    mode: str
    out_dir: Path
    runs: list[RunSpec] = field(default_factory=list)
    figures: list = field(default_factory=list)


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    """Nested tables -> {"a.b.c": leaf}; a leaf is anything that is not a table."""
    if not isinstance(data, dict):
        return {prefix: data}
    out: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _nested(key: str, value: Any) -> dict:
    """A ``--set`` key (dotted, bare or alias) and a value -> nested scene data."""
    if key in ("name", "seed"):
        return {key: value}
    shape = parse_assignment(f"{key}=0")  # resolves aliases and bare keys, or raises
    cur, path = shape, []
    while isinstance(cur, dict):
        (k, cur), = cur.items()
        path.append(k)
    out: dict = {}
    node = out
    for k in path[:-1]:
        node = node.setdefault(k, {})
    node[path[-1]] = value
    if path[0] != "grains" or path[-1] != "explicit":
        scene_from_dict(out, validate=False)  # unknown keys and wrong types raise here
    return out


def _overrides(table: Any, where: str, problems: list[str]) -> dict:
    if table is None:
        return {}
    if not isinstance(table, dict):
        problems.append(f"{where} must be a table of scene keys, got {table!r}")
        return {}
    data: dict = {}
    for key, value in _flatten(table).items():
        try:
            data = merge(data, _nested(key, value))
        except ConfigError as exc:
            problems += [f"{where}: {p}" for p in exc.problems]
    return data


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v).replace("/", "-").replace(" ", "")


def _seeds(value: Any, problems: list[str]) -> list[int]:
    if isinstance(value, bool):
        problems.append(f"seeds = {value!r} must be a count or a list of integers")
        return []
    if isinstance(value, int):
        if value < 1:
            problems.append(f"seeds = {value} must be at least 1")
        return list(range(1, value + 1))
    if isinstance(value, list) and value and all(isinstance(s, int) and not isinstance(s, bool)
                                                 and s >= 0 for s in value):
        if len(set(value)) != len(value):
            problems.append(f"seeds = {value} repeats a seed")
        return list(value)
    problems.append(f"seeds = {value!r} must be a count or a non-empty list of integers >= 0")
    return []


def load_spec_data(path: str | os.PathLike) -> dict:
    from sim.config import ConfigError, load_toml

    try:
        return load_toml(path, "sweep spec")
    except ConfigError as exc:
        raise SweepError(exc.problems) from None


def load_sweep(spec: str | os.PathLike | dict, out: str | os.PathLike, *, mode: str = "full",
               base_dir: str | os.PathLike | None = None, extra_set: dict | None = None,
               seeds: int | list[int] | None = None) -> Sweep:
    """Expand a spec (file or plain data) into its runs; every scene validated.

    `extra_set` ({"section.key": value}, applied last to every run) and `seeds` replace
    what the spec says (for smoke tests of whole pipelines).

    Raises
    ------
    SweepError
        Listing every problem (unknown keys, bad grid, scenes that do not validate).
    """
    if seeds is not None or extra_set:
        data = dict(spec) if isinstance(spec, dict) else load_spec_data(spec)
        if base_dir is None and not isinstance(spec, dict):
            base_dir = Path(spec).parent
        if mode == "quick" and isinstance(data.get("quick"), dict):
            data = merge({k: v for k, v in data.items() if k != "quick"}, data["quick"])
            mode_label = "quick"
        else:
            mode_label = mode
        if seeds is not None:
            data["seeds"] = seeds
        if extra_set:
            data["set"] = merge(data.get("set") or {}, {k: v for k, v in extra_set.items()})
        sw = load_sweep(data, out, mode="full", base_dir=base_dir)
        sw.mode = mode_label + "+overrides"
        sw.spec_path = "" if isinstance(spec, dict) else os.fspath(spec)
        return sw
    if mode not in MODES:
        raise SweepError([f'mode = "{mode}" must be one of {", ".join(MODES)}'])
    spec_path = ""
    if isinstance(spec, dict):
        data = dict(spec)
        base_dir = Path(base_dir or ".")
    else:
        spec_path = os.fspath(spec)
        data = load_spec_data(spec)
        base_dir = Path(base_dir or Path(spec).parent)
    problems: list[str] = []
    for key in data:
        if key not in SPEC_KEYS:
            import difflib
            close = difflib.get_close_matches(key, sorted(SPEC_KEYS), n=1)
            problems.append(f'unknown sweep key "{key}"'
                            + (f'; did you mean "{close[0]}"?' if close else
                               f"; allowed: {', '.join(sorted(SPEC_KEYS))}"))
    if mode == "quick" and isinstance(data.get("quick"), dict):
        quick = data["quick"]
        bad = [k for k in quick if k not in SPEC_KEYS - {"quick", "name"}]
        problems += [f'unknown key "quick.{k}"' for k in bad]
        data = merge({k: v for k, v in data.items() if k != "quick"}, quick)
    name = data.get("name")
    if not isinstance(name, str) or not name or "/" in name:
        problems.append(f"name = {name!r} must be a non-empty string without '/'")
        name = "sweep"
    # the base scene
    base: dict = {}
    try:
        if data.get("preset") or not data.get("scene"):
            base = preset_data(data.get("preset", "base"))
        if data.get("scene"):
            from sim.config import load_scene_data
            base = merge(base, load_scene_data(base_dir / data["scene"]))
    except ConfigError as exc:
        problems += exc.problems
    common = _overrides(data.get("set"), "set", problems)
    seeds = _seeds(data.get("seeds", 1), problems)
    # grid axes
    axes: list[tuple[str, str, list]] = []  # (key, short name, values)
    grid = data.get("grid") or {}
    if not isinstance(grid, dict):
        problems.append(f"grid must be a table of lists, got {grid!r}")
        grid = {}
    for key, values in _flatten(grid).items():
        if not isinstance(values, list) or not values:
            problems.append(f"grid.{key} must be a non-empty list of values, got {values!r}")
            continue
        try:
            _nested(key, values[0])
        except ConfigError as exc:
            problems += [f"grid: {p}" for p in exc.problems]
            continue
        axes.append((key, key.split(".")[-1], values))
    variants = data.get("variants") or [{"name": "", "set": {}}]
    if not isinstance(variants, list):
        problems.append("variants must be an array of tables [[variants]]")
        variants = [{"name": "", "set": {}}]
    vdata = []
    for k, v in enumerate(variants):
        if not isinstance(v, dict):
            problems.append(f"variants[{k}] must be a table with name and set")
            continue
        for bad in set(v) - VARIANT_KEYS:
            problems.append(f'unknown key "variants[{k}].{bad}"; allowed: name, set')
        vname = str(v.get("name", f"v{k}"))
        vdata.append((vname, _overrides(v.get("set"), f"variants[{k}].set", problems)))
    names = [n for n, _ in vdata]
    if len(set(names)) != len(names):
        problems.append(f"variant names {names} must be distinct")
    if problems:
        raise SweepError(problems)

    out_dir = Path(out) / name
    sweep = Sweep(name=name, description=str(data.get("description", "")),
                  spec_path=spec_path, mode=mode, out_dir=out_dir,
                  figures=list(data.get("figures", [])))
    from sim.simulation import run_id as scene_run_id

    labels: set[str] = set()
    for (vname, vset), point in itertools.product(vdata, itertools.product(*[a[2] for a in axes])):
        for seed in seeds:
            scene = merge(merge(base, common), vset)
            params: dict[str, Any] = {"variant": vname} if vname else {}
            for (key, short, _), value in zip(axes, point):
                scene = merge(scene, _nested(key, value))
                params[short] = value
            scene = merge(scene, {"seed": seed})
            parts = ([vname] if vname else []) + [f"{s}{_fmt(v)}" for (_, s, _), v in
                                                 zip(axes, point)] + [f"s{seed}"]
            label = "_".join(parts)
            if label in labels:
                problems.append(f"two runs would share the label {label}")
            labels.add(label)
            try:
                sc = scene_from_dict(scene)
            except ConfigError as exc:
                problems += [f"run {label}: {p}" for p in exc.problems]
                continue
            sweep.runs.append(RunSpec(sweep=name, label=label, seed=seed, params=params,
                                      scene=sc.to_dict(), run_id=scene_run_id(sc),
                                      path=os.fspath(out_dir / f"{label}.nc")))
    if problems:
        raise SweepError(problems)
    return sweep


# ---------------------------------------------------------------------------------------
# what is on disk
# ---------------------------------------------------------------------------------------

def file_state(path: str | os.PathLike, run_id: str | None = None) -> tuple[str, str]:
    """("complete" | "missing" | "partial" | "interrupted" | "failed" | "stale" | "unreadable",
    detail) for a run's final path (its ``.part`` counts as partial)."""
    path = Path(path)
    if not path.exists():
        if Path(str(path) + ".part").exists():
            return "partial", "a .part file (the run was killed or is still running)"
        return "missing", ""
    try:
        import netCDF4

        with netCDF4.Dataset(path) as ds:
            status = str(getattr(ds, "run_status", ""))
            rid = str(getattr(ds, "run_id", ""))
    except Exception as exc:  # noqa: BLE001 - anything unreadable is rerun
        return "unreadable", f"{type(exc).__name__}: {exc}"
    if run_id is not None and rid != run_id:
        return "stale", f"holds run_id {rid}, expected {run_id} (a different scene)"
    if status == "completed":
        return "complete", ""
    if status == "interrupted":
        return "interrupted", status
    if status.startswith("failed"):
        return "failed", status
    return "partial", f"run_status = {status!r}"


def completed_index(root: str | os.PathLike) -> dict[str, str]:
    """run_id -> path of every completed run file under `root` (for reuse across sweeps)."""
    import netCDF4

    index: dict[str, str] = {}
    for p in sorted(Path(root).rglob("*.nc")):
        try:
            with netCDF4.Dataset(p) as ds:
                if str(getattr(ds, "run_status", "")) == "completed":
                    index.setdefault(str(ds.run_id), os.fspath(p))
        except Exception:  # noqa: BLE001
            continue
    return index


# ---------------------------------------------------------------------------------------
# the task (runs on a dask worker)
# ---------------------------------------------------------------------------------------

def execute_run(run: RunSpec, cancel_name: str | None = None) -> dict:
    """Run one scene into its file. Never raises for a failed run: returns its reason."""
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    start = time.perf_counter()
    result = {"label": run.label, "path": run.path, "run_id": run.run_id, "status": "failed",
              "reason": "", "wall_s": math.nan, "host": os.uname().nodename}
    try:
        from sim.config import scene_from_dict as _build
        from sim.simulation import Simulation

        scene = _build(run.scene)
        out = Path(run.path)
        out.parent.mkdir(parents=True, exist_ok=True)
        state, _ = file_state(out)
        if state == "complete" and file_state(out, run.run_id)[0] == "complete":
            result.update(status="completed", reason="already complete")
            return result
        holder: dict = {}
        check = _cancel_check(cancel_name, holder)
        command = f"sim-sweep task {run.label}"
        sim = _resumable(out, run, check, command)
        if sim is not None:
            result["resumed"] = True
        else:
            sim = Simulation(scene, out, overwrite=True, command_line=command, progress=check)
        holder["sim"] = sim
        sim.run()
        result.update(status="completed")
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
    None when there is none of the same scene; then the run starts from step 0."""
    from sim.simulation import run_id as scene_run_id

    if not Path(str(out) + ".ckpt").exists():
        return None
    try:
        from sim.simulation import Simulation

        sim = Simulation.resume(out, progress=progress, command_line=command)
    except Exception:  # noqa: BLE001 - no usable checkpoint (or no resume support): rerun
        return None
    if scene_run_id(sim.scene) != run.run_id:
        return None
    return sim


def _cancel_check(cancel_name: str | None, holder: dict) -> Callable[[int, int], None] | None:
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

    def check(step: int, total: int) -> None:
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


# ---------------------------------------------------------------------------------------
# the client
# ---------------------------------------------------------------------------------------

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

    def count(self, *statuses: str) -> int:
        return sum(o.status in statuses for o in self.outcomes)

    @property
    def failed(self) -> list[RunOutcome]:
        return [o for o in self.outcomes if o.status in ("failed", "interrupted")]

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
    worker processes (one per core by default) that is closed afterwards."""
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
    if "NUMBA_CACHE_DIR" in os.environ:
        env["NUMBA_CACHE_DIR"] = os.environ["NUMBA_CACHE_DIR"]
    cluster = LocalCluster(n_workers=n_workers or default_workers(), threads_per_worker=1,
                           processes=True, host="127.0.0.1", dashboard_address=":0",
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
    """Split the runs into those to do and those already done (skipped or linked)."""
    todo: list[RunSpec] = []
    done: list[RunOutcome] = []
    index = completed_index(out_root) if (reuse and out_root and Path(out_root).exists()) else {}
    for sw in sweeps:
        for run in sw.runs:
            state, detail = file_state(run.path, run.run_id)
            if state == "complete":
                done.append(RunOutcome(run, "skipped", "already complete"))
                continue
            if state == "stale":
                os.replace(run.path, run.path + ".stale")
            src = index.get(run.run_id)
            if src and Path(src).resolve() != Path(run.path).resolve() and state in (
                    "missing", "stale", "unreadable", "failed", "interrupted"):
                Path(run.path).parent.mkdir(parents=True, exist_ok=True)
                with contextlib.suppress(FileNotFoundError):
                    os.remove(run.path)
                try:
                    os.link(src, run.path)
                except OSError:
                    import shutil
                    shutil.copy2(src, run.path)
                done.append(RunOutcome(run, "linked", f"same scene as {src}"))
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
    # Runs of the same scene within this call are computed once and linked.
    primary: dict[str, RunSpec] = {}
    followers: dict[str, list[RunSpec]] = {}
    for run in todo:
        if run.run_id in primary:
            followers.setdefault(run.run_id, []).append(run)
        else:
            primary[run.run_id] = run
    total = len(todo) + len(outcomes)
    skipped = len(outcomes)
    display = _Display(total, progress, stream)
    for o in outcomes:
        if o.status == "linked":
            display.message(f"sim-sweep: {o.run.sweep}/{o.run.label}: {o.reason}")
    n_used = 0
    if primary:
        with dask_client(scheduler, n_workers) as client:
            n_used = sum(w.get("nthreads", 1) for w in
                         client.scheduler_info().get("workers", {}).values())
            import uuid

            from distributed import Event, wait

            cancel_name = f"sim-sweep-stop-{uuid.uuid4().hex}"
            cancel = Event(cancel_name, client=client)
            futures = {client.submit(execute_run, run, cancel_name, pure=False,
                                     key=f"{run.sweep}/{run.label}-{uuid.uuid4().hex[:8]}"): run
                       for run in primary.values()}
            pending = set(futures)
            failed = 0
            try:
                while pending:
                    finished, pending = _wait_some(wait, pending)
                    for fut in finished:
                        run = futures[fut]
                        outcome = _outcome(fut, run)
                        outcomes.append(outcome)
                        for other in followers.get(run.run_id, []):
                            outcomes.append(_follow(outcome, other))
                        if outcome.status != "completed":
                            failed += 1 + len(followers.get(run.run_id, []))
                            display.message(f"sim-sweep: FAILED {run.sweep}/{run.label}: "
                                            f"{outcome.reason.splitlines()[-1] if outcome.reason else '?'}")
                    done = sum(o.status in ("completed", "skipped", "linked") for o in outcomes)
                    display.update(done, _running(client, pending), failed, skipped)
            except KeyboardInterrupt:
                display.message("sim-sweep: stopping: runs in progress are marked interrupted")
                with contextlib.suppress(Exception):
                    cancel.set()  # each task stops at its next record, file "interrupted"
                    _wait_some(wait, pending, timeout=60.0)
                raise
            done = sum(o.status in ("completed", "skipped", "linked") for o in outcomes)
            display.update(done, 0, failed, skipped, force=True)
            display.close()
    else:
        display.update(total, 0, 0, skipped, force=True)
        display.close()
    report = SweepReport(outcomes, time.perf_counter() - start, n_used)
    write_status(sweeps, report)
    return report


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
    if outcome.status != "completed":
        return RunOutcome(other, outcome.status, f"same scene as {outcome.run.path}: "
                                                 f"{outcome.reason}")
    Path(other.path).parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        os.remove(other.path)
    try:
        os.link(outcome.run.path, other.path)
    except OSError:
        import shutil
        shutil.copy2(outcome.run.path, other.path)
    return RunOutcome(other, "linked", f"same scene as {outcome.run.path}")


def write_status(sweeps: list[Sweep], report: SweepReport) -> None:
    """OUT/<sweep>/sweep_status.json: every run of the sweep with its latest outcome."""
    by_path = {o.run.path: o for o in report.outcomes}
    for sw in sweeps:
        sw.out_dir.mkdir(parents=True, exist_ok=True)
        status_path = sw.out_dir / STATUS_FILE
        previous = {}
        with contextlib.suppress(Exception):
            previous = {r["path"]: r for r in json.loads(status_path.read_text())["runs"]}
        runs = []
        for run in sw.runs:
            o = by_path.get(run.path)
            entry = o.to_json() if o else {**run.to_json(), "status": "not run"}
            old = previous.get(run.path)
            if o and o.status == "skipped" and old and old.get("wall_s"):
                entry["wall_s"] = old["wall_s"]  # keep the cost measured when it ran
            runs.append(entry)
        doc = {"sweep": sw.name, "description": sw.description, "spec": sw.spec_path,
               "mode": sw.mode, "figures": sw.figures, "runs": runs,
               "updated": time.strftime("%Y-%m-%dT%H:%M:%S")}
        tmp = status_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, status_path)
