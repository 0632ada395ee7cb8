"""contact.precision = "mixed": the row pass reads the partners' displacements since the
pair list's build and damping velocities as float32 pairs (sim.kernels.partners).

Checked here: the packing rounds each half to float32 and nothing else; the forces are the
double pass's to float32 rounding of the displacements and velocities; a mixed run is the
same on any number of threads and restarts bit for bit; a scene in double precision is
untouched by it (its checkpoints need none of mixed precision's arrays). Conservation in
mixed precision: tests/sim_tests/test_conservation.py. Its cost in accuracy on the flows:
scripts/bench_accuracy.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from numba import njit
from sim_scenes import free_grains_data, small_scene_data

from sim.config import scene_from_dict
from sim.engine import Engine
from sim.kernels.advance import contact_forces
from sim.kernels.contact_lj import LJFrictional, LJFrictionless
from sim.kernels.partners import high_half, low_half, pack_pair


@njit
def _round_trip(a, b):
    out = np.empty((a.size, 2))
    for k in range(a.size):
        w = pack_pair(a[k], b[k])
        out[k, 0] = low_half(w)
        out[k, 1] = high_half(w)
    return out


def test_a_packed_pair_holds_each_value_rounded_to_float32():
    rng = np.random.default_rng(3)
    a = np.concatenate([rng.normal(size=500) * 10.0 ** rng.integers(-12, 3, 500),
                        [0.0, -0.0, 1e-45, -3e38, 0.1]])
    b = rng.permutation(a)
    got = _round_trip(a, b)
    np.testing.assert_array_equal(got[:, 0], a.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(got[:, 1], b.astype(np.float32).astype(np.float64))
    assert np.signbit(got[a.size - 4, 0])  # -0.0 keeps its sign


def _mixed_engine(rotation=True, **sections):
    data = small_scene_data(contact={"rotation": rotation, "precision": "mixed"}, **sections)
    return Engine(scene_from_dict(data))


@pytest.mark.parametrize("rotation", [True, False], ids=["frictional", "frictionless"])
def test_mixed_forces_are_the_double_forces_to_float32_rounding(rotation):
    """The same grains and layout through the mixed and the double row pass (the layout
    holds both the shifts and the separations at the build): equal to ~1e-6 of the largest
    force, and not equal (the float32 path is the one taken)."""
    eng = _mixed_engine(rotation)
    eng.advance(600)
    eng.tilt()
    eng.advance(300)
    s = eng.state
    m = s.n_mobile
    for _ in range(20):  # until the list is some steps old: displacements since its build
        moved = np.hypot(s.x[:m] - eng._x_build[:m], s.y[:m] - eng._y_build[:m])
        if moved.max() > 1e-3:
            break
        eng.advance(3)
    assert moved.max() > 1e-3
    law = eng._law()
    double = (LJFrictional if rotation else LJFrictionless)(*law)
    out = {}
    for name, lw in (("mixed", law), ("double", double)):
        contact_forces(lw, eng._grains(), eng._rows(), eng._split(), 0.0)
        out[name] = np.concatenate([s.fx, s.fy] + ([s.torque] if rotation else []))
    scale = np.abs(out["double"]).max()
    diff = np.abs(out["mixed"] - out["double"]).max()
    assert 0.0 < diff < 1e-5 * scale, diff / scale
    # the packed words are those of the current state, base disks included
    assert eng._pxy.size == s.n and np.all(eng._pxy[m:] == 0)


def _run(threads):
    eng = _mixed_engine(parallel={"threads": threads})
    eng.advance(500)
    eng.tilt()
    eng.advance(400)
    return eng


def test_a_mixed_run_does_not_depend_on_the_thread_count():
    """(The frictional law only: each threaded variant compiles for ~40 s, and the packing
    the threads share out, in the drift, is the same for both laws.)"""
    one, two = _run(1), _run(2)
    assert one.rebuilds == two.rebuilds > 3
    for k in ("x", "y", "vx", "vy", "fx", "fy", "omega", "torque"):
        assert getattr(one.state, k).tobytes() == getattr(two.state, k).tobytes(), k


def test_a_mixed_run_restores_bit_for_bit():
    """Mixed precision's positions at the build and separations are part of the state (the
    list is restored, not rebuilt); the packed words are not (written before each force
    evaluation)."""
    scene = _mixed_engine().scene
    a = Engine(scene)
    a.advance(300)
    arrays, scalars = a.checkpoint_state()
    assert "engine._x_build" in arrays and "engine._pxy" not in arrays
    b = Engine(scene)
    b.restore_state(arrays, json.loads(json.dumps(scalars)))
    for eng in (a, b):
        eng.advance(57)
        eng.advance(211)
    for k in ("x", "y", "vx", "vy", "omega", "fx", "fy", "torque"):
        assert getattr(a.state, k).tobytes() == getattr(b.state, k).tobytes(), k


def test_a_double_checkpoint_without_the_mixed_arrays_restores():
    """Checkpoints written before mixed precision existed lack its (in double precision:
    empty) arrays; they restore and go on as the run would have."""
    scene = scene_from_dict(small_scene_data())
    a = Engine(scene)
    a.advance(300)
    arrays, scalars = a.checkpoint_state()
    for key in ("engine._x_build", "engine._y_build", "engine._row_base_dx",
                "engine._row_base_dy", "engine._travel"):
        assert arrays.pop(key).size == 0
    assert not [k for k in scalars if "mixed" in k]  # nor a value an older one lacks
    b = Engine(scene)
    b.restore_state(arrays, scalars)
    for eng in (a, b):
        eng.advance(200)
    assert a.state.x.tobytes() == b.state.x.tobytes()


def test_a_mixed_checkpoint_does_not_fit_a_double_engine_nor_the_reverse():
    mixed = _mixed_engine()
    double = Engine(scene_from_dict(small_scene_data()))
    for src, dst in ((mixed, double), (double, Engine(mixed.scene))):
        arrays, scalars = src.checkpoint_state()
        with pytest.raises(ValueError, match="_x_build"):
            dst.restore_state(arrays, scalars)


def test_a_double_scene_has_no_mixed_arrays():
    eng = Engine(scene_from_dict(small_scene_data()))
    eng.advance(50)
    for a in (eng._x_build, eng._y_build, eng._pxy, eng._pvd, eng._row_base_dx,
              eng._row_base_dy, eng._travel):
        assert a.size == 0


def _fresh_words(eng):
    """The packed words `pack` gives for the engine's present state."""
    from sim.kernels.partners import pack

    g = eng._grains()
    held = eng._pxy.copy(), eng._pvd.copy()
    pack(g)
    fresh = eng._pxy.copy(), eng._pvd.copy()
    eng._pxy[:], eng._pvd[:] = held
    return fresh


@pytest.mark.parametrize("careful", [False, True], ids=["plain drift", "careful drift"])
def test_the_drift_and_the_build_keep_the_packed_words_of_the_state(careful):
    """In the run loop no pass packs the words before the forces: the drift writes those
    of each grain it moves (the plain and the careful path), the build those of every
    grain. Both must be what a fresh pack of the state gives."""
    from sim.kernels import integrate

    eng = _mixed_engine(protocol={"damping_velocity": "predicted"})
    eng.advance(400)
    eng.tilt()
    eng.advance(200)
    m = eng.state.n_mobile
    if careful:  # a grain's step ends above its ceiling: reflected, vy and vd_y flipped
        eng.state.y[0] = eng.scene.chute.height - eng.state.radius[0] - 1e-4
        eng.state.vy[0] = eng._vdy[0] = 1.0
    g, p = eng._grains(), eng._params()
    integrate.both_kicks_predicted(eng._law(), g, 0, m, p, False)  # the opening kick
    before = eng.state.vy[0]
    status = integrate.drift_range(g, 0, m, p)[0]
    assert status == 0 and (eng.state.vy[0] == -before) == careful
    assert np.array_equal(eng._pxy, _fresh_words(eng)[0])
    assert np.array_equal(eng._pvd, _fresh_words(eng)[1])
    assert np.count_nonzero(eng._pxy[:m]) > m / 2  # displacements since the build
    eng._rebuild()
    assert not np.any(eng._pxy)
    assert np.array_equal(eng._pvd, _fresh_words(eng)[1])


@pytest.mark.parametrize("precision", ["double", "mixed"])
def test_grains_in_free_flight_keep_small_displacements_in_mixed_precision(precision):
    """Two grains flying side by side never change their separation, so the displacement
    criterion never rebuilds the list; mixed precision rebuilds it once they may have
    travelled MIXED_TRAVEL, so that float32 holds their displacements to ~3e-8."""
    from sim.kernels.partners import MIXED_TRAVEL

    grains = [dict(x=2.0, y=10.0, vx=0.7, vy=0.3), dict(x=2.0, y=11.5, vx=0.7, vy=0.3)]
    data = free_grains_data(grains)
    data["contact"] = {"precision": precision}
    eng = Engine(scene_from_dict(data))
    eng.advance(1)
    built = eng.rebuilds
    worst = 0.0
    for _ in range(30):
        eng.advance(100)
        if precision == "mixed":
            s = eng.state
            worst = max(worst, float(np.hypot(s.x[:2] - eng._x_build[:2],
                                              s.y[:2] - eng._y_build[:2]).max()))
    step = eng._params().dt * np.hypot(0.7, 0.3)
    if precision == "double":
        assert eng.rebuilds == built
    else:  # a build every MIXED_TRAVEL / step steps
        assert eng.rebuilds - built == int(3000 * step / MIXED_TRAVEL)
        assert MIXED_TRAVEL - 100 * step < worst <= MIXED_TRAVEL


def test_a_restore_keeps_the_travel_since_the_build():
    """The travel bound is part of the state: a run restored half-way to its next build by
    travel rebuilds where the uninterrupted one does (the two grains in free flight, whose
    builds only the bound makes)."""
    grains = [dict(x=2.0, y=10.0, vx=0.7, vy=0.3), dict(x=2.0, y=11.5, vx=0.7, vy=0.3)]
    data = free_grains_data(grains)
    data["contact"] = {"precision": "mixed"}
    scene = scene_from_dict(data)
    a = Engine(scene)
    a.advance(700)
    assert 0.3 < a._travel[0] < 1.0
    arrays, scalars = a.checkpoint_state()
    b = Engine(scene)
    b.restore_state(arrays, json.loads(json.dumps(scalars)))
    for eng in (a, b):
        eng.advance(2000)
    assert a.rebuilds == b.rebuilds and a.rebuilds >= 3
    assert a.state.x.tobytes() == b.state.x.tobytes()


@pytest.mark.parametrize("damping", ["half_step", "predicted"])
def test_a_damped_frictional_collision_ends_as_in_double_precision(damping):
    """A run-level check of the packed damping velocities: an oblique damped collision of a
    small and a large disk (normal damping and the transverse force, both fed by vd) ends
    with the velocities and spins of the double run to float32 rounding; a word one step
    stale would be off by dt-sized relative amounts."""
    grains = [dict(x=5.0, y=10.0, vx=1.5, vy=0.0, diameter=1.0),
              dict(x=6.5, y=10.45, vx=-0.5, vy=0.0, diameter=2.0)]
    out = {}
    for precision in ("double", "mixed"):
        data = free_grains_data(grains)
        data["contact"] = {"precision": precision}
        data["protocol"]["damping_velocity"] = damping
        eng = Engine(scene_from_dict(data))
        eng.advance(1500)
        s = eng.state
        out[precision] = np.concatenate([s.vx[:2], s.vy[:2], s.omega[:2]])
    assert np.abs(out["double"][4:]).max() > 0.05  # the collision spun the disks
    diff = np.abs(out["mixed"] - out["double"]).max()
    assert 0.0 < diff < 1e-6, diff
