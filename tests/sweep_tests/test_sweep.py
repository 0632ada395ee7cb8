"""Sweeps: spec expansion, resume, failure isolation, interrupt + restart, external scheduler.

Tiny scenes (tens of grains, ~1e3 steps) keep the whole module well under a minute.
"""

from __future__ import annotations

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
    assert len({r.run_id for r in sw.runs}) == len(sw.runs)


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
    by = {o.run.label: o for o in report.outcomes}
    assert len(by) == 8
    for label, o in by.items():
        if label.startswith("ok"):
            assert o.status == "completed", (label, o.reason)
            assert file_state(o.run.path, o.run.run_id)[0] == "complete"
        else:
            assert o.status == "failed"
            assert "chute.height" in o.reason and "ValueError" in o.reason
    status = json.loads((tmp_path / "tiny" / "sweep_status.json").read_text())
    assert {r["status"] for r in status["runs"]} == {"completed", "failed"}
    stamps = {p: os.stat(p).st_mtime_ns for p in (tmp_path / "tiny").glob("ok_*.nc")}

    again = run_sweeps([load_sweep(spec, tmp_path)], n_workers=2, progress=False,
                       out_root=tmp_path)
    by = {o.run.label: o.status for o in again.outcomes}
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
    assert file_state(path, changed.runs[0].run_id)[0] == "stale"
    todo, done = plan([changed], reuse=False)
    assert [r.label for r in todo] == ["beta20_s1"] and not done
    assert Path(path + ".stale").exists() and not Path(path).exists()


# --- the command line: interrupt and restart ------------------------------------------------

def _env():
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", str(Path(__file__).resolve().parents[2] / ".numba_cache"))
    return env


def test_cli_interrupt_then_restart_finishes_without_redoing(tmp_path):
    spec = tiny_spec(name="intr", seeds=6, grid={"beta": [22.0]})
    spec["set"] = {**TINY, "protocol": {"settle_steps": 300, "steps": 4000}}
    path = write_toml(tmp_path / "intr.toml", spec)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sim.sweep_cli", str(path), "--out", str(out),
           "--workers", "2"]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    sweep = load_sweep(path, out)
    deadline = time.monotonic() + 60
    done_before: dict[str, int] = {}
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            done_before = {r.path: os.stat(r.path).st_ino for r in sweep.runs
                           if file_state(r.path, r.run_id)[0] == "complete"}
            if done_before:
                break
            time.sleep(0.05)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert done_before, output
    interrupted = proc.returncode == 130
    assert proc.returncode in (0, 130), output
    states = {r.label: file_state(r.path, r.run_id)[0] for r in sweep.runs}
    if interrupted:
        assert "interrupted" in output
        assert set(states.values()) - {"complete", "interrupted", "missing", "partial"} == set()
    complete_after = {r.path for r in sweep.runs if states[r.label] == "complete"}
    assert set(done_before) <= complete_after
    mtimes = {p: os.stat(p).st_mtime_ns for p in complete_after}

    again = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert f"{len(complete_after)} already complete" in again.stderr
    for r in sweep.runs:
        assert file_state(r.path, r.run_id)[0] == "complete"
    for p, ino in done_before.items():  # not redone: same file, untouched
        assert os.stat(p).st_ino == ino
    for p in complete_after:
        assert os.stat(p).st_mtime_ns == mtimes[p]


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
