"""Checkpoints and restarts: a resumed run gives the dataset of an uninterrupted one, bit
for bit; the output is never clobbered, locked while written, and a full disk is reported
with what was saved. (Killing real processes: test_kill.py.)"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import netCDF4
import numpy as np
import pytest
from kill_stress_module import load_kill_stress
from sim_scenes import free_grains_data, small_scene_data

from datasets.writer import OutputLock, OutputLockedError
from sim.checkpoint import read_checkpoint, write_checkpoint
from sim.cli import main
from sim.config import scene_from_dict
from sim.engine import Engine
from sim.presets import list_presets, preset_data
from sim.resume import AlreadyCompleteError, ResumeError
from sim.runfiles import RunFiles
from sim.simulation import Simulation

ROOT = Path(__file__).resolve().parents[2]


ks = load_kill_stress()


def checkpoint_path(out) -> Path:
    return RunFiles(out).checkpoint


def _scene(**sections):
    # 204 grains, 500 settle + 800 measured steps, a record every 100: well under a second
    data = small_scene_data(protocol={"settle_steps": 500, "steps": 800})
    from sim.config import merge

    return scene_from_dict(merge(data, sections))


def _reference(tmp_path, scene, name="ref.nc") -> Path:
    return Simulation(scene, tmp_path / name, checkpoint_every=0).run()


def _stop_at(step: int, *, direct: bool = False):
    """A progress callback asking the run to stop once it reached `step` (or raising
    KeyboardInterrupt itself, as a plain Ctrl-C in Python would)."""
    holder = {}

    def progress(phase, done, total):
        sim = holder["sim"]
        if sim.engine.step >= step and not holder.get("done"):
            holder["done"] = True
            if direct:
                raise KeyboardInterrupt("test")
            sim.request_stop(signal.SIGINT)

    return holder, progress


def _interrupt(tmp_path, scene, step, *, every=2, direct=False) -> Path:
    out = tmp_path / "run.nc"
    holder, progress = _stop_at(step, direct=direct)
    sim = holder["sim"] = Simulation(scene, out, progress=progress, checkpoint_every=every)
    with pytest.raises(KeyboardInterrupt):
        sim.run()
    with netCDF4.Dataset(out) as ds:
        assert ds.run_status == "interrupted"
    return out


# --- the engine's state ----------------------------------------------------------------


def test_a_restore_between_builds_rebuilds_where_the_run_would_have():
    """A restore takes the rebuild criterion's ranges afresh at its first step (the bound
    on them is not kept); the run must still rebuild on the steps it would have. Four grains
    whose half range grows faster than the largest step (moving +x, -x, +y, -y): a bound
    that lagged the half range would leave the uninterrupted run unrebuilt where the
    restored one rebuilds."""
    grains = [dict(x=19.9, y=10.0, vx=1.0), dict(x=7.0, y=10.0, vx=-1.0),
              dict(x=12.0, y=10.0, vy=1.0), dict(x=3.0, y=10.0, vy=-1.0)]
    scene = scene_from_dict(free_grains_data(grains))
    a = Engine(scene)
    a.advance(120)
    arrays, scalars = a.checkpoint_state()
    b = Engine(scene)
    b.restore_state(arrays, json.loads(json.dumps(scalars)))
    built = a.rebuilds
    for eng in (a, b):
        eng.advance(180)
    assert a.rebuilds > built  # a build falls after the restore
    assert a.state.x.tobytes() == b.state.x.tobytes()
    assert a.state.y.tobytes() == b.state.y.tobytes()


@pytest.mark.parametrize("rotation", [True, False])
def test_engine_state_restores_bit_for_bit(rotation):
    scene = _scene(contact={"rotation": rotation})
    a = Engine(scene)
    a.advance(300)
    arrays, scalars = a.checkpoint_state()
    scalars = json.loads(json.dumps(scalars))  # as a checkpoint file stores them
    b = Engine(scene)
    b.restore_state(arrays, scalars)
    for eng in (a, b):
        for n in (57, 300, 143):
            eng.advance(n)
    (xa, sa), (xb, sb) = a.checkpoint_state(), b.checkpoint_state()
    assert sa == sb
    assert xa.keys() == xb.keys()
    for key in xa:
        assert xa[key].tobytes() == xb[key].tobytes(), key


def test_a_checkpoint_of_another_scene_does_not_fit():
    arrays, scalars = Engine(_scene(contact={"rotation": False})).checkpoint_state()
    with pytest.raises(ValueError, match="does not fit this engine"):
        Engine(_scene()).restore_state(arrays, scalars)


def test_a_checkpoint_of_another_size_is_refused_not_written_past():
    """An array of another size than the engine's (here: the grains' arrays of a scene with
    more grains) is refused: taking it would let the kernels write past it."""
    arrays, scalars = Engine(_scene(grains={"n_small": 250})).checkpoint_state()
    with pytest.raises(ValueError, match=r"state.x has shape"):
        Engine(_scene()).restore_state(arrays, scalars)


def test_restored_cell_scratch_always_holds_the_grid():
    """The neighbour cells' scratch follows the grid (restored arrays of another size are
    taken, and grown where they are too small for this engine's grid: the search would write
    past them, as it did, corrupting the heap, before restores checked), and the restored
    run goes on as the one it came from."""
    a, b = Engine(_scene()), Engine(_scene())
    a.advance(50)
    need_cols, need_cells = a._col_pair.size, a._cell_start.size
    arrays, scalars = a.checkpoint_state()
    for name in ("engine._cell_start", "engine._cell_fill", "engine._col_pair"):
        arrays[name] = arrays[name][:3].copy()  # a coarser grid's
    b.restore_state(arrays, scalars)
    assert b._col_pair.size == need_cols and b._cell_start.size == need_cells
    a.advance(200)
    b.advance(200)
    assert np.array_equal(a.state.x, b.state.x)


def test_a_checkpoint_of_another_skin_is_refused():
    """Another skin sizes the rebuild bands otherwise: refused, with the arrays named."""
    arrays, scalars = Engine(_scene(neighbor={"skin": 0.2})).checkpoint_state()
    with pytest.raises(ValueError, match=r"engine._band_range has shape"):
        Engine(_scene()).restore_state(arrays, scalars)


@pytest.mark.parametrize("sections,key", [
    ({"neighbor": {"skin": 0.301}}, "engine._inv_band_h"),
    ({"protocol": {"damping_velocity": "predicted"}}, "engine._predict"),
    ({"parallel": {"threads": 2}}, "engine.n_threads")])
def test_a_checkpoint_of_another_scene_with_arrays_of_the_same_sizes_is_refused(sections, key):
    """A scene that changes no array's size (a skin keeping the band count, the kind of
    damping velocity, the threads) but how the engine reads them: refused, naming the value
    (taken, its value would silently replace the scene's)."""
    other = Engine(_scene(**sections))
    arrays, scalars = other.checkpoint_state()
    eng = Engine(_scene())
    have = eng.checkpoint_state()[0]
    if key != "engine.n_threads":  # not vacuous: only the value tells the scenes apart
        assert all(arrays[k].shape == v.shape for k, v in have.items())
    with pytest.raises(ValueError, match=rf"{key} is .*this scene's is"):
        eng.restore_state(arrays, scalars)
    assert eng.checkpoint_state()[1][key] != scalars[key]  # nothing was restored


def _as_older_bands(eng, arrays, scalars):
    """A checkpoint as software with bands 1.5x as high would have written it."""
    arrays, scalars = dict(arrays), dict(scalars)
    n_bands = max(2, eng._band_range.shape[0] * 2 // 3)
    arrays["engine._band_range"] = np.zeros((n_bands, 4))
    arrays["engine._band_parts"] = np.zeros((eng._band_parts.shape[0], n_bands, 4))
    scalars["engine._inv_band_h"] = eng._inv_band_h / 1.5
    arrays["engine._band_ref"] = (arrays["engine._band_ref"] // 2).astype(np.int32)
    return arrays, scalars


def test_a_resumed_run_takes_a_checkpoint_cut_into_other_bands_and_lists_every_contact():
    """A run resumed across a software change that cut the flow into other rebuild bands:
    its own scene's checkpoint (same_scene) is taken with this engine's bands, each grain's
    band recomputed from its height at the build; the raw restore still refuses it. Every
    contact stays listed as the flow goes on (the displacement ranges restart from the
    restored positions)."""
    from sim.kernels.neighbors import brute_force_pairs

    a = Engine(_scene(protocol={"beta_deg": 30.0}))
    a.advance(500)
    a.tilt()
    a.advance(300)
    arrays, scalars = _as_older_bands(a, *a.checkpoint_state())
    b = Engine(_scene(protocol={"beta_deg": 30.0}))
    with pytest.raises(ValueError, match=r"engine._band_range has shape"):
        b.restore_state(arrays, scalars)
    b.restore_state(arrays, scalars, same_scene=True)
    assert b._inv_band_h == a._inv_band_h and b._band_range.shape == a._band_range.shape
    top = b._band_range.shape[0] - 1
    np.testing.assert_array_equal(
        b._band_ref, np.clip((b._y_ref * b._inv_band_h).astype(np.int64), 0, top))
    np.testing.assert_array_equal(b.state.x, a.state.x)
    rebuilds = b.rebuilds
    s = b.state
    for _ in range(100):
        b.advance(4)
        n = int(b._n_pairs[0])
        listed = {(int(min(i, j)), int(max(i, j))) for i, j in zip(b._pair_i[:n], b._pair_j[:n])}
        assert set(brute_force_pairs(s.x, s.y, s.radius, s.n_mobile, b.scene.chute.length,
                                     0.0)) <= listed
    assert b.rebuilds > rebuilds
    # the same engine, restored from its own checkpoint, continues as before (no bands cut)
    c = Engine(_scene(protocol={"beta_deg": 30.0}))
    c.restore_state(*a.checkpoint_state(), same_scene=True)
    a.advance(50)
    c.advance(50)
    np.testing.assert_array_equal(a.state.x, c.state.x)


def test_a_checkpoint_with_grown_pair_buffers_restores():
    """The pair list's buffers may have grown in the engine that wrote the checkpoint."""
    eng = Engine(_scene())
    eng.advance(50)
    eng._grow_pairs(3 * eng._pair_i.size)
    eng._rebuild()
    arrays, scalars = eng.checkpoint_state()
    fresh = Engine(_scene())
    fresh.restore_state(arrays, scalars)
    assert fresh._pair_i.size == eng._pair_i.size
    eng.advance(30)
    fresh.advance(30)
    assert np.array_equal(eng.state.x, fresh.state.x)


# --- resuming a stopped run --------------------------------------------------------------


@pytest.mark.parametrize("stop_step, sections", [
    (300, {}),                                               # while settling
    (500, {}),                                               # at the tilt
    (900, {}),                                               # mid-run
    (1200, {}),                                              # in the last interval
    (900, {"contact": {"rotation": False}}),                 # no angular variables
    (900, {"output": {"grain_fields": ["y"], "profile_stride": 3}}),
    (400, {"protocol": {"settle_steps": 0}}),                # no settling
], ids=["settle", "tilt", "mid", "last", "norotation", "fields", "nosettle"])
def test_resumed_run_is_identical_to_an_uninterrupted_one(tmp_path, stop_step, sections):
    scene = _scene(**sections)
    ref = _reference(tmp_path, scene)
    out = _interrupt(tmp_path, scene, stop_step)
    kinds, _ = ks.events(out)
    assert kinds[-1] == 6  # run_end: interrupted
    assert checkpoint_path(out).exists()
    path = Simulation.resume(out, checkpoint_every=3).run()
    assert path == out
    assert ks.compare_runs(ref, out) == []
    kinds, messages = ks.events(out)
    assert kinds.count(5) == 1  # one restart entry
    restart = messages[kinds.index(5)]
    assert restart.startswith("resumed from the checkpoint at step")
    assert "was interrupted" in restart
    # a completed run keeps its final state, nothing else
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ref.nc", "ref.nc.ckpt", "run.nc",
                                                          "run.nc.ckpt"]


def test_a_plain_keyboard_interrupt_resumes_from_the_last_checkpoint(tmp_path):
    scene = _scene()
    ref = _reference(tmp_path, scene)
    out = _interrupt(tmp_path, scene, 1000, every=3, direct=True)
    with netCDF4.Dataset(out) as ds:
        n_before = len(ds.dimensions["time"])
    ckpt = read_checkpoint(checkpoint_path(out))
    assert ckpt.n_records < n_before  # the records after it are written again
    Simulation.resume(out).run()
    assert ks.compare_runs(ref, out) == []
    _, messages = ks.events(out)
    d = n_before - ckpt.n_records
    assert any(f"the {d} record{'s' if d != 1 else ''} and" in m for m in messages)


def test_resume_twice_and_resume_a_resumed_run(tmp_path):
    scene = _scene()
    ref = _reference(tmp_path, scene)
    out = _interrupt(tmp_path, scene, 700)
    holder, progress = _stop_at(1000)
    sim = holder["sim"] = Simulation.resume(out, progress=progress)
    with pytest.raises(KeyboardInterrupt):
        sim.run()
    Simulation.resume(out).run()
    assert ks.compare_runs(ref, out) == []
    assert ks.events(out)[0].count(5) == 2


def test_resume_without_a_checkpoint_starts_again(tmp_path):
    scene = _scene()
    ref = _reference(tmp_path, scene)
    out = _interrupt(tmp_path, scene, 900)
    checkpoint_path(out).unlink()
    Simulation.resume(out).run()
    assert ks.compare_runs(ref, out) == []
    kinds, messages = ks.events(out)
    assert kinds[:2] == [0, 5] and "without a checkpoint" in messages[1]


def test_resume_of_a_completed_run_does_nothing(tmp_path, capsys):
    out = _reference(tmp_path, _scene(), "run.nc")
    before = out.read_bytes()
    with pytest.raises(AlreadyCompleteError):
        Simulation.resume(out)
    assert main(["--resume", str(out)]) == 0
    assert "is complete (run_status = completed); nothing to resume" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_resume_with_nothing_there(tmp_path, capsys):
    assert main(["--resume", str(tmp_path / "none.nc")]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("sim-run: error: nothing to resume: none of")


def test_resume_takes_no_scene_options(tmp_path, capsys):
    assert main(["--resume", str(tmp_path / "x.nc"), "--set", "beta=3", "--seed", "2"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "sim-run: error: --resume takes the scene and the output from the run itself; drop "
        "--set, --seed"]


def test_checkpoint_of_another_run_is_refused(tmp_path):
    a = _interrupt(tmp_path, _scene(), 900)
    other = tmp_path / "other"
    other.mkdir()
    b = _interrupt(other, _scene(seed=9), 900)
    shutil.copy(checkpoint_path(a), checkpoint_path(b))
    with pytest.raises(ResumeError, match="belongs to another run"):
        Simulation.resume(b).run()


def test_corrupt_checkpoint_is_reported(tmp_path, capsys):
    out = _interrupt(tmp_path, _scene(), 900)
    checkpoint_path(out).write_bytes(b"PK\x03\x04 not really a zip")
    assert main(["--resume", str(out)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"sim-run: error: cannot resume {out}: {checkpoint_path(out)}: "
                           "unreadable")


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "c.ckpt"
    meta = {"phase": "x", "n_records": 0, "n_events": 0, "scene_json": "{}", "run_id": "r",
            "engine": {}}
    write_checkpoint(path, {"a": np.arange(3)}, meta)
    assert not Path(f"{path}.tmp").exists()

    def full_disk(fh, **arrays):
        fh.write(b"PK\x03\x04 half a checkpoint")
        raise OSError(28, "No space left on device")

    import sim.checkpoint

    monkeypatch.setattr(sim.checkpoint.np, "savez", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write_checkpoint(path, {"a": np.arange(5)}, meta)
    assert not Path(f"{path}.tmp").exists()
    monkeypatch.undo()
    assert read_checkpoint(path).arrays["a"].tolist() == [0, 1, 2]  # the old one survives


def test_scene_json_of_every_preset_round_trips():
    for name in list_presets():
        scene = scene_from_dict(preset_data(name))
        assert scene_from_dict(json.loads(scene.to_json())).to_json() == scene.to_json(), name


# --- no clobbering, one writer -------------------------------------------------------------

SMALL = ["--set", "grains.n_small=60", "--set", "grains.n_large=2", "--set", "chute.length=12",
         "--set", "chute.height=30", "--set", "protocol.settle_steps=200", "--steps", "200",
         "--set", "output.interval=100", "--quiet"]

HOLD_LOCK = textwrap.dedent("""
    import sys
    from datasets.writer import OutputLock
    lock = OutputLock(sys.argv[1]).acquire()
    print("locked", flush=True)
    sys.stdin.read()
""")


def test_lock_is_exclusive_and_released(tmp_path):
    out = tmp_path / "r.nc"
    with OutputLock(out) as lock:
        assert lock.held and lock.path.read_text().strip() == str(os.getpid())
        with pytest.raises(OutputLockedError, match=rf"being written by another process \(pid {os.getpid()}\)"):
            OutputLock(out).acquire()
    assert not lock.path.exists()
    with OutputLock(out):  # free again
        pass


def test_second_writer_of_the_same_output_is_refused(tmp_path, capsys):
    out = tmp_path / "r.nc"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(out)], stdin=subprocess.PIPE,
                          stdout=subprocess.PIPE, text=True, env=env) as child:
        try:
            assert child.stdout.readline().strip() == "locked"
            assert main(["--out", str(out), "--force", *SMALL]) == 2
            (line,) = capsys.readouterr().err.splitlines()
            assert line == (f"sim-run: error: r.nc is being written by another process (pid "
                            f"{child.pid}); refusing to write it too (lock file {out}.lock)")
            assert not out.exists() and not Path(f"{out}.part").exists()
            # --resume of a run still being written is refused the same way
            (tmp_path / "other").mkdir()
            interrupted = _interrupt(tmp_path / "other", _scene(), 900)
            shutil.move(interrupted, out)
            shutil.move(checkpoint_path(interrupted), checkpoint_path(out))
            assert main(["--resume", str(out)]) == 2
            (line,) = capsys.readouterr().err.splitlines()
            assert "r.nc is being written by another process" in line
        finally:
            child.stdin.close()
            child.wait(timeout=30)
    assert main(["--resume", str(out)]) == 0  # a lock left by a dead process is free
    assert main(["--out", str(tmp_path / "s.nc"), *SMALL]) == 0


def test_a_stale_lock_file_does_not_block(tmp_path):
    out = tmp_path / "r.nc"
    Path(f"{out}.lock").write_text("12345\n")  # as a SIGKILLed run leaves it
    assert main(["--out", str(out), *SMALL]) == 0
    assert not Path(f"{out}.lock").exists()


# --- room on the disk ----------------------------------------------------------------------


def test_too_little_free_space_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage",
                        lambda p: real(p)._replace(free=200_000))
    out = tmp_path / "r.nc"
    assert main(["--out", str(out), *SMALL]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("sim-run: error: the run needs about ")
    assert f"but only 200.0 kB is free on {tmp_path}; free some space or choose another --out" in line
    assert not out.exists() and not Path(f"{out}.part").exists()


# 2000 measured steps, a record every 10: the file grows to about 1.6 MB
GROWING = ["--set", "grains.n_small=200", "--set", "grains.n_large=4", "--set", "chute.length=20",
           "--set", "chute.height=40", "--set", "protocol.settle_steps=200", "--steps", "2000",
           "--set", "output.interval=10", "-q"]

# sim-run with the guard against full disks switched off: its writes really fail
UNGUARDED = textwrap.dedent("""
    import sys
    import sim.simulation
    sim.simulation.Simulation._check_room = lambda self, what: None
    from sim.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def _limited(limit):
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes fail with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return pre


@pytest.fixture(scope="module")
def growing_reference(tmp_path_factory):
    ref = tmp_path_factory.mktemp("growing") / "ref.nc"
    res = subprocess.run(ks.sim_run("--out", str(ref), *GROWING), env=ks.sim_env(), cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return ref


def _resume_to_end(out):
    res = subprocess.run(ks.sim_run("--resume", str(out), "-q"), env=ks.sim_env(), cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return res


@pytest.mark.skipif(sys.platform == "win32", reason="RLIMIT_FSIZE is POSIX")
def test_running_out_of_room_stops_cleanly_and_resumes(tmp_path, growing_reference):
    """A file size limit stands in for a full disk: the run stops before a write that
    would fail, says what was saved, and resumes to the same dataset once there is room."""
    out = tmp_path / "run.nc"
    res = subprocess.run(ks.sim_run("--out", str(out), *GROWING), env=ks.sim_env(), cwd=ROOT,
                         capture_output=True, text=True, timeout=300,
                         preexec_fn=_limited(1_000_000))
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    err = res.stderr.splitlines()
    assert len(err) == 2, err
    assert err[0].startswith("sim-run: error: stopped before record ")
    assert "would outgrow the file size limit (ulimit -f) of 1000000 bytes" in err[0]
    assert " readable in " in err[1]
    kept = int(err[1].split("sim-run: ")[1].split()[0])
    assert err[1].endswith(f"continue with: sim-run --resume {out}")
    with netCDF4.Dataset(out) as ds:
        assert ds.run_status.startswith("failed: stopped before record")
        assert len(ds.dimensions["time"]) == kept and 0 < kept < 201
    _resume_to_end(out)
    assert ks.compare_runs(growing_reference, out) == []


@pytest.mark.skipif(sys.platform == "win32", reason="RLIMIT_FSIZE is POSIX")
def test_a_write_that_fails_is_reported_and_recovered(tmp_path, growing_reference):
    """Without the guard the writes really fail (as when another program fills the disk at
    the same moment): the message says what failed and what is kept; HDF5 leaves the .part
    unreadable, so --resume sets it aside and runs the scene again, to the same dataset."""
    out = tmp_path / "run.nc"
    res = subprocess.run([sys.executable, "-c", UNGUARDED, "--out", str(out), *GROWING],
                         env=ks.sim_env(), cwd=ROOT, capture_output=True, text=True,
                         timeout=300, preexec_fn=_limited(600_000))
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    err = res.stderr.splitlines()
    assert err[0].startswith("sim-run: error: writing ") and " failed: " in err[0]
    assert "(the file size limit, ulimit -f, of 600000 bytes is reached)" in err[0]
    assert f"{out}.part is unreadable after the failed write" in err[1] or \
        " readable in " in err[1]
    assert "sim-run --resume" in err[1]
    res = _resume_to_end(out)
    assert ks.compare_runs(growing_reference, out) == []
    _, messages = ks.events(out)
    if Path(f"{out}.part.unreadable").exists():
        assert any("was unreadable" in m and "starts again from step 0" in m for m in messages)


# --- reproducibility record and --from ------------------------------------------------------


def test_dataset_records_what_reruns_it(tmp_path):
    out = _reference(tmp_path, _scene(), "run.nc")
    with netCDF4.Dataset(out) as ds:
        attrs = {k: ds.getncattr(k) for k in ds.ncattrs()}
    for key in ("scene_json", "seed", "software_version", "software_commit", "numpy_version",
                "numba_version", "netcdf4_version", "hdf5_version", "python_version",
                "platform"):
        assert str(attrs[key]).strip(), key
    assert attrs["numpy_version"] == np.__version__
    assert json.loads(attrs["scene_json"])["seed"] == attrs["seed"]


def test_from_reruns_a_dataset_exactly(tmp_path, capsys):
    first = tmp_path / "first.nc"
    assert main(["--out", str(first), *SMALL]) == 0
    again = tmp_path / "again.nc"
    assert main(["--from", str(first), "--out", str(again), "--quiet"]) == 0
    parent = {"parent_run_id", "parent_path"}
    assert ks.compare_runs(first, again, ignored_attrs=ks.IGNORED_ATTRS | parent) == []
    with netCDF4.Dataset(first) as a, netCDF4.Dataset(again) as b:
        # a rerun from scratch names its parent, but is not a realisation of its state
        assert b.parent_run_id == a.run_id != b.run_id
        assert b.parent_path == str(first) and "parent_time" not in b.ncattrs()
        assert b.scene_key == a.scene_key
    changed = tmp_path / "changed.nc"
    assert main(["--from", str(first), "--set", "beta=17", "--out", str(changed), "--quiet"]) == 0
    with netCDF4.Dataset(changed) as ds:
        assert ds.param_protocol_beta_deg == 17.0
    assert "warning" not in capsys.readouterr().err


def test_from_and_preset_conflict(tmp_path, capsys):
    assert main(["--from", str(tmp_path / "a.nc"), "--preset", "base", "--show-scene"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "sim-run: error: --from and --preset both give the scene; use one"]


def test_an_unstable_run_is_not_resumed(tmp_path, capsys):
    from sim.engine import UnstableRunError

    scene = scene_from_dict(small_scene_data(protocol={"g": 5000.0, "settle_steps": 0,
                                                       "steps": 3000}), validate=False)
    out = tmp_path / "bad.nc"
    with pytest.raises(UnstableRunError):
        Simulation(scene, out).run()
    assert not checkpoint_path(out).exists()
    assert main(["--resume", str(out)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"sim-run: error: {out} failed as an unstable run; resuming would "
                           "fail the same way")


def test_flush_events_are_neither_lost_nor_doubled(tmp_path):
    """A record every step: 'flush' entries at records 100 and 200, one before the
    checkpoint the run resumes from and one after it."""
    scene = _scene(protocol={"settle_steps": 100, "steps": 250}, output={"interval": 1})
    ref = _reference(tmp_path, scene)
    out = _interrupt(tmp_path, scene, 100 + 180, every=40, direct=True)
    ckpt = read_checkpoint(checkpoint_path(out))
    assert 100 < ckpt.n_records < 200
    Simulation.resume(out, checkpoint_every=40).run()
    assert ks.compare_runs(ref, out) == []
    kinds, _ = ks.events(out)
    assert kinds.count(4) == 2 and kinds.count(5) == 1


def test_every_run_file_has_its_own_run_id_and_resume_keeps_it(tmp_path):
    scene = _scene()
    a, b = _reference(tmp_path, scene, "a.nc"), _reference(tmp_path, scene, "b.nc")
    ids = [ks.attrs(p)["run_id"] for p in (a, b)]
    assert ids[0] != ids[1] and all(len(i) == 32 and int(i, 16) >= 0 for i in ids)
    assert ks.compare_runs(a, b) == []  # the same scene and seed: the same data
    out = _interrupt(tmp_path, scene, 900)
    run_id = ks.attrs(out)["run_id"]
    Simulation.resume(out).run()
    assert ks.attrs(out)["run_id"] == run_id
