"""Borrowed (uncounted) views of the kernels' arrays (`sim.kernels.borrowed`): the same
memory, no reference count, and stores through them that Numba's optimisations keep."""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from sim_scenes import small_scene_data

from sim.config import scene_from_dict
from sim.engine import Engine
from sim.kernels.borrowed import borrowed
from sim.kernels.contact_lj import LJFrictional
from sim.kernels.forces import zero_forces

Held = namedtuple("Held", ["fx", "fy", "torque", "n"])


@intrinsic
def _counted(typingctx, arr):
    """Whether an array has a memory-info pointer (what Numba counts references on)."""
    def codegen(context, builder, sig, args):
        ary = context.make_array(arr)(context, builder, value=args[0])
        return builder.icmp_unsigned("!=", ary.meminfo, cgutils.get_null_value(ary.meminfo.type))
    return types.boolean(arr), codegen


@njit
def _counted_before_and_after(a):
    return _counted(a), _counted(borrowed(a))


def test_a_borrowed_view_has_no_reference_count():
    assert _counted_before_and_after(np.ones(3)) == (True, False)


@njit(inline="always")
def _write(a, k, value):
    a[k] = value


@njit
def _write_through_view(a, k):
    v = borrowed(a)
    _write(v, k, 7.0)  # inlined, so Numba's dead-code elimination runs over this function
    return 0


@njit
def _zero_through_structure(law, held, first):
    held = borrowed(held)
    zero_forces(law, held, first)  # an inline kernel helper, as in the run loop
    return held.n


def test_stores_through_a_borrowed_array_reach_the_array():
    a = np.ones(5)
    _write_through_view(a, 3)
    np.testing.assert_array_equal(a, [1, 1, 1, 7, 1])


def test_stores_through_a_borrowed_structure_survive_inlining():
    """Without the alias rule Numba's dead-code elimination removed these stores (a view
    looked like a fresh array that nobody reads afterwards)."""
    held = Held(np.ones(5), np.ones(5), np.ones(5), 5)
    assert _zero_through_structure(LJFrictional(1.0, 1.0, 0.5), held, 2) == 5
    for a in (held.fx, held.fy, held.torque):
        np.testing.assert_array_equal(a, [1, 1, 0, 0, 0])


def test_the_base_disks_forces_are_those_of_one_evaluation():
    """The run loop zeroes the base disks' forces before each evaluation (through borrowed
    views): after many steps they are one evaluation's, not a sum over the steps."""
    eng = Engine(scene_from_dict(small_scene_data()))
    eng.advance(800)
    base = slice(eng.state.n_mobile, None)
    after_run = eng.state.fx[base].copy(), eng.state.fy[base].copy()
    eng._evaluate_forces()  # the same positions; velocities half a kick later
    fresh = eng.state.fx[base], eng.state.fy[base]
    for a, b in zip(after_run, fresh):
        assert np.abs(b).max() > 0
        np.testing.assert_allclose(a, b, rtol=0, atol=0.05 * np.abs(b).max())
