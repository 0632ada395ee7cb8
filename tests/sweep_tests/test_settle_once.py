"""Settle once: a sweep over beta settles each seed's pile once and starts every slope from
its exact saved state; each slope is then bit for bit the run that settles itself, and the
run --initial-state makes from that pile."""

from __future__ import annotations

import sys
from pathlib import Path

from sim.cli import main
from sim.sweep import execute_run, load_sweep, run_sweeps

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sim_tests"))
from kill_stress_module import load_kill_stress  # noqa: E402

ks = load_kill_stress()

TINY = {
    "grains": {"n_small": 60, "n_large": 2},
    "chute": {"length": 12.0, "height": 30.0},
    "protocol": {"settle_steps": 300, "steps": 400},
    "output": {"interval": 100, "grain_fields": ["y", "vx"]},
}
SETTLE_START = 1  # datasets.schema.EVENT_KINDS["settle_start"]


def spec(name, **extra):
    return {"name": name, "preset": "base", "seeds": 2, "set": TINY,
            "grid": {"beta": [20.0, 24.0]}, **extra}


def same_data(a, b) -> list[str]:
    """Differences in the data variables (not the event log, not the attributes)."""
    every = frozenset(ks.attrs(a)) | frozenset(ks.attrs(b))
    return ks.compare_runs(a, b, ignored_attrs=every, events=False)


def test_a_beta_sweep_settles_each_seed_once_and_every_slope_is_the_run_that_settles_itself(
        tmp_path):
    """One sweep with settle once (on a cluster) and the same runs each settling itself
    (apart, in this process: in one call the same runs would be computed once and
    linked); one test, so that the sweep runs once whatever the test workers."""
    once = load_sweep(spec("once"), tmp_path / "a")
    each = load_sweep(spec("each", settle_once=False), tmp_path / "b")
    report = run_sweeps([once], n_workers=2, progress=False, reuse=False)
    assert report.ok, [o.reason for o in report.failed]
    for run in each.runs:
        assert execute_run(run)["status"] == "completed"

    # one settle a seed: the pile's, run first; the slopes start from it
    assert [p.label for p in once.piles] == ["pile_s1", "pile_s2"] and each.piles == []
    assert report.count("completed", role="pile") == 2
    for seed in (1, 2):
        pile = next(p for p in once.piles if p.seed == seed)
        slopes = [r for r in once.runs if r.seed == seed]
        assert sum(ks.events(f)[0].count(SETTLE_START)
                   for f in [pile.path, *(r.path for r in slopes)]) == 1, seed
        for run in slopes:
            attrs = ks.attrs(run.path)
            assert attrs["pile_run_id"] == ks.attrs(pile.path)["run_id"]
            assert attrs["pile_path"] == str(Path(pile.path).resolve())
            assert "settled pile from" in ks.events(run.path)[1][0]
    for run in each.runs:  # without settle once, every run settles
        assert ks.events(run.path)[0].count(SETTLE_START) == 1

    # each slope is bit for bit the run that settles itself, with the same identity
    for a, b in zip(once.runs, each.runs):
        assert a.label == b.label and a.key == b.key  # one trajectory, reusable as either
        assert not Path(a.path).samefile(b.path)
        assert same_data(b.path, a.path) == [], a.label
        ignored = ks.IGNORED_ATTRS | {"pile_run_id", "pile_path"}
        assert ks.compare_runs(b.path, a.path, ignored_attrs=ignored, events=False) == []
        assert ks.attrs(a.path)["scene_key"] == ks.attrs(b.path)["scene_key"]

    # and equals the run --initial-state makes from its pile
    for run in once.runs:
        pile = next(p for p in once.piles if p.seed == run.seed)
        out = tmp_path / f"{run.label}.nc"
        assert main(["--initial-state", pile.path, "--set", f"beta={run.params['beta']}",
                     "--steps", "400", "--set", 'output.grain_fields=["y", "vx"]', "--out",
                     str(out), "--quiet"]) == 0
        assert same_data(run.path, out) == [], run.label
        assert ks.attrs(out)["parent_run_id"] == ks.attrs(pile.path)["run_id"]


def test_a_pile_that_cannot_serve_means_settling_again(tmp_path):
    slope = load_sweep(spec("fallback", seeds=1), tmp_path / "a").runs[1]
    result = execute_run(slope, pile=str(tmp_path / "no_such_pile.nc"))
    assert result["status"] == "completed" and result["settled"] is True
    kinds, messages = ks.events(slope.path)
    assert "settles itself: the pile" in messages[0] and kinds.count(SETTLE_START) == 1
    same_run = load_sweep(spec("fallback", seeds=1, settle_once=False), tmp_path / "b").runs[1]
    assert execute_run(same_run)["status"] == "completed"
    assert same_data(same_run.path, slope.path) == []


def test_settle_once_counts_what_it_saves(tmp_path):
    """The bundled beta sweep: one pile a seed serves its four slopes."""
    sw = load_sweep(Path(__file__).resolve().parents[2] / "sweeps" / "fig01-04_12-13_beta.toml",
                    tmp_path)
    assert len(sw.runs) == 16 and len(sw.piles) == 4
    assert all(r.pile for r in sw.runs)
    off = load_sweep(Path(__file__).resolve().parents[2] / "sweeps" / "fig01-04_12-13_beta.toml",
                     tmp_path, settle_once=False)
    assert off.piles == [] and not any(r.pile for r in off.runs)
