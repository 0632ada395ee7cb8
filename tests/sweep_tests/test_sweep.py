"""Sweeps: spec expansion, resume, failure isolation, interrupt + restart, external scheduler.

Tiny scenes (tens of grains, ~1e3 steps) keep the whole module well under a minute.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.sweep import SweepError, execute_run, file_state, load_sweep, plan, run_sweeps

TINY = {
    "grains": {"n_small": 60, "n_large": 2},
    "chute": {"length": 12.0, "height": 30.0},
    "protocol": {"settle_steps": 300, "steps": 600},
    "output": {"interval": 100, "grain_fields": ["y"]},
}


def tiny_spec(name="tiny", seeds=2, grid=None, variants=None, **extra):
    spec = {"name": name, "preset": "base", "seeds": seeds, "set": TINY,
            "grid": grid if grid is not None else {"beta": [20.0, 24.0]}}
    if variants is not None:
        spec["variants"] = variants
    spec.update(extra)
    return spec


def write_toml(path: Path, spec: dict) -> Path:
    """Just enough TOML for the specs of these tests."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return repr(v)

    lines = []
    for k, v in spec.items():
        if not isinstance(v, (dict, list)) or (isinstance(v, list) and v and
                                               not isinstance(v[0], dict)):
            lines.append(f"{k} = {value(v)}")
    for k, v in spec.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            for kk, vv in v.items():
                lines.append(f"{kk} = {value(vv)}")
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines.append(f"[[{k}]]")
                for kk, vv in item.items():
                    lines.append(f"{kk} = {value(vv)}")
    path.write_text("\n".join(lines) + "\n")
    return path


# --- spec expansion -------------------------------------------------------------------------

def test_spec_expands_grid_variants_and_seeds(tmp_path):
    spec = tiny_spec(variants=[{"name": "rot"},
                               {"name": "norot", "set": {"contact": {"rotation": False}}}])
    sw = load_sweep(spec, tmp_path)
    labels = [r.label for r in sw.runs]
    assert len(labels) == 2 * 2 * 2
    assert "rot_beta20_s1" in labels and "norot_beta24_s2" in labels
    run = next(r for r in sw.runs if r.label == "norot_beta24_s2")
    assert run.scene["contact"]["rotation"] is False
    assert run.scene["protocol"]["beta_deg"] == 24.0 and run.scene["seed"] == 2
    assert run.path == os.fspath(tmp_path / "tiny" / "norot_beta24_s2.nc")
    assert len({r.key for r in sw.runs}) == len(sw.runs)


def test_quick_mode_merges_the_quick_table(tmp_path):
    spec = tiny_spec(quick={"seeds": 1, "grid": {"beta": [22.0]},
                            "set": {"protocol": {"steps": 200}}})
    full = load_sweep(spec, tmp_path)
    quick = load_sweep(spec, tmp_path, mode="quick")
    assert len(full.runs) == 4 and len(quick.runs) == 1
    assert quick.runs[0].scene["protocol"]["steps"] == 200
    assert quick.runs[0].scene["grains"]["n_small"] == 60  # the rest of `set` stays


def test_bad_specs_name_every_problem(tmp_path):
    spec = tiny_spec(grid={"beta": [20.0, 95.0], "contact.gama_n": [1.0]}, sedes=3)
    with pytest.raises(SweepError) as err:
        load_sweep(spec, tmp_path)
    text = str(err.value)
    assert 'unknown sweep key "sedes"' in text
    assert "gama_n" in text and 'did you mean "contact.gamma_n"' in text
    spec = tiny_spec(grid={"beta": [20.0, 95.0]})
    with pytest.raises(SweepError, match=r"run beta95_s1: protocol.beta_deg = 95.0 is out"):
        load_sweep(spec, tmp_path)


def test_bundled_specs_expand(tmp_path):
    root = Path(__file__).resolve().parents[2] / "sweeps"
    specs = sorted(root.glob("*.toml"))
    assert specs, "no sweep specs in sweeps/"
    for spec in specs:
        for mode in ("full", "quick"):
            sw = load_sweep(spec, tmp_path, mode=mode)
            assert sw.runs, spec


# --- running: resume and failure isolation ----------------------------------------------------

def test_resume_skips_finished_runs_and_isolates_failures(tmp_path):
    # "bad": the grains cannot be placed below a 2-high top wall -> ValueError in the task
    spec = tiny_spec(variants=[{"name": "ok"}, {"name": "bad",
                                                "set": {"chute": {"height": 2.0}}}])
    sw = load_sweep(spec, tmp_path)
    report = run_sweeps([sw], n_workers=2, progress=False, out_root=tmp_path)
    by = {o.run.label: o for o in report.outcomes if o.run.role == "run"}
    assert len(by) == 8
    piles = {o.run.label: o.status for o in report.outcomes if o.run.role == "pile"}
    assert piles == {"pile_ok_s1": "completed", "pile_ok_s2": "completed",
                     "pile_bad_s1": "failed", "pile_bad_s2": "failed"}
    for label, o in by.items():
        if label.startswith("ok"):
            assert o.status == "completed", (label, o.reason)
            assert file_state(o.run.path, o.run.key)[0] == "complete"
        else:
            assert o.status == "failed"
            assert "chute.height" in o.reason and "ValueError" in o.reason
    status = json.loads((tmp_path / "tiny" / "sweep_status.json").read_text())
    assert {r["status"] for r in status["runs"]} == {"completed", "failed"}
    stamps = {p: os.stat(p).st_mtime_ns for p in (tmp_path / "tiny").glob("ok_*.nc")}

    again = run_sweeps([load_sweep(spec, tmp_path)], n_workers=2, progress=False,
                       out_root=tmp_path)
    by = {o.run.label: o.status for o in again.outcomes if o.run.role == "run"}
    assert all(by[k] == "skipped" for k in by if k.startswith("ok"))
    assert all(by[k] == "failed" for k in by if k.startswith("bad"))  # retried, fails again
    assert stamps == {p: os.stat(p).st_mtime_ns for p in (tmp_path / "tiny").glob("ok_*.nc")}


def test_same_scene_in_two_sweeps_runs_once(tmp_path):
    a = load_sweep(tiny_spec(name="a", seeds=1, grid={"beta": [20.0]}), tmp_path)
    b = load_sweep(tiny_spec(name="b", seeds=1, grid={"beta": [20.0, 22.0]}), tmp_path)
    report = run_sweeps([a, b], n_workers=2, progress=False, out_root=tmp_path)
    status = {(o.run.sweep, o.run.label): o.status for o in report.outcomes}
    assert status[("a", "beta20_s1")] == "completed"
    assert status[("b", "beta20_s1")] == "linked"
    assert status[("b", "beta22_s1")] == "completed"
    assert os.path.samefile(tmp_path / "a" / "beta20_s1.nc", tmp_path / "b" / "beta20_s1.nc")


def test_stale_file_of_another_scene_is_moved_aside(tmp_path):
    sw = load_sweep(tiny_spec(seeds=1, grid={"beta": [20.0]}), tmp_path)
    assert execute_run(sw.runs[0])["status"] == "completed"  # in-process, no cluster
    assert plan([sw])[0] == []                                # complete: nothing to do
    changed = load_sweep(tiny_spec(seeds=1, grid={"beta": [20.0]},
                                   set={**TINY, "protocol": {"settle_steps": 300,
                                                             "steps": 400}}), tmp_path)
    path = changed.runs[0].path
    assert file_state(path, changed.runs[0].key)[0] == "stale"
    todo, done = plan([changed], reuse=False)
    assert [r.label for r in todo] == ["beta20_s1"] and not done
    assert Path(path + ".stale").exists() and not Path(path).exists()


# --- the command line: interrupt and restart ------------------------------------------------

def _env():
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", str(Path(__file__).resolve().parents[2] / ".numba_cache"))
    return env


@contextlib.contextmanager
def _sigint_deliverable():
    """SIGINT handled (not ignored) and not blocked in this process while a child starts:
    the child inherits an ignored or blocked SIGINT, and the interrupt test needs its own
    SIGINT to arrive. Yields what this process had, for the failure message."""
    handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    try:
        yield {"handler": handler, "blocked": sorted(mask)}
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        signal.signal(signal.SIGINT, handler)


def test_cli_interrupt_then_restart_finishes_without_redoing(tmp_path):
    """Deterministic (sim.faults): the long runs hold at step 1000 until they are asked to
    stop, and the client interrupts itself (SIGINT) once the second run has finished, so
    that some runs are complete and the others in progress or not started, every time.
    Three workers: the long runs are handed out first (longest first) and hold two of them,
    the short ones run one after the other on the third."""
    spec = tiny_spec(name="intr", seeds=2, grid={"beta": [22.0]}, settle_once=False,
                     variants=[{"name": "short", "set": {"protocol": {"steps": 200}}},
                               {"name": "long", "set": {"protocol": {"steps": 2000}}}])
    path = write_toml(tmp_path / "intr.toml", spec)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sim.sweep_cli", str(path), "--out", str(out),
           "--workers", "3"]
    with _sigint_deliverable() as before:
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={
                **_env(), "CHUTE_FAULT": "step@1000:HOLD,sweep-outcome@2:INT"})
        except subprocess.TimeoutExpired as exc:
            pytest.fail(f"the sweep did not stop within 300 s (SIGINT in the test's process: "
                        f"{before}); its stderr: {exc.stderr}")
    assert res.returncode == 130, res.stderr
    assert "interrupted" in res.stderr
    sweep = load_sweep(path, out)
    states = {r.label: file_state(r.path, r.key)[0] for r in sweep.runs}
    short = {k: v for k, v in states.items() if k.startswith("short")}
    long = {k: v for k, v in states.items() if k.startswith("long")}
    assert set(short.values()) == {"complete"}, states
    assert "complete" not in long.values(), states  # they held until the stop
    assert set(long.values()) <= {"interrupted", "missing"}, states
    assert "interrupted" in long.values(), states
    done_before = {r.path: (os.stat(r.path).st_ino, os.stat(r.path).st_mtime_ns)
                   for r in sweep.runs if states[r.label] == "complete"}

    again = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stderr
    assert f"{len(done_before)} already complete" in again.stderr
    for r in sweep.runs:
        assert file_state(r.path, r.key)[0] == "complete"
    for p, (ino, mtime) in done_before.items():  # not redone: same file, untouched
        assert (os.stat(p).st_ino, os.stat(p).st_mtime_ns) == (ino, mtime)
    status = json.loads((out / "intr" / "sweep_status.json").read_text())
    resumed = [r for r in status["runs"] if r["label"].startswith("long")]
    assert all(r["status"] == "completed" for r in resumed)


class _Scheduler:
    """Just enough of a dask client for the sweep loop: two worker threads, tasks that
    finish one at a time, oldest first, and a count of the tasks it holds at once."""

    def __init__(self, threads=2):
        self.threads, self.held, self.most_held, self.order = threads, [], 0, []

    def nthreads(self):
        return {f"w{k}": 1 for k in range(self.threads)}

    def submit(self, fn, run, *args, **kwargs):
        fut = _Task(run)
        self.held.append(fut)
        self.order.append(run.label)
        self.most_held = max(self.most_held, len(self.held))
        return fut

    def wait(self, futures, timeout=None, return_when=None):
        done = self.held.pop(0)
        done.status = "finished"
        return {done}, set(futures) - {done}

    def scheduler_info(self):
        return {"workers": {}}

    def processing(self):
        return {}


class _Task:
    def __init__(self, run):
        self.run, self.status, self.key = run, "pending", run.label

    def result(self):
        return {"status": "completed", "wall_s": 1.0}


def test_the_scheduler_never_holds_more_runs_than_worker_threads(tmp_path, monkeypatch):
    import distributed

    from sim.sweep import runner

    sw = load_sweep(tiny_spec(seeds=3), tmp_path)  # 2 slopes x 3 seeds, from 3 piles
    todo, _ = plan([sw], tmp_path)
    fake = _Scheduler(threads=2)
    monkeypatch.setattr(distributed, "wait", fake.wait)
    monkeypatch.setattr(distributed, "Event", lambda *a, **k: None)
    outcomes = []
    runner._execute(fake, {r.key: r for r in todo}, {}, outcomes,
                    runner._Display(len(todo), False), 0)
    assert sorted(o.run.label for o in outcomes) == sorted(r.label for r in todo)
    assert fake.most_held == 2
    piles = [k for k, label in enumerate(fake.order) if label.startswith("pile")]
    assert piles == list(range(len(piles)))  # the piles are handed out first


def test_the_longest_runs_are_handed_out_first(tmp_path, monkeypatch):
    import distributed

    from sim.sweep import runner

    spec = tiny_spec(seeds=1, grid={"beta": [22.0]}, settle_once=False,
                     variants=[{"name": f"n{n}", "set": {"protocol": {"steps": n}}}
                               for n in (200, 800, 400)])
    todo, _ = plan([load_sweep(spec, tmp_path)], tmp_path)
    fake = _Scheduler(threads=1)
    monkeypatch.setattr(distributed, "wait", fake.wait)
    monkeypatch.setattr(distributed, "Event", lambda *a, **k: None)
    runner._execute(fake, {r.key: r for r in todo}, {}, [], runner._Display(3, False), 0)
    assert [label.split("_")[0] for label in fake.order] == ["n800", "n400", "n200"]


def test_steps_computed_count_a_settle_once_only(tmp_path):
    spec = tiny_spec(seeds=1, grid={"beta": [22.0, 24.0]}, settle_once=True)
    sw = load_sweep(spec, tmp_path)
    (pile,), run = sw.piles, sw.runs[0]  # one pile, tilted to both slopes
    p = run.scene["protocol"]
    assert pile.steps_computed() == pile.scene["protocol"]["settle_steps"]
    assert run.pile and run.steps_computed() == p["steps"]  # starts from the settled pile
    assert run.steps_computed(from_pile=False) == p["steps"] + p["settle_steps"]


def test_cli_bad_spec_exit_2(tmp_path):
    path = write_toml(tmp_path / "bad.toml", tiny_spec(grid={"beta": [99.0]}))
    res = subprocess.run([sys.executable, "-m", "sim.sweep_cli", str(path), "--out",
                          str(tmp_path)], env=_env(), capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    assert "beta_deg = 99.0 is out of range" in res.stderr


# --- an external scheduler ------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=15)


def test_sweep_on_a_separately_started_scheduler(tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = _env()
    logs = [open(tmp_path / f"{n}.log", "w") for n in ("scheduler", "worker0", "worker1")]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                               "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard", "--no-show"],
                              env=env, stdout=logs[0], stderr=subprocess.STDOUT)]
    try:
        from distributed import Client

        deadline = time.monotonic() + 30
        while True:  # wait for the scheduler to listen
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if time.monotonic() > deadline or procs[0].poll() is not None:
                    pytest.fail("dask scheduler did not start: "
                                + (tmp_path / "scheduler.log").read_text())
                time.sleep(0.2)
        for k in (1, 2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address,
                 "--nthreads", "1", "--nworkers", "1", "--host", "127.0.0.1",
                 "--no-dashboard", "--name", f"w{k}"],
                env=env, stdout=logs[k], stderr=subprocess.STDOUT))
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        spec = tiny_spec(name="ext", seeds=2, grid={"beta": [20.0]},
                         variants=[{"name": "ok"}, {"name": "bad",
                                                    "set": {"chute": {"height": 2.0}}}])
        path = write_toml(tmp_path / "ext.toml", spec)
        res = subprocess.run([sys.executable, "-m", "sim.sweep_cli", str(path), "--out",
                              str(tmp_path / "out"), "--scheduler", address],
                             env=env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 1, res.stderr  # the bad runs fail, the others finish
        assert "2 run, 0 already complete" in res.stderr and "2 failed" in res.stderr
        status = json.loads((tmp_path / "out" / "ext" / "sweep_status.json").read_text())
        hosts = {r["label"]: r["status"] for r in status["runs"]}
        assert hosts == {"ok_beta20_s1": "completed", "ok_beta20_s2": "completed",
                         "bad_beta20_s1": "failed", "bad_beta20_s2": "failed"}
        again = subprocess.run([sys.executable, "-m", "sim.sweep_cli", str(path), "--out",
                                str(tmp_path / "out"), "--scheduler", address],
                               env=env, capture_output=True, text=True, timeout=120)
        assert "0 run, 2 already complete" in again.stderr
    finally:
        for proc in reversed(procs):
            _stop(proc)
        for f in logs:
            f.close()


# --- what a finished run is reused for ---------------------------------------------------------

def test_the_reuse_key_covers_physics_seed_length_and_output_not_names_or_threads():
    from sim.config import merge, scene_from_dict
    from sim.sweep import reuse_key

    base = merge(tiny_spec()["set"], {"seed": 1})
    key = reuse_key(scene_from_dict(base))
    same = [{"name": "renamed"}, {"parallel": {"threads": 2}},
            {"neighbor": {"skin": 0.4, "sort_interval": 0}}]
    for change in same:
        assert reuse_key(scene_from_dict(merge(base, change))) == key, change
    other = [{"seed": 2}, {"protocol": {"steps": 700}}, {"protocol": {"beta_deg": 21.0}},
             {"contact": {"mu": 0.4}}, {"output": {"interval": 50}},
             {"output": {"layer_width": 2.0}}, {"output": {"profile_stride": 2}},
             {"output": {"grain_fields": ["x", "y"]}}]
    for change in other:
        assert reuse_key(scene_from_dict(merge(base, change))) != key, change


def test_identical_scenes_named_differently_are_shared(tmp_path):
    a = load_sweep(tiny_spec(name="a", seeds=1, grid={"beta": [20.0]}), tmp_path)
    report = run_sweeps([a], n_workers=1, progress=False, out_root=tmp_path)
    assert report.ok
    b = load_sweep(tiny_spec(name="b", seeds=1, grid={"beta": [20.0]},
                             set={**TINY, "name": "another_name"}), tmp_path)
    assert b.runs[0].scene["name"] == "another_name"
    todo, done = plan([b], tmp_path)
    assert todo == [] and [o.status for o in done] == ["linked"]
    assert os.path.samefile(a.runs[0].path, b.runs[0].path)
    # the saved final state comes along: --extend works on the linked file too
    assert os.path.samefile(a.runs[0].path + ".ckpt", b.runs[0].path + ".ckpt")


# A reader that hangs on files named *hangs*, crashes on *crashes*, else reads them.
FLAKY_READER = """
import json, os, signal, sys, time
from sim.runfile_probe import _headers
for p in json.loads(sys.stdin.read()):
    if os.path.basename(p) == "hangs.nc":
        time.sleep(600)
    if os.path.basename(p) == "crashes.nc":
        os.kill(os.getpid(), signal.SIGSEGV)
    _headers([p])
"""


def test_a_file_that_hangs_or_crashes_the_reader_cannot_stop_the_client(tmp_path, monkeypatch):
    """The client reads every file under --out in a child process: one that hangs the
    reader is reported unreadable after the timeout, one that crashes it at once, and the
    reader starts again for the files after it."""
    import sim.runfile_probe as probe
    from sim.sweep.state import completed_index

    sw = load_sweep(tiny_spec(seeds=1, grid={"beta": [20.0]}), tmp_path)
    assert execute_run(sw.runs[0])["status"] == "completed"
    junk = tmp_path / "a_junk"  # sorted before the run's folder: read first
    junk.mkdir()
    for name in ("crashes.nc", "hangs.nc", "text.nc"):
        (junk / name).write_text("whatever")
    monkeypatch.setattr(probe, "HEADERS_CHILD", ("-c", FLAKY_READER))
    monkeypatch.setattr(probe, "HEADER_TIMEOUT_S", 3.0)
    start = time.monotonic()
    assert completed_index(tmp_path) == {sw.runs[0].key: sw.runs[0].path}
    assert time.monotonic() - start < 60
    found = probe.headers(sorted(str(p) for p in junk.iterdir()))
    assert "crashed the reader" in found[str(junk / "crashes.nc")]["error"]
    assert "timed out after 3 s" in found[str(junk / "hangs.nc")]["error"]
    assert found[str(junk / "text.nc")]["error"].startswith("not a netCDF file")


def test_the_local_cluster_listens_on_localhost_only():
    from urllib.parse import urlparse

    from sim.sweep import dask_client

    with dask_client(n_workers=1) as client:
        assert urlparse(client.dashboard_link).hostname == "127.0.0.1"
        assert urlparse(client.scheduler_info()["address"]).hostname == "127.0.0.1"
        http = client.cluster.scheduler.http_server
        bound = [sock.getsockname()[0] for sock in http._sockets.values()]
        assert bound and set(bound) == {"127.0.0.1"}
