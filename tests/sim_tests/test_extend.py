"""--extend: a finished (or stopped) run continued for more measured steps in the same file
is bit for bit, in every data variable, the run made with the whole length in one go; a
state that cannot be continued bit for bit is refused unless asked, and then recorded."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest
from kill_stress_module import load_kill_stress

from sim import __version__
from sim.checkpoint import read_checkpoint, write_checkpoint
from sim.cli import main
from sim.provenance import software_commit
from sim.runfiles import RunFiles

ks = load_kill_stress()

# 62 grains in a chute 12 long, 200 settling steps, a record every 100 steps
TINY = ["--set", "grains.n_small=60", "--set", "grains.n_large=2", "--set", "chute.length=12",
        "--set", "chute.height=30", "--set", "protocol.settle_steps=200",
        "--set", "output.interval=100", "--quiet"]
EXTEND = 8  # datasets.schema.EVENT_KINDS["extend"]


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The run made in one go: 10000 measured steps, seed 5."""
    out = tmp_path_factory.mktemp("whole") / "b.nc"
    assert main(["--out", str(out), "--steps", "10000", "--seed", "5", *TINY]) == 0
    return out


def _first_part(tmp_path, steps=6000, fault=None) -> Path:
    out = tmp_path / "a.nc"
    res = ks.run_with_fault(["--out", str(out), "--steps", str(steps), "--seed", "5", *TINY], fault)
    assert res.returncode in (0, 130, -9), res.stderr
    return out


def test_an_extended_run_equals_one_run_of_the_whole_length(tmp_path, whole):
    a = _first_part(tmp_path)
    run_id = ks.attrs(a)["run_id"]
    assert main(["--extend", str(a), "--steps", "4000", "--quiet"]) == 0
    assert ks.compare_runs(whole, a, events=False) == []  # every data variable, attributes
    attrs = ks.attrs(a)
    assert attrs["run_id"] == run_id != ks.attrs(whole)["run_id"]  # the same run file
    assert attrs["param_protocol_steps"] == 10000 and attrs["scene_json"] == ks.attrs(whole)["scene_json"]
    kinds, messages = ks.events(a)
    (extend,) = [m for k, m in zip(kinds, messages) if k == EXTEND]
    assert extend.startswith("extended by 4000 measured steps, from 6000 to 10000 (t = 6 to 10)")
    assert f"by software {__version__} (commit {software_commit()}) at 20" in extend
    assert kinds.count(6) == 2  # run_end of each part
    assert ks.leftovers(a) == []  # the new final state is kept, nothing else
    assert read_checkpoint(RunFiles(a).checkpoint).step == 200 + 10000


def test_an_interrupted_run_extends_from_its_checkpoint(tmp_path, whole):
    a = _first_part(tmp_path, fault="step@3200:INT")
    assert ks.attrs(a)["run_status"] == "interrupted"
    assert main(["--extend", str(a), "--steps", "4000", "--quiet"]) == 0
    assert ks.compare_runs(whole, a, events=False) == []
    kinds, _ = ks.events(a)
    assert kinds.count(5) == 1 and kinds.count(EXTEND) == 1  # restart, extend


def test_a_kill_inside_an_extension_resumes_into_it(tmp_path, whole):
    a = _first_part(tmp_path)
    res = ks.run_with_fault(["--extend", str(a), "--steps", "4000", "-q"], "step@8000:KILL")
    assert res.returncode == -9, res.stderr
    assert main(["--resume", str(a), "--quiet"]) == 0
    assert ks.compare_runs(whole, a, events=False) == []
    assert ks.leftovers(a) == []


def test_a_kill_as_an_extension_begins_leaves_the_run_as_it_was(tmp_path):
    """Killed before the extension's first checkpoint: --resume restores the run that was
    there (its length, its scene attributes), and it can be extended again."""
    a = _first_part(tmp_path)
    shutil.copy(a, tmp_path / "before.nc")
    res = ks.run_with_fault(["--extend", str(a), "--steps", "4000", "-q"], "extend-reopened@1:KILL")
    assert res.returncode == -9, res.stderr
    assert RunFiles(a).part.exists() and not a.exists()
    assert main(["--resume", str(a), "--quiet"]) == 0
    assert ks.compare_runs(tmp_path / "before.nc", a, events=False) == []
    assert ks.attrs(a)["param_protocol_steps"] == 6000


def test_a_state_saved_elsewhere_is_refused_unless_asked(tmp_path, capsys):
    a = _first_part(tmp_path)
    ckpt = read_checkpoint(RunFiles(a).checkpoint)
    meta = dict(ckpt.meta)
    meta["provenance"] = {**meta["provenance"], "numba_version": "0.1.0",
                          "machine": {**meta["provenance"]["machine"], "cpu": "other-cpu"}}
    write_checkpoint(RunFiles(a).checkpoint, ckpt.arrays, meta)
    before = a.read_bytes()
    assert main(["--extend", str(a), "--steps", "400"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"sim-run: error: cannot extend {a} bit for bit: its state was saved "
                           f"by other software or on another machine (numba_version 0.1.0 then")
    assert "CPU other-cpu then" in line and line.endswith(
        "pass --allow-inexact to continue anyway (the dataset then records it)")
    assert a.read_bytes() == before
    assert main(["--extend", str(a), "--steps", "400", "--allow-inexact", "--quiet"]) == 0
    attrs = ks.attrs(a)
    assert "numba_version 0.1.0 then" in attrs["inexact_continuation"]
    kinds, messages = ks.events(a)
    assert "NOT bit-identical to one run of the whole length" in messages[kinds.index(EXTEND)]


@pytest.mark.parametrize("args, expected", [
    ([], "--extend needs --steps N: the measured steps to add"),
    (["--steps", "0"], "--steps = 0 must be an integer >= 1 (the measured steps to add)"),
    (["--steps", "5", "--set", "beta=3"], "--extend takes the scene and the output from the run "
                                          "itself; drop --set"),
    (["--steps", "5", "--resume", "x.nc"], "--resume and --extend both name the run to "
                                           "continue; use one"),
])
def test_extend_options(tmp_path, capsys, args, expected):
    assert main(["--extend", str(tmp_path / "a.nc"), *args]) == 2
    assert capsys.readouterr().err.splitlines() == [f"sim-run: error: {expected}"]


def test_resume_with_more_steps_points_to_extend(tmp_path, capsys):
    assert main(["--resume", str(tmp_path / "a.nc"), "--steps", "40000"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"sim-run: error: --resume takes the scene and the output from the run itself; drop "
        f"--steps (to run it longer: sim-run --extend {tmp_path / 'a.nc'} --steps N)"]


def test_extend_needs_the_saved_state(tmp_path, capsys):
    a = _first_part(tmp_path, steps=300)
    RunFiles(a).checkpoint.unlink()
    assert main(["--extend", str(a), "--steps", "400"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (f"sim-run: error: cannot extend {a}: its saved state {a}.ckpt is missing (it "
                    f"is written by every run and kept once the run completes); run the scene "
                    f"again for the whole length: sim-run --from {a} --steps TOTAL --out NEW.nc")


def test_extending_a_hard_linked_run_leaves_the_other_link_alone(tmp_path):
    """A sweep hard-links runs it shares: extending one must not lengthen the other."""
    a = _first_part(tmp_path, steps=300)
    other = tmp_path / "shared.nc"
    os.link(a, other)
    os.link(RunFiles(a).checkpoint, RunFiles(other).checkpoint)
    before = (other.read_bytes(), RunFiles(other).checkpoint.read_bytes())
    assert main(["--extend", str(a), "--steps", "200", "--quiet"]) == 0
    assert (other.read_bytes(), RunFiles(other).checkpoint.read_bytes()) == before
    assert not os.path.samefile(a, other)


def test_resume_of_a_completed_run_points_to_extend(tmp_path, capsys):
    a = _first_part(tmp_path, steps=300)
    assert main(["--resume", str(a)]) == 0
    assert capsys.readouterr().err.strip() == (
        f"sim-run: {a} is complete (run_status = completed); nothing to resume (to run it "
        f"longer: sim-run --extend {a} --steps N)")
    assert ks.leftovers(a) == []


if sys.platform == "win32":  # pragma: no cover
    pytestmark = pytest.mark.skip(reason="POSIX signals")
