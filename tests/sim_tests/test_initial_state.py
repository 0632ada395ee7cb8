"""--initial-state RUN.nc[@TIME]: a run starts from the grains (positions, velocities, spins,
diameters) and the base of a run file's record, under a new scene; exactly from the state
a completed run keeps at its last record. It records its parent and has a scene key and a
trajectory of its own."""

from __future__ import annotations

import json
import os

import netCDF4
import numpy as np
import pytest
from kill_stress_module import load_kill_stress

from datasets import identity
from sim.cli import main
from datasets.identity import derived_scene_key

ks = load_kill_stress()

TINY = ["--set", "grains.n_small=60", "--set", "grains.n_large=2", "--set", "chute.length=12",
        "--set", "chute.height=30", "--set", "protocol.settle_steps=200",
        "--set", "output.interval=100", "--quiet"]
PER_GRAIN = ("x", "y", "vx", "vy", "omega")
Q = ["--quiet"]  # a run from a state takes its scene from its parent


@pytest.fixture(scope="module")
def parents(tmp_path_factory):
    """a: 600 measured steps, seed 5; b: the same run 1000 steps long."""
    d = tmp_path_factory.mktemp("parents")
    assert main(["--out", str(d / "a.nc"), "--steps", "600", "--seed", "5", *TINY]) == 0
    assert main(["--out", str(d / "b.nc"), "--steps", "1000", "--seed", "5", *TINY]) == 0
    return d / "a.nc", d / "b.nc"


def _read(path, *names):
    with netCDF4.Dataset(path) as ds:
        ds.set_auto_mask(False)
        attrs = {k: ds.getncattr(k) for k in ds.ncattrs()}
        return attrs, {n: np.asarray(ds[n][:]) for n in names if n in ds.variables}


def test_a_run_starts_from_the_last_record_and_records_its_parent(tmp_path, parents):
    a, _ = parents
    c = tmp_path / "c.nc"
    assert main(["--initial-state", str(a), "--set", "beta=24", "--steps", "2000", "--out",
                 str(c), *Q]) == 0
    pa, va = _read(a, *PER_GRAIN, "time", "step")
    pc, vc = _read(c, *PER_GRAIN, "time", "step", "mean_downstream_distance")
    for name in ("y", "vx", "vy", "omega", "x"):
        assert vc[name][0].tobytes() == va[name][-1].tobytes(), name
    assert vc["time"][0] == 0.0 and vc["mean_downstream_distance"][0] == 0.0
    assert vc["step"][0] == va["step"][-1]  # the exact state: its step counter goes on
    assert pc["parent_run_id"] == pa["run_id"] != pc["run_id"]
    assert pc["parent_path"] == os.path.abspath(a) and pc["parent_time"] == va["time"][-1]
    assert pc["param_protocol_beta_deg"] == 24.0 and pc["param_protocol_settle_steps"] == 0
    assert pc["scene_key"] == derived_scene_key(pc["scene_json"], pa["scene_key"],
                                                va["time"][-1]) != pa["scene_key"]
    kinds, messages = ks.events(c)
    assert 1 not in kinds and 2 not in kinds  # no settling
    assert f"started from {a} at t = 0.6 (record 6, step 800): its exact saved state" in messages[0]
    assert "gravity rotated to beta = 24 deg" in messages[kinds.index(3)]


def test_the_exact_state_continues_the_parents_trajectory_bit_for_bit(tmp_path, parents):
    a, b = parents
    c = tmp_path / "c.nc"
    assert main(["--initial-state", str(a), "--steps", "400", "--out", str(c), *Q]) == 0
    names = (*PER_GRAIN, "step", "kinetic_energy", "max_overlap", "surface_height")
    profiles = ("vx_layer", "omega_layer", "count_layer", "area_fraction_layer")
    _, vb = _read(b, *names, *profiles)
    _, vc = _read(c, *names, *profiles)
    for name in names:  # records 6.. of the 1000-step run
        assert vc[name].tobytes() == vb[name][6:].tobytes(), name
    for name in profiles:  # a profile averages the interval before its record: none at t = 0
        assert vc[name][1:].tobytes() == vb[name][7:].tobytes(), name


def test_a_run_starts_from_any_record_with_its_per_grain_values(tmp_path, parents):
    a, _ = parents
    c = tmp_path / "c.nc"
    assert main(["--initial-state", f"{a}@0.3", "--set", "beta=24", "--steps", "300", "--out",
                 str(c), *Q]) == 0
    _, va = _read(a, *PER_GRAIN, "time")
    pc, vc = _read(c, *PER_GRAIN, "step")
    k = int(np.flatnonzero(np.isclose(va["time"], 0.3))[0])
    for name in ("y", "vx", "vy", "omega"):
        assert vc[name][0].tobytes() == va[name][k].tobytes(), name
    np.testing.assert_allclose(vc["x"][0], va["x"][k], rtol=0, atol=1e-12)  # re-wrapped
    assert vc["step"][0] == 0 and pc["parent_time"] == pytest.approx(0.3)
    _, messages = ks.events(c)
    assert ("its per-grain record; forces and neighbour lists rebuilt (the exact state was "
            "not used: a run keeps its exact state for its last record only)") in messages[0]


def test_a_state_with_its_overlaps_is_accepted(tmp_path, parents):
    """A settled pile overlaps beyond the 2 % that grains written by hand may."""
    a, _ = parents
    _, va = _read(a, "max_overlap")
    assert va["max_overlap"][-1] > 0.02
    c = tmp_path / "c.nc"
    assert main(["--initial-state", f"{a}@0.2", "--steps", "200", "--out", str(c), *Q]) == 0


def test_a_record_without_per_grain_values_is_refused_naming_the_option(tmp_path, capsys):
    p = tmp_path / "p.nc"
    assert main(["--out", str(p), "--steps", "300", "--set", "output.grain_fields=[]", *TINY]) == 0
    assert main(["--initial-state", f"{p}@0.1", "--out", str(tmp_path / "c.nc")]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (f"sim-run: error: --initial-state {p}: it holds no per-grain x, y, vx, vy, "
                    f"omega at t = 0.1 (its output.grain_fields is []); run it with "
                    f"output.grain_fields including x, y, vx, vy, omega (the default stores "
                    f"them all)")
    # its last record has the exact saved state, which needs no per-grain series
    assert main(["--initial-state", str(p), "--steps", "100", "--out", str(tmp_path / "d.nc"),
                 *Q]) == 0


@pytest.mark.parametrize("extra, expected", [
    (["--set", "grains.n_small=10"], "grains.n_small = 10 cannot change from 60: the grains and "
                                     "the base come from --initial-state {a}"),
    (["--set", "chute.length=20"], "chute.length = 20.0 cannot change from 12.0: the grains and "
                                   "the base come from --initial-state {a}"),
    (["--preset", "base"], "--initial-state gives the scene (its run's, with --scene and --set "
                           "on top); drop --preset"),
])
def test_what_the_state_fixes_cannot_change(tmp_path, parents, capsys, extra, expected):
    a, _ = parents
    assert main(["--initial-state", str(a), "--show-scene", *extra]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"sim-run: error: {expected.format(a=a)}"]


def test_a_time_without_a_record_is_refused(parents, capsys):
    a, _ = parents
    assert main(["--initial-state", f"{a}@0.35", "--show-scene"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"sim-run: error: --initial-state {a}: has no record at t = 0.35 (its 7 records run "
        f"from t = 0 to 0.6; the nearest are at 0.3 and 0.4)"]


def test_runs_from_piles_of_one_scene_form_one_ensemble(tmp_path):
    """Children of different piles (seeds) of one scene share a scene key and are distinct
    trajectories; children of one pile are one trajectory, whatever their seed."""
    piles = []
    for seed in (5, 6):
        p = tmp_path / f"pile{seed}.nc"
        assert main(["--out", str(p), "--steps", "0", "--seed", str(seed), "--set", "beta=0",
                     *TINY]) == 0
        piles.append(p)
    kids = {}
    for name, pile, seed in (("c5", piles[0], 1), ("c5b", piles[0], 2), ("c6", piles[1], 1)):
        out = tmp_path / f"{name}.nc"
        assert main(["--initial-state", str(pile), "--set", "beta=24", "--steps", "100",
                     "--seed", str(seed), "--out", str(out), *Q]) == 0
        kids[name] = identity.run_identity(_read(out)[0])
    assert kids["c5"]["scene_key"] == kids["c6"]["scene_key"] == kids["c5b"]["scene_key"]
    assert kids["c5"]["trajectory"] == kids["c5b"]["trajectory"] != kids["c6"]["trajectory"]
    # the same scene started from its own placement is another experiment
    scene = json.loads(_read(tmp_path / "c5.nc")[0]["scene_json"])
    assert identity.scene_key(scene) != kids["c5"]["scene_key"]


@pytest.mark.parametrize("when, extra, fault", [
    ("@0.2", ["--set", "beta=24"], "dataset-created@1:KILL"),
    ("@0.2", ["--set", "beta=24"], "step@300:KILL"),
    # the exact state under 40 x the gravity: the time-step check takes the state's own
    # speeds, not the fall from a placement (which g = 400 at this dt could not take)
    ("", ["--set", "g=400"], "step@900:KILL"),
], ids=["before-its-first-record", "mid-run", "exact-state-strong-gravity"])
def test_a_killed_run_from_a_state_resumes_to_the_same_dataset(tmp_path, parents, when, extra,
                                                                fault):
    a, _ = parents
    args = ["--initial-state", f"{a}{when}", *extra, "--steps", "500"]
    ref = tmp_path / "ref.nc"
    assert main([*args, "--out", str(ref), *Q]) == 0
    out = tmp_path / "run.nc"
    res = ks.run_with_fault([*args, "--out", str(out), *Q], fault)
    assert res.returncode == -9, res.stderr
    assert main(["--resume", str(out), "--quiet"]) == 0
    assert ks.compare_runs(ref, out) == []
    assert ks.attrs(out)["parent_run_id"] == ks.attrs(a)["run_id"]
