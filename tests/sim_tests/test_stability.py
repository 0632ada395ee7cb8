"""Stress cases: every scene either stays physical or stops at its first bad step, clearly.

"Physical" (checked every few dozen steps): positions and velocities finite, no grain centre
below the base line or above the top wall (less its radius), the grain count unchanged, and
no pair overlapping by more than `sim.engine.MAX_OVERLAP` of its contact distance. "Stops
clearly": `UnstableRunError` naming the step, the grain and a cure, and (through
`Simulation`) a dataset whose records up to the failure stay readable, with
``run_status = "failed: ..."``.

The scenes bypass the validator (``scene_from_dict(..., validate=False)``), which would
refuse several of them; `scripts/stress_stability.py` runs the longer versions and draws the
stability map. About 200 grains each: a second or less per case.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.config import ConfigError, merge, scene_from_dict, stability_dt_limit
from sim.engine import MAX_OVERLAP, Engine, UnstableRunError
from sim.kernels import status as st
from sim.simulation import Simulation

LENGTH, HEIGHT = 20.0, 40.0


def stress_data(**sections) -> dict:
    base = {"name": "stress", "seed": 3,
            "grains": {"n_small": 200, "n_large": 4},
            "chute": {"length": LENGTH, "height": HEIGHT},
            "protocol": {"settle_steps": 0, "steps": 1000},
            "output": {"interval": 100}}
    return merge(base, sections)


def base_row(data: dict, y: float, n: int = 12, d: float = 1.0) -> dict:
    """n explicit grains at height y over the base, spread along the chute."""
    L = data["chute"]["length"]
    grains = [dict(x=(k + 0.37) * L / n, y=y, diameter=d) for k in range(n)]
    return merge(data, {"grains": {"explicit": grains}})


def assert_physical(eng: Engine, n0: int) -> None:
    s, ch = eng.state, eng.scene.chute
    m = s.n_mobile
    assert m == n0 and s.x.size == n0 + eng.base_x.size
    for a in (s.x, s.y, s.vx, s.vy) + ((s.omega,) if eng.rotating else ()):
        assert np.all(np.isfinite(a[:m]))
    r = s.radius[:m]
    if ch.base:
        assert s.y[:m].min() >= 0.0, f"grain {int(np.argmin(s.y[:m]))} below the base"
    if ch.top_wall:
        assert np.all(s.y[:m] <= ch.height - r + 1e-9), "grain above the top wall"
    # base disks never move
    np.testing.assert_array_equal(s.x[m:], eng.base_x)
    np.testing.assert_array_equal(s.y[m:], 0.0)
    assert eng.max_overlap() <= MAX_OVERLAP


def run_checked(data: dict, settle: int, flow: int, every: int = 50) -> Engine:
    eng = Engine(scene_from_dict(data, validate=False))
    n0 = eng.state.n_mobile
    for k in range(0, settle + flow, every):
        if k == settle:
            eng.tilt()
        eng.advance(every)
        assert_physical(eng, n0)
    return eng


# ------------------------------------------------------------------------------------------
# scenes that must run and stay physical
# ------------------------------------------------------------------------------------------
RUNS = [
    pytest.param({}, 1500, 1500, id="default"),
    pytest.param({"protocol": {"g": 100.0}}, 1500, 1500, id="strong-gravity-g100"),
    pytest.param({"protocol": {"beta_deg": 60.0}}, 1500, 3000, id="runaway-beta60"),
    pytest.param({"protocol": {"beta_deg": 89.0}}, 1500, 2000, id="runaway-beta89"),
    pytest.param({"contact": {"gamma_n": 1e4, "gamma_s": 1e4}, "protocol": {"dt": 5e-5}},
                 3000, 1000, id="stiff-damping-1e4-small-dt"),
    pytest.param({"grains": {"d_small_min": 0.2}, "protocol": {"dt": 1e-4}}, 6000, 6000,
                 id="polydisperse-0.2-1"),
    pytest.param({"grains": {"n_large": 1, "d_large": 8.0}, "chute": {"length": 40.0}},
                 2000, 2000, id="intruder-D8"),
    pytest.param({"neighbor": {"skin": 0.05}}, 1500, 1500, id="thin-skin"),
    pytest.param({"neighbor": {"skin": 2.0}}, 1500, 500, id="thick-skin"),
]


@pytest.mark.parametrize("sections,settle,flow", RUNS)
def test_stress_scene_stays_physical(sections, settle, flow):
    eng = run_checked(stress_data(**sections), settle, flow)
    assert eng.step == settle + flow


def test_runaway_flow_keeps_accelerating_physically():
    """beta = 60 on a rough base: no steady state in a short run, but nothing unphysical."""
    eng = run_checked(stress_data(protocol={"beta_deg": 60.0}), 1500, 3000)
    assert eng.state.vx[: eng.state.n_mobile].mean() > 3.0


def test_high_fliers_are_reflected_by_the_top_wall():
    data = stress_data(chute={"height": 22.0}, grains={"fill_fraction": 0.5})
    eng = Engine(scene_from_dict(data, validate=False))
    s = eng.state
    top = np.argsort(s.y[: s.n_mobile])[-30:]
    s.vy[top] = 60.0  # 0.06 d a step: below the step limit, far above the wall in 0.2 time
    s.vx[top] = 5.0
    n0 = s.n_mobile
    hit = False
    for _ in range(40):
        eng.advance(25)
        assert_physical(eng, n0)
        hit |= bool(np.any(s.vy[top] < -20.0))
    assert hit, "the fliers never came back from the wall"


def test_grains_pressed_into_the_base_pop_out():
    """Grains started 0.5 above the base line (the base disks' tops are at 0.33, contact at
    0.83): overlaps up to ~0.3 of the contact distance, pushed out within a few steps."""
    data = base_row(stress_data(), y=0.5)
    eng = Engine(scene_from_dict(data, validate=False))
    assert eng.max_overlap() > 0.2
    n0 = eng.state.n_mobile
    for _ in range(20):
        eng.advance(50)
        assert_physical(eng, n0)
    assert eng.max_overlap() < 0.15  # what is left is the weight of the row


def test_moderate_initial_overlaps_are_resolved():
    """Pairs started at 0.35 overlap (within the bound) fly apart and settle."""
    data = stress_data(chute={"length": 30.0})
    grains = []
    for k in range(10):
        x = 1.5 + 3.0 * k
        grains += [dict(x=x, y=5.0), dict(x=x + 0.65, y=5.0)]
    eng = Engine(scene_from_dict(merge(data, {"grains": {"explicit": grains}}), validate=False))
    assert eng.max_overlap() == pytest.approx(0.35)
    n0 = eng.state.n_mobile
    for _ in range(40):
        eng.advance(50)
        assert_physical(eng, n0)


# ------------------------------------------------------------------------------------------
# scenes that must stop at the first bad step, with a clear message
# ------------------------------------------------------------------------------------------
FAILS = [
    pytest.param({"protocol": {"dt": 2e-2}}, st.TOO_FAST, "dt <=", id="dt-far-too-large"),
    pytest.param({"protocol": {"dt": 5e-3}}, st.TOO_FAST, "dt <=", id="dt-above-estimate"),
    # above the calibrated estimate (2.67e-3 here), below the damping-only one (3.33e-3)
    pytest.param({"protocol": {"dt": 3e-3}}, st.TOO_FAST, "dt <=",
                 id="dt-between-the-damping-and-the-calibrated-estimate"),
    pytest.param({"contact": {"gamma_n": 1e4, "gamma_s": 1e4}}, st.TOO_FAST, "dt <=",
                 id="stiff-damping-1e4"),
    pytest.param({"protocol": {"g": 1000.0}}, st.TOO_FAST, "protocol.g", id="gravity-g1000"),
    pytest.param({"grains": {"d_small_min": 0.2}}, st.TOO_FAST, "dt <=",
                 id="polydisperse-0.2-at-dt1e-3"),
]


def _check_message(exc: UnstableRunError, eng_or_scene_n: int, cure: str) -> None:
    msg = str(exc)
    assert f"(step {exc.step})" in msg and f"grain {exc.grain}" in msg, msg
    assert 0 <= exc.grain < eng_or_scene_n
    assert "Cure:" in msg and cure in msg, msg


@pytest.mark.parametrize("sections,status,cure", FAILS)
def test_unstable_scene_stops_at_first_bad_step(sections, status, cure):
    eng = Engine(scene_from_dict(stress_data(**sections), validate=False))
    n = eng.state.n
    with pytest.raises(UnstableRunError) as info:
        for _ in range(100):
            eng.advance(100)
            assert_physical(eng, eng.state.n_mobile)  # physical up to the failure
    exc = info.value
    assert exc.status & status, str(exc)
    _check_message(exc, n, cure)
    # the failing step is the first one: the engine stopped right there
    assert eng.step == exc.step or eng.step == exc.step + 1


def test_the_validator_refuses_what_the_stress_tests_bypass():
    sc = scene_from_dict(stress_data(protocol={"dt": 2e-2}), validate=False)
    assert sc.protocol.dt > stability_dt_limit(sc)[0]
    with pytest.raises(ValueError, match="protocol.dt"):
        scene_from_dict(stress_data(protocol={"dt": 2e-2}))


def test_deep_initial_overlap_is_refused_at_step_0():
    grains = [dict(x=5.0, y=5.0), dict(x=5.4, y=5.0)]  # overlap 0.6 > MAX_OVERLAP
    data = merge(stress_data(), {"grains": {"explicit": grains}})
    with pytest.raises(UnstableRunError) as info:
        Engine(scene_from_dict(data, validate=False))
    exc = info.value
    assert exc.status & st.DEEP_OVERLAP and exc.step == 0
    assert "overlap by 0.6" in str(exc) and "separate them" in str(exc)


def test_grain_pushed_deep_into_the_base_is_refused():
    data = base_row(stress_data(), y=0.15)
    with pytest.raises(UnstableRunError) as info:
        Engine(scene_from_dict(data, validate=False))
    assert info.value.status & st.DEEP_OVERLAP
    assert "base disk" in str(info.value)


def test_deep_overlap_during_the_run_is_caught():
    """Two grains thrown at each other at 90 each (0.09 d a step, within the step limit):
    the relative kinetic energy (8100) exceeds the LJ energy at the bound (~4000) and gamma_n = 0, so the
    run stops at that step rather than letting the pair pass through each other."""
    grains = [dict(x=5.0, y=5.0, vx=90.0), dict(x=7.0, y=5.0, vx=-90.0)]
    data = merge(stress_data(protocol={"gravity": False}, chute={"base": False, "top_wall": False},
                             contact={"gamma_n": 0.0}),
                 {"grains": {"explicit": grains}})
    eng = Engine(scene_from_dict(data, validate=False))
    with pytest.raises(UnstableRunError) as info:
        eng.advance(200)
    exc = info.value
    assert exc.status & st.DEEP_OVERLAP, str(exc)
    assert exc.grain in (0, 1) and 0 < exc.step < 200


def test_records_before_a_failure_stay_readable(tmp_path):
    from datasets.reader import open_run

    data = stress_data(protocol={"dt": 5e-3, "steps": 2000}, output={"interval": 10})
    out = tmp_path / "unstable.nc"
    sim = Simulation(scene_from_dict(data, validate=False), out)
    with pytest.raises(UnstableRunError) as info:
        sim.run()
    ds = open_run(out)
    try:
        assert str(ds.attrs["run_status"]).startswith("failed")
        assert f"step {info.value.step}" in str(ds.attrs["run_status"])
        n = ds.sizes["time"]
        assert n >= 2
        assert int(ds["step"].values[-1]) <= info.value.step
        y = ds["y"].values
        assert np.all(np.isfinite(y)) and y.min() >= 0.0
    finally:
        ds.close()


# ------------------------------------------------------------------------------------------
# the time-step check against the stability map (scripts/stress_stability.py): the same
# 204-grain chute, 2 time units of settling and 2 of flow at beta = 20
# ------------------------------------------------------------------------------------------

def test_the_check_uses_the_engines_own_bounds():
    from sim import engine, stability

    assert stability.MAX_OVERLAP == engine.MAX_OVERLAP
    assert stability.MAX_STEP == engine.MAX_STEP_FRACTION / 2


def _limit(sections) -> tuple[float, str | None]:
    from sim.stability import dt_limit

    dt_max, _, infeasible = dt_limit(scene_from_dict(stress_data(**sections), validate=False))
    return dt_max, infeasible


# (scene, a dt the map found failing: the check must refuse it)
MAP_FAILURES = [
    pytest.param({"contact": {"gamma_n": 0.0, "gamma_s": 0.0}}, 2.74e-3, id="gamma0"),
    pytest.param({"contact": {"gamma_n": 10.0, "gamma_s": 10.0}}, 5.32e-3, id="gamma10"),
    pytest.param({}, 3.42e-3, id="gamma100-g10"),
    pytest.param({"contact": {"gamma_n": 300.0, "gamma_s": 300.0}}, 1.13e-3, id="gamma300"),
    pytest.param({"contact": {"gamma_n": 1e3, "gamma_s": 1e3}}, 3.76e-4, id="gamma1000"),
    pytest.param({"contact": {"gamma_n": 3e3, "gamma_s": 3e3}}, 2.42e-4, id="gamma3000"),
    pytest.param({"protocol": {"g": 30.0}}, 3.42e-3, id="g30"),
    pytest.param({"protocol": {"g": 100.0}}, 1.76e-3, id="g100"),
    pytest.param({"protocol": {"g": 300.0}}, 9.09e-4, id="g300"),
    pytest.param({"protocol": {"g": 500.0}}, 7.29e-4, id="g500"),
    pytest.param({"protocol": {"damping_velocity": "predicted"}}, 1.76e-3, id="predicted"),
    pytest.param({"grains": {"d_small_min": 0.5}}, 1.41e-3, id="polydisperse-0.5"),
    # the base scene, long runs (README, "The time-step check"): 1 of 3 seeds failed at t = 234
    pytest.param({"contact": {"gamma_n": 300.0}}, 1e-3, id="gamma_n300-base-flow"),
]


@pytest.mark.parametrize("sections, failing", MAP_FAILURES)
def test_the_check_refuses_what_failed_on_the_map(sections, failing):
    dt_max, infeasible = _limit(sections)
    assert infeasible or dt_max < failing


@pytest.mark.parametrize("sections", [
    pytest.param({"protocol": {"g": 1000.0}}, id="g1000"),
    pytest.param({"contact": {"gamma_n": 0.0, "gamma_s": 0.0}, "protocol": {"g": 100.0}},
                 id="gamma0-g100"),
])
def test_a_load_no_dt_can_take_is_refused_whatever_the_dt(sections):
    """The map: deep overlaps even at dt = 1e-4 (the impact of the fall)."""
    _, infeasible = _limit(sections)
    assert infeasible and infeasible.startswith("protocol.g = ")
    with pytest.raises(ConfigError, match="beyond the 0.475 a run can take at any protocol.dt"):
        scene_from_dict(merge(stress_data(**sections), {"protocol": {"dt": 1e-5}}))


# The check's own limit runs: every scene on the map, at 0.95 of the limit the check gives
# it, stays physical through the fall, the settling and the flow.
@pytest.mark.parametrize("sections", [
    pytest.param({"contact": {"gamma_n": 0.0, "gamma_s": 0.0}}, id="gamma0"),
    pytest.param({}, id="default"),
    pytest.param({"contact": {"gamma_n": 1e3, "gamma_s": 1e3}}, id="gamma1000"),
    pytest.param({"protocol": {"g": 100.0}}, id="g100"),
    pytest.param({"protocol": {"g": 500.0}}, id="g500"),
    pytest.param({"protocol": {"damping_velocity": "predicted", "g": 100.0}},
                 id="predicted-g100"),
])
def test_the_largest_dt_the_check_accepts_runs(sections):
    dt_max, infeasible = _limit(sections)
    assert not infeasible
    dt = 0.95 * dt_max
    data = stress_data(**sections)
    data = merge(data, {"protocol": {"dt": dt}})
    scene_from_dict(data)  # accepted
    every = math.ceil(2.0 / dt / 20)  # 20 checks a phase; the tilt falls on one
    eng = run_checked(data, 20 * every, 20 * every, every=every)
    assert eng.tilt_step == 20 * every


def test_the_default_scenes_keep_their_time_steps():
    """The base case at its dt = 1e-3 and the measured cheaper 1.5e-3 and 2e-3 (README)."""
    from sim.presets import list_presets, preset_data

    for name in list_presets():
        scene_from_dict(preset_data(name))
    for dt in (1e-3, 1.5e-3, 2e-3):
        scene_from_dict(merge(preset_data("base"), {"protocol": {"dt": dt}}))
