"""The multi-threaded kernel (parallel.threads > 1, sim.kernels.parallel).

It must follow the serial kernel (only the summation order of a grain's forces differs),
give the same bits whatever the number of threads that actually run it (the result depends
on the number of parts only), resume from a checkpoint bit for bit, and stop on the same
failures with the same messages.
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
                                      {"protocol": {"damping_velocity": "predicted"}}],
                         ids=["rotation", "no-rotation", "predicted"])
def test_two_parts_follow_the_serial_kernel(sections):
    serial, par = _flow(_engine(1, **sections)), _flow(_engine(2, **sections))
    assert par.parallel and not serial.parallel
    for name in _fields(serial):
        got, want = (e.in_grain_order(getattr(e.state, name)) for e in (par, serial))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-8, err_msg=name)
    # not vacuous: the parallel run did move and rebuild
    assert par.rebuilds > 5 and np.abs(par.state.vx).max() > 0.1
    got, want = par.take_profiles(), serial.take_profiles()
    assert got["profile_steps"] == want["profile_steps"] > 0
    for name in ("vx_layer", "count_layer", "count_large_layer", "area_fraction_layer"):
        np.testing.assert_allclose(got[name], want[name], rtol=0, atol=1e-8, err_msg=name)
    assert par.rebuilds == serial.rebuilds


def test_result_depends_on_the_scene_not_on_the_threads(monkeypatch):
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


@pytest.mark.parametrize("n_slabs", [3, 6, 9])
def test_parallel_build_gives_the_serial_pair_list(n_slabs):
    from sim.kernels.neighbors import build_pairs
    from sim.kernels.parallel import build_pairs_parallel
    eng = _flow(_engine(1, grains={"n_large": 12}), flow=300)
    s = eng.state
    geometry = (s.radius, s.n_mobile, eng.scene.chute.length, eng.scene.neighbor.skin,
                eng.small_radius, eng.max_radius)

    def cells():
        return eng._cell_of.copy(), eng._cell_start.copy(), eng._cell_fill.copy(), eng._cell_items.copy()

    def run(builder, cap, *extra):
        arrays = [np.zeros(cap, np.uint32), np.zeros(cap, np.uint32)] + [np.zeros(cap) for _ in range(4)]
        x, image = s.x.copy(), s.image_x.copy()
        n = builder(x, s.y, image, *geometry, *cells(), *arrays, *extra)
        return n, arrays
    n_ser, ser = run(build_pairs, eng._pair_i.size)
    slabs = np.zeros(n_slabs + 1, np.int64)
    n_par, par = run(build_pairs_parallel, eng._pair_i.size, slabs)
    assert n_par == n_ser > 100
    for a, b in zip(ser, par):
        np.testing.assert_array_equal(a[:n_ser], b[:n_ser])
    assert slabs[0] == 0 and slabs[-1] == n_ser and np.all(np.diff(slabs) > 0)
    # too small a capacity: the count returned asks for more, enough for every region
    n_small, _ = run(build_pairs_parallel, n_ser // 2, np.zeros(n_slabs + 1, np.int64))
    assert n_small > n_ser // 2
    n_fit, fit = run(build_pairs_parallel, int(n_small * 1.5) + 64, np.zeros(n_slabs + 1, np.int64))
    assert n_fit == n_ser
    np.testing.assert_array_equal(fit[1][:n_ser], ser[1][:n_ser])


@pytest.mark.parametrize("threads,sections", [
    (2, {}), (3, {"grains": {"n_large": 20, "d_large": 3.0}, "chute": {"height": 80.0}}),
    (4, {"chute": {"length": 40.0}, "grains": {"n_small": 400}}),
    (8, {})])  # 15 cell columns: 24 slabs would be too narrow, the engine takes 6
def test_slabs_of_one_phase_never_share_a_grain(threads, sections):
    """The invariant that makes the parallel force loop race-free: within each of the
    three phases, the slabs' pairs touch disjoint sets of grains (periodic wrap and big
    grains' wide stencil included)."""
    eng = _flow(_engine(threads, **sections), flow=200)
    assert eng.parallel
    slabs, n = eng._slab_start, int(eng._n_pairs[0])
    assert slabs[-1] == n
    n_slabs = slabs.size - 1
    assert n_slabs % 3 == 0 and 3 <= n_slabs <= 3 * threads
    if threads == 8:
        assert n_slabs == 6
    touched = [set(eng._pair_i[slabs[p]:slabs[p + 1]]) | set(eng._pair_j[slabs[p]:slabs[p + 1]])
               for p in range(n_slabs)]
    for phase in range(3):
        seen: set = set()
        for p in range(phase, n_slabs, 3):
            assert not (seen & touched[p]), f"slab {p} shares grains with its phase"
            seen |= touched[p]
    # and the slabs of neighbouring phases do share grains: the phases are needed
    assert touched[0] & touched[1]
