"""The force loop's row pass: vectorised where Numba has the noalias flag, and the same
forces, bit for bit, as the same code compiled as a plain scalar loop (the fallback); and
the kick and drift loops' vectorisation.

Only the machine code is inspected here, never the clock (speed: scripts/bench_step.py).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from numba import njit
from sim_scenes import small_scene_data

from sim.config import scene_from_dict
from sim.engine import Engine
from sim.kernels import _jit
from sim.kernels.forces import PIECE_SLOTS, row_forces


def _row_args(eng: Engine, first=0, last=None):
    """`row_forces`'s arguments for chunks first..last of the engine's layout (serial: no
    grain set aside), with a buffer of its own."""
    rows, split = eng._rows(), eng._split()
    width = eng._n_terms * PIECE_SLOTS
    buf = np.zeros_like(split.bufs[0])
    last = rows.start.size - 1 if last is None else last
    return (eng._law(), eng._grains(), rows, first, last, 0.0, buf[:width], buf[width:],
            split.chunk_flags, split.mask, split.defer, split.defer_grain, 0)


def _engine(rotation: bool, precision: str = "double") -> Engine:
    """Some 800 grains, settled: most listed pairs in contact."""
    eng = Engine(scene_from_dict(small_scene_data(contact={"rotation": rotation,
                                                           "precision": precision},
                                                  grains={"n_small": 800, "n_large": 8},
                                                  chute={"length": 40.0, "height": 60.0})))
    eng.advance(1500)
    return eng


def _forces(eng: Engine, fn, pieces=1):
    """The forces fn (a compiled `row_forces`) adds from zero, over the chunks in
    ``pieces`` calls."""
    g = eng._grains()
    for a in (g.fx, g.fy, g.torque):
        a[:] = 0.0
    chunks = eng._rows().start.size - 1
    cuts = np.linspace(0, chunks, pieces + 1).astype(int)
    for c0, c1 in zip(cuts[:-1], cuts[1:]):
        fn(*_row_args(eng, c0, c1))
    return np.concatenate([g.fx.copy(), g.fy.copy(), g.torque.copy()])


@pytest.mark.skipif(not _jit.NOALIAS, reason="this Numba has no noalias flag: scalar fallback")
@pytest.mark.parametrize("precision", ["double", "mixed"])
@pytest.mark.parametrize("rotation", [True, False], ids=["frictional", "frictionless"])
def test_row_pass_is_vectorised(rotation, precision):
    eng = _engine(rotation, precision)
    ops = _jit.packed_ops(row_forces, *_row_args(eng))
    assert ops["vdivpd"] >= 1 and ops["vfmadd"] >= 1, ops
    if rotation:  # the frictional law needs r itself: a packed square root
        assert ops["vsqrtpd"] >= 1, ops


@pytest.mark.parametrize("rotation", [True, False], ids=["frictional", "frictionless"])
def test_row_pass_prefetches_the_grains_ahead(rotation):
    """Prefetch instructions for the grain arrays are in the row pass's machine code (the
    partners are read through indices, which the hardware prefetchers do not follow)."""
    eng = _engine(rotation)
    asm = _jit.fresh_asm(row_forces, *_row_args(eng))
    assert len(re.findall(r"\bprefetch\w*\s", asm)) >= (8 if rotation else 6)


def test_prefetch_changes_no_value():
    from sim.kernels.prefetch import prefetch

    @njit
    def touched(a):
        total = 0.0
        for i in range(a.size):
            prefetch(a, min(i + 64, a.size - 1))
            total += a[i]
        return total

    a = np.arange(1000.0)
    before = a.copy()
    assert touched(a) == a.sum() and np.array_equal(a, before)


@pytest.mark.parametrize("rotation", [True, False], ids=["frictional", "frictionless"])
def test_row_pass_compiled_scalar_gives_the_same_forces(rotation):
    """The fallback (the same source without noalias) and the vectorised pass agree bit for
    bit: the vector lanes do the scalar arithmetic, rounding included."""
    eng = _engine(rotation)
    plain = njit(error_model="numpy", fastmath=_jit.FASTMATH)(row_forces.py_func)
    vectorised = _forces(eng, row_forces)
    assert np.count_nonzero(vectorised) > eng.state.n_mobile / 2  # contacts: nonzero forces
    np.testing.assert_array_equal(_forces(eng, plain), vectorised)


@pytest.mark.parametrize("rotation", [True, False], ids=["frictional", "frictionless"])
def test_chunk_boundaries_between_calls_change_nothing(rotation):
    """A thread's share of the chunks is a call of its own: cutting the layout into calls
    (as the threads do) gives the forces of one call, bit for bit."""
    eng = _engine(rotation)
    np.testing.assert_array_equal(_forces(eng, row_forces, pieces=7),
                                  _forces(eng, row_forces))


@pytest.mark.parametrize("extra", [{}, {"protocol": {"damping_velocity": "predicted"}},
                                   {"contact": {"rotation": False}}],
                         ids=["half_step", "predicted", "frictionless"])
def test_kicks_between_profile_samples_give_the_same_trajectory(extra):
    """Steps without a profile sample kick in one vectorised loop (`both_kicks`); with a
    sample every step, every step kicks in three passes (closing kick, layer sums, opening
    kick). Same arithmetic: same bits."""
    def final(stride):
        data = small_scene_data(**extra) if extra else small_scene_data()
        data.setdefault("output", {})["profile_stride"] = stride
        eng = Engine(scene_from_dict(data))
        eng.advance(600)
        eng.tilt()
        eng.advance(900)
        return [eng.in_grain_order(getattr(eng.state, k)).copy() for k in ("x", "y", "vx", "vy")]

    for a, b in zip(final(1), final(7)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(not _jit.NOALIAS, reason="this Numba has no noalias flag: scalar fallback")
@pytest.mark.parametrize("kick, closing", [("both_kicks", True), ("both_kicks", False),
                                           ("both_kicks_predicted", True),
                                           ("both_kicks_predicted", False), ("closing_kick", None)])
def test_the_kicks_are_vectorised(kick, closing):
    from sim.kernels import integrate

    eng = _engine(True)
    args = (eng._law(), eng._grains(), 0, 64, eng._params())
    args += () if closing is None else (closing,)
    asm = _jit.fresh_asm(getattr(integrate, kick), *args)
    assert len(re.findall(r"\bv(add|mul)pd\s+[^\n]*" + _jit.VECTOR_REGISTER, asm)) >= 4


def test_profile_stride_is_at_most_the_record_interval():
    sc = scene_from_dict({"output": {"interval": 4}})
    assert sc.output.profile_stride == 4
    assert scene_from_dict({}).output.profile_stride == 10
    assert scene_from_dict({"output": {"profile_stride": 3}}).output.profile_stride == 3


@pytest.mark.skipif(not _jit.NOALIAS, reason="this Numba has no noalias flag: scalar fallback")
@pytest.mark.parametrize("loop", ["needs_care", "move"])
def test_the_plain_drift_is_vectorised(loop):
    from sim.kernels import integrate

    eng = _engine(True)
    asm = _jit.fresh_asm(getattr(integrate, loop), eng._grains(), 0, 64, eng._params())
    assert len(re.findall(r"\bv(add|mul)pd\s+[^\n]*" + _jit.VECTOR_REGISTER, asm)) >= 2


def _drift_both_ways(eng: Engine):
    """The drift of every mobile grain by the plain path (`drift_range`) and by the careful
    loop, each on its own copy of the state: (status, bad, x, y, vy, the band ranges after
    the move, the largest squared moves along x and y) of each."""
    from sim.kernels import integrate

    out = []
    for fn in (integrate.drift_range, integrate.drift_careful):
        g = eng._grains()
        g = g._replace(**{k: getattr(g, k).copy() for k in ("x", "y", "vy", "vdy")})
        status, bad, move_x2, move_y2 = fn(g, 0, g.n_mobile, eng._params())
        bands = eng._work().band_range.copy()
        integrate.reset_bands(bands)
        integrate.widen_bands(g, 0, g.n_mobile, eng._params(), bands)
        out.append((status, bad, g.x, g.y, g.vy, bands, np.array([move_x2, move_y2])))
    return out


def test_the_plain_and_the_careful_drift_give_the_same_bits():
    from sim.kernels import integrate

    eng = _engine(True)
    care, move_x2, move_y2 = integrate.needs_care(eng._grains(), 0, eng.state.n_mobile,
                                                  eng._params())
    assert not care
    m, dt = eng.state.n_mobile, eng._params().dt
    # the largest squared steps along x and y, exactly (through their bits)
    assert move_x2 == ((dt * eng.state.vx[:m]) ** 2).max() > 0
    assert move_y2 == ((dt * eng.state.vy[:m]) ** 2).max() > 0
    (s1, b1, *plain), (s2, b2, *careful) = _drift_both_ways(eng)
    assert (s1, b1) == (s2, b2) == (0, -1)
    for a, b in zip(plain, careful):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("case", ["above the wall", "not finite", "below the base", "too fast"])
def test_a_grain_needing_care_takes_the_careful_path(case):
    from sim.kernels import integrate
    from sim.kernels.status import BELOW_BASE, NONFINITE, OK, TOO_FAST

    eng = _engine(True)
    s, p, k = eng.state, eng._params(), 37
    g = eng._grains()
    if case == "above the wall":
        g.y[k] = p.top - g.radius[k] - 1e-4
        g.vy[k] = 0.05 / p.dt * g.radius[k]  # a step of 0.05 R: crosses the wall, not too fast
    elif case == "not finite":
        g.vx[k] = np.nan
    elif case == "below the base":
        g.y[k] = 1e-4
        g.vy[k] = -0.05 / p.dt * g.radius[k]
    else:
        g.vx[k] = 0.2 / p.dt * g.radius[k]
    assert integrate.needs_care(g, 0, s.n_mobile, p)[0]
    (s1, b1, *plain), (s2, b2, *careful) = _drift_both_ways(eng)
    if case != "not finite":  # the careful loop's largest moves are the plain test's
        assert np.array_equal(plain[-1], careful[-1]) and plain[-1].min() > 0
    plain, careful = plain[:-1], careful[:-1]
    expected = {"above the wall": OK, "not finite": NONFINITE, "below the base": BELOW_BASE,
                "too fast": TOO_FAST}[case]
    assert s1 == s2 == expected and b1 == b2 == (-1 if expected == OK else k)
    for a, b in zip(plain, careful):
        assert np.array_equal(a, b, equal_nan=True)
    if case == "above the wall":  # reflected: below the wall, moving down
        assert plain[1][k] < p.top - g.radius[k] and plain[2][k] < 0.0
