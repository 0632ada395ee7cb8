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
    one, many = eng._rows(), par._rows()  # and the same row layout
    slots = int(one.start[-1])
    for f in ("start", "grain"):
        np.testing.assert_array_equal(getattr(one, f), getattr(many, f))
    for f in ("j", "shift", "rc2", "frac", "c", "pair"):
        np.testing.assert_array_equal(getattr(one, f)[..., :slots], getattr(many, f)[..., :slots])
    slabs = par._slab_pair
    assert slabs[0] == 0 and slabs[-1] == n and np.all(np.diff(slabs) > 0)
    # the slabs hold (nearly) equal numbers of grains: the threads' shares of the list
    assert np.diff(slabs).min() > 0.5 * n / threads


@pytest.mark.parametrize("threads,sections", [
    (2, {}), (3, {"grains": {"n_large": 20, "d_large": 3.0}, "chute": {"height": 80.0}}),
    (4, {"chute": {"length": 40.0}, "grains": {"n_small": 400}}),
    (8, {})])  # 15 cell columns: some shares are narrower than the stencil
def test_grains_shared_by_two_threads_are_exactly_the_marked_ones(threads, sections):
    """What makes the threaded force loop race-free and serial-ordered: a grain is marked
    (its terms set aside and added after the threads, in the serial order) exactly when the
    row chunks of two threads touch it, as a lane or as a partner (periodic wrap and big
    grains included); the chunks that touch a marked grain are flagged, and each thread's
    set-aside terms start where the previous thread's end."""
    eng = _flow(_engine(threads, **sections), flow=200)
    assert eng.parallel
    rows, m = eng._rows(), eng.state.n_mobile
    part, start = eng._split_part, rows.start
    chunks = start.size - 1
    assert part[0] == 0 and part[-1] == chunks and part.size == threads + 1
    touching, per_chunk = {}, []
    for c in range(chunks):
        t = np.searchsorted(part, c, side="right") - 1
        lanes = [int(a) for a in rows.grain[8 * c: min(8 * c + 8, m)]]
        partners = [int(j) for j in rows.j[start[c]:start[c + 1]]]
        per_chunk.append((lanes, partners))
        for a in lanes + partners:
            touching.setdefault(a, set()).add(t)
    shared = {a for a, ts in touching.items() if len(ts) > 1}
    assert shared, "no grain is shared: the test did not test anything"
    np.testing.assert_array_equal(np.flatnonzero(eng._grain_mask), sorted(shared))
    terms = [sum(a in shared for a in lanes + partners) for lanes, partners in per_chunk]
    np.testing.assert_array_equal(eng._chunk_flags > 0, np.array(terms) > 0)
    ends = np.concatenate([[0], np.cumsum(terms)])
    np.testing.assert_array_equal(eng._defer_base, ends[part])
    # the shares hold (nearly) equal numbers of slots
    assert np.diff(start[part]).min() > 0.5 * start[-1] / threads

@pytest.mark.parametrize("sections", [{}, {"contact": {"rotation": False}}],
                         ids=["rotation", "no-rotation"])
@pytest.mark.parametrize("threads", [2, 3])
def test_each_threads_force_buffer_has_cache_lines_of_its_own(threads, sections):
    """Rows of the force buffers start on a cache line and are whole lines long, also after
    a checkpoint is restored (in place), so no two threads write the same line."""
    from sim.kernels.layout import CACHE_LINE, line_aligned_zeros

    eng = _engine(threads, **sections)
    restored = _engine(threads, **sections)
    restored.restore_state(*eng.checkpoint_state())
    for e in (eng, restored):
        bufs = e._bufs
        assert bufs.shape[0] == threads and bufs.flags.c_contiguous
        assert bufs.strides[0] % CACHE_LINE == 0
        for t in range(threads):
            assert bufs[t].ctypes.data % CACHE_LINE == 0, t
    for shape in [(3,), (2, 5), (4, 9)]:  # any size, and other element types
        for dtype in (np.float64, np.uint8, np.int32):
            a = line_aligned_zeros(shape, dtype)
            assert a.shape == shape and a.dtype == dtype and a.flags.c_contiguous
            assert a.ctypes.data % CACHE_LINE == 0 and not a.any()
