"""The multi-threaded kernel (parallel.threads > 1, sim.kernels.parallel).

It must give the serial kernel's result bit for bit (every grain's forces are summed in
the serial order; the profile sums are kept per fixed block of grains), whatever the number
of parts and of threads that actually run it, resume from a checkpoint bit for bit, and
stop on the same failures with the same messages.
"""

from __future__ import annotations

import numpy as np
import pytest
from sim_scenes import small_scene_data

import sim.engine
from sim.config import merge, scene_from_dict
from sim.engine import Engine, UnstableRunError
from sim.kernels import status as st

FIELDS = ("x", "y", "vx", "vy", "omega", "fx", "fy", "torque", "image_x")


def _engine(threads: int, validate=True, **sections) -> Engine:
    data = merge(small_scene_data(**sections), {"parallel": {"threads": threads}})
    return Engine(scene_from_dict(data, validate=validate))


def _flow(eng: Engine, settle=800, flow=400) -> Engine:
    eng.advance(settle)
    eng.tilt()
    eng.advance(flow)
    return eng


def _fields(eng: Engine):
    return [f for f in FIELDS if getattr(eng.state, f) is not None]


@pytest.mark.parametrize("sections", [{}, {"contact": {"rotation": False}},
                                      {"protocol": {"damping_velocity": "predicted"}},
                                      {"grains": {"n_small": 1400, "n_large": 14},
                                       "chute": {"length": 60.0, "height": 70.0}}],
                         ids=["rotation", "no-rotation", "predicted", "several-blocks"])
def test_two_parts_give_the_serial_result_bit_for_bit(sections):
    serial, par = _flow(_engine(1, **sections)), _flow(_engine(2, **sections))
    assert par.parallel and not serial.parallel
    for name in _fields(serial):
        np.testing.assert_array_equal(getattr(par.state, name), getattr(serial.state, name),
                                      err_msg=name)
    # not vacuous: the parallel run did move and rebuild, and set grains' terms aside
    assert par.rebuilds > 5 and np.abs(par.state.vx).max() > 0.1
    assert par._defer_base[-1] > 0
    got, want = par.take_profiles(), serial.take_profiles()
    assert got["profile_steps"] == want["profile_steps"] > 0
    for name in ("vx_layer", "count_layer", "count_large_layer", "area_fraction_layer"):
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    assert par.rebuilds == serial.rebuilds


def test_result_does_not_depend_on_the_threads_that_run_it(monkeypatch):
    """parallel.threads = 3 run on two threads and on one thread: the same bits."""
    two = _flow(_engine(3))
    monkeypatch.setattr(sim.engine.numba.config, "NUMBA_NUM_THREADS", 1)
    one = _flow(_engine(3))
    for name in _fields(two):
        np.testing.assert_array_equal(getattr(one.state, name), getattr(two.state, name), name)


def test_parallel_checkpoint_resumes_bit_for_bit():
    a = _engine(2)
    a.advance(700)
    arrays, scalars = a.checkpoint_state()
    b = _engine(2)
    b.restore_state(arrays, scalars)
    for e in (a, b):
        e.advance(450)
    for name in _fields(a):
        np.testing.assert_array_equal(getattr(a.state, name), getattr(b.state, name), name)


@pytest.mark.parametrize("sections,status", [
    ({"protocol": {"dt": 2e-2, "settle_steps": 0}}, st.TOO_FAST),
    ({"grains": {"explicit": [dict(x=5.0, y=5.0, vx=90.0), dict(x=7.0, y=5.0, vx=-90.0)]},
      "protocol": {"gravity": False}, "chute": {"base": False, "top_wall": False},
      "contact": {"gamma_n": 0.0}}, st.DEEP_OVERLAP),
], ids=["too-fast", "deep-overlap"])
def test_parallel_failures_match_the_serial_ones(sections, status):
    errors = []
    for threads in (1, 2):
        eng = _engine(threads, validate=False, **sections)
        with pytest.raises(UnstableRunError) as info:
            eng.advance(2000)
        errors.append(info.value)
    serial, par = errors
    assert par.status & status and serial.status & status
    assert (par.step, par.grain) == (serial.step, serial.grain)
    assert str(par) == str(serial)


def test_threads_is_validated():
    with pytest.raises(ValueError, match="parallel.threads"):
        scene_from_dict(merge(small_scene_data(), {"parallel": {"threads": 0}}))


@pytest.mark.parametrize("threads", [2, 3, 7])
def test_parallel_build_gives_the_serial_pair_list(threads):
    eng = _flow(_engine(1, grains={"n_large": 12}), flow=300)
    par = _flow(_engine(threads, grains={"n_large": 12}), flow=300)  # the same state
    np.testing.assert_array_equal(par.state.x, eng.state.x)
    eng._rebuild()
    par._rebuild()
    n = int(eng._n_pairs[0])
    assert int(par._n_pairs[0]) == n > 100
    for a, b in zip(eng._pair_arrays, par._pair_arrays):
        np.testing.assert_array_equal(a[:n], b[:n])
    slabs = par._slab_pair
    assert slabs[0] == 0 and slabs[-1] == n and np.all(np.diff(slabs) > 0)
    # the slabs hold (nearly) equal numbers of grains: the threads' shares of the list
    assert np.diff(slabs).min() > 0.5 * n / threads


@pytest.mark.parametrize("threads,sections", [
    (2, {}), (3, {"grains": {"n_large": 20, "d_large": 3.0}, "chute": {"height": 80.0}}),
    (4, {"chute": {"length": 40.0}, "grains": {"n_small": 400}}),
    (8, {})])  # 15 cell columns: some slabs are narrower than the stencil
def test_grains_shared_by_two_slabs_are_exactly_the_flagged_ones(threads, sections):
    """What makes the threaded force loop race-free and serial-ordered: a pair's grain is
    flagged (its terms added after the threads, in list order) exactly when pairs of two
    slabs touch it (periodic wrap and big grains' wide stencil included), and the flagged
    pairs have their slots in list order."""
    eng = _flow(_engine(threads, **sections), flow=200)
    assert eng.parallel
    slabs, n = eng._slab_pair, int(eng._n_pairs[0])
    assert slabs[-1] == n and slabs.size == threads + 1
    pi, pj = eng._pair_i[:n].astype(np.int64), eng._pair_j[:n].astype(np.int64)
    slab = np.searchsorted(slabs, np.arange(n), side="right") - 1
    touching = {}
    for k in range(n):
        for g in (pi[k], pj[k]):
            touching.setdefault(g, set()).add(slab[k])
    shared = {g for g, t in touching.items() if len(t) > 1}
    flags = eng._pair_flags[:n]
    np.testing.assert_array_equal(flags & 1 > 0, np.isin(pi, list(shared)))
    np.testing.assert_array_equal(flags & 2 > 0, np.isin(pj, list(shared)))
    assert shared, "no grain is shared: the test did not test anything"
    n_slots = int(eng._defer_base[-1])
    np.testing.assert_array_equal(eng._defer_pair[:n_slots], np.flatnonzero(flags))
    np.testing.assert_array_equal(eng._defer_base[:-1], np.searchsorted(np.flatnonzero(flags),
                                                                         slabs[:-1]))
