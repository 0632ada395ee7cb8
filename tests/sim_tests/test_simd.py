"""The force loop's block passes: vectorised where Numba has the noalias flag, and the same
forces, bit for bit, as the same code compiled as a plain scalar loop (the fallback).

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
from sim.kernels import _jit, contact, contact_lj
from sim.kernels.forces import RUN_SUMS_MAX_PAIRS, add_block, pair_forces
from sim.kernels.layout import BLOCK

BLOCKS = {True: contact_lj.frictional_block, False: contact_lj.frictionless_block}


def _block_args(eng: Engine):
    """A block pass's arguments for the engine's first block of pairs (its own buffer)."""
    buf = np.zeros(contact_lj.FRICTIONAL.n_out * BLOCK)
    return eng._law(), eng._grains(), eng._pairs(), np.uint64(0), BLOCK, 0.0, buf


def _engine(rotation: bool) -> Engine:
    """Some 800 grains: a few blocks of pairs, the last one partial."""
    eng = Engine(scene_from_dict(small_scene_data(contact={"rotation": rotation},
                                                  grains={"n_small": 800, "n_large": 8},
                                                  chute={"length": 40.0, "height": 60.0})))
    eng.advance(1500)  # settled: most listed pairs in contact
    return eng


@pytest.mark.skipif(not _jit.NOALIAS, reason="this Numba has no noalias flag: scalar fallback")
@pytest.mark.parametrize("rotation", [True, False], ids=["frictional", "frictionless"])
def test_block_pass_is_vectorised(rotation):
    eng = _engine(rotation)
    ops = _jit.packed_ops(BLOCKS[rotation], *_block_args(eng))
    assert ops["vdivpd"] >= 1 and ops["vfmadd"] >= 1, ops
    if rotation:  # the frictional law needs r itself: a packed square root
        assert ops["vsqrtpd"] >= 1, ops


@pytest.mark.parametrize("rotation", [True, False], ids=["frictional", "frictionless"])
def test_block_pass_compiled_scalar_gives_the_same_forces(rotation):
    """The fallback (the same source without noalias) and the vectorised pass agree bit for
    bit: the vector lanes do the scalar arithmetic, rounding included."""
    eng = _engine(rotation)
    law, g, pairs = eng._law(), eng._grains(), eng._pairs()
    plain = njit(error_model="numpy", fastmath=_jit.FASTMATH)(BLOCKS[rotation].py_func)
    n = int(pairs.count[0])
    assert n > 2 * BLOCK and n % BLOCK  # several blocks, the last one partial

    def terms(block):
        out = []
        for b0 in range(0, n, BLOCK):
            buf = np.zeros(contact_lj.FRICTIONAL.n_out * BLOCK)
            block(law, g, pairs, np.uint64(b0), min(BLOCK, n - b0), 0.0, buf)
            out.append(buf)
        return np.concatenate(out)
    vectorised = terms(BLOCKS[rotation])
    np.testing.assert_array_equal(terms(plain), vectorised)
    assert np.count_nonzero(vectorised[:BLOCK]) > BLOCK / 4  # in contact: nonzero terms


def test_forces_of_the_block_loop_are_those_of_a_pair_by_pair_loop():
    """Block boundaries change nothing: all pairs in one call or pair by pair. In blocks,
    the scatter holds a grain's sums in registers over its run of pairs (`add_block`); one
    pair a call, every term goes through memory."""
    eng = _engine(True)
    law, g, pairs, split = eng._law(), eng._grains(), eng._pairs(), eng._split()
    n = int(pairs.count[0])
    first = pairs.i[:n]
    assert np.mean(first[1:] == first[:-1]) > 0.3  # runs of pairs sharing their first grain
    forces = []
    for step in (n, 1):
        for a in (g.fx, g.fy, g.torque):
            a[:] = 0.0
        for k0 in range(0, n, step):
            pair_forces(law, g, pairs, split, 0, k0, min(k0 + step, n), 0.0, split.bufs[0], 0)
        forces.append(np.concatenate([g.fx.copy(), g.fy.copy(), g.torque.copy()]))
    np.testing.assert_array_equal(forces[0], forces[1])


def test_a_list_too_long_for_run_sums_is_added_pair_by_pair_with_the_same_bits():
    """A share of the list longer than RUN_SUMS_MAX_PAIRS takes the pairwise scatter in
    `pair_forces`; its forces equal those of the run-holding scatter over the same blocks."""
    eng = Engine(scene_from_dict(small_scene_data(
        grains={"n_small": 22000, "n_large": 220, "fill_fraction": 0.5},
        chute={"length": 600.0, "height": 70.0})))
    eng.advance(1500)  # half a second: ~43,000 pairs
    law, g, pairs, split = eng._law(), eng._grains(), eng._pairs(), eng._split()
    n = int(pairs.count[0])
    assert n > RUN_SUMS_MAX_PAIRS
    forces = []
    for run in (lambda: pair_forces(law, g, pairs, split, 0, 0, n, 0.0, split.bufs[0], 0),
                lambda: _forces_via_blocks(law, g, pairs, n, split.bufs[0])):
        for a in (g.fx, g.fy, g.torque):
            a[:] = 0.0
        run()
        forces.append(np.concatenate([g.fx.copy(), g.fy.copy(), g.torque.copy()]))
    np.testing.assert_array_equal(forces[0], forces[1])


@njit(error_model="numpy", fastmath=_jit.FASTMATH)
def _forces_via_blocks(law, g, pairs, n, buf):
    for b0 in range(0, n, BLOCK):
        m = min(BLOCK, n - b0)
        contact.block(law, g, pairs, np.uint64(b0), m, 0.0, buf)
        add_block(law, g, pairs, np.uint64(b0), m, buf)


def test_frictionless_scalar_loop_gives_the_forces_of_its_block_pass():
    """The frictionless law's scalar loop (taken by blocks no thread shares) and its block
    pass with the scatter (taken by blocks a thread shares) add the same bits."""
    eng = _engine(False)
    law, g, pairs, split = eng._law(), eng._grains(), eng._pairs(), eng._split()
    n = int(pairs.count[0])
    forces = []
    for via_blocks in (False, True):
        g.fx[:] = 0.0
        g.fy[:] = 0.0
        if via_blocks:
            _forces_via_blocks(law, g, pairs, n, np.zeros(contact_lj.FRICTIONAL.n_out * BLOCK))
        else:
            pair_forces(law, g, pairs, split, 0, 0, n, 0.0, split.bufs[0], 0)
        forces.append(np.concatenate([g.fx.copy(), g.fy.copy()]))
    assert np.count_nonzero(forces[0]) > n / 4
    np.testing.assert_array_equal(forces[0], forces[1])


@pytest.mark.parametrize("extra", [{}, {"protocol": {"damping_velocity": "predicted"}},
                                   {"contact": {"rotation": False}}],
                         ids=["half_step", "predicted", "frictionless"])
def test_kicks_between_profile_samples_give_the_same_trajectory(extra):
    """Steps without a profile sample kick in their own vectorised loop (`both_kicks`); with
    a sample every step the general loop does every kick. Same arithmetic: same bits."""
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
@pytest.mark.parametrize("kick", ["both_kicks", "both_kicks_predicted"])
def test_kicks_without_a_profile_sample_are_vectorised(kick):
    from sim.kernels import integrate

    eng = _engine(True)
    asm = _jit.fresh_asm(getattr(integrate, kick), eng._law(), eng._grains(), 0, 64, eng._params())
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
    loop, each on its own copy of the state: (status, bad, x, y, vy, band ranges) of each."""
    from sim.kernels import integrate

    out = []
    for fn in (integrate.drift_range, integrate.drift_careful):
        g = eng._grains()
        g = g._replace(**{k: getattr(g, k).copy() for k in ("x", "y", "vy", "vdy")})
        bands = eng._work().band_range.copy()
        integrate.reset_bands(bands)
        status, bad = fn(g, 0, g.n_mobile, eng._params(), bands)
        out.append((status, bad, g.x, g.y, g.vy, bands))
    return out


def test_the_plain_and_the_careful_drift_give_the_same_bits():
    from sim.kernels import integrate

    eng = _engine(True)
    assert not integrate.needs_care(eng._grains(), 0, eng.state.n_mobile, eng._params())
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
    assert integrate.needs_care(g, 0, s.n_mobile, p)
    (s1, b1, *plain), (s2, b2, *careful) = _drift_both_ways(eng)
    expected = {"above the wall": OK, "not finite": NONFINITE, "below the base": BELOW_BASE,
                "too fast": TOO_FAST}[case]
    assert s1 == s2 == expected and b1 == b2 == (-1 if expected == OK else k)
    for a, b in zip(plain, careful):
        assert np.array_equal(a, b, equal_nan=True)
    if case == "above the wall":  # reflected: below the wall, moving down
        assert plain[1][k] < p.top - g.radius[k] and plain[2][k] < 0.0
