"""The compiled run loop: n leapfrog steps per call, Python woken only at output steps.

One skeleton for every variant, specialised at compile time by the types of its arguments:
the contact law's (`sim.kernels.contact`) selects the law, and with it whether spins and
torques exist (a frictionless law has none of those arrays or that arithmetic); the split's
selects the serial or the multi-threaded passes (`sim.kernels.parallel`), which give the
same result.

One step (kick-drift-kick, the two-part leapfrog of Rapaport's book):
  1. v += dt/2 (f/m + g), omega += dt/2 tau/I        (f, tau from the previous step)
  2. x += dt v; reflect at the top wall, check the grain is physical
  3. rebuild the pair list (and wrap x) if the displacements since the last build require it
  4. f, tau = contact forces at the new positions, with the half-step velocities of 1.
  5. v += dt/2 (f/m + g), omega += dt/2 tau/I
  6. every ``profile_stride`` steps: add the grains to the layer sums
Between 4 and 5, every ``stress_stride`` steps (scenes that ask for stresses), a stress
sample from the forces of 4 (`sim.kernels.stress`).
The damping forces see the velocity vd set in phase 1: v(t + dt/2) itself, or the second
order estimate v(t + dt/2) + dt/2 a(t) of v(t + dt) (``predict``; see sim.kernels.integrate).
Phases 5-6 of one step and phases 1-2 of the next run in one pass over the grains, block by
block (`sim.kernels.integrate`); the arithmetic is the same, operation for operation.

Returns (status, steps completed) and writes diagnostics into ``w.diag``. A pair closer than
sqrt(deep2) r_c stops the run in phase 4 (DEEP_OVERLAP, both grains in ``diag``). On
PAIR_OVERFLOW the step is left after phase 2; call again with ``resume = True`` once the
buffers are grown: the first step then starts at phase 3 with a rebuild.
"""

from numba.extending import overload

from sim.kernels import contact
from sim.kernels._jit import kernel
from sim.kernels.borrowed import borrowed
from sim.kernels.forces import buffer_parts, deep_pair, row_forces, zero_forces
from sim.kernels.integrate import kick_drift, store_bands
from sim.kernels.neighbors import build_pairs, store_reference
from sim.kernels.layout import Split
from sim.kernels.parallel import build_pairs_parallel, forces_parallel, kick_drift_parallel
from sim.kernels.partners import far_travelled, pack
from sim.kernels.stress import sample_stress
from sim.kernels.status import (DEEP_OVERLAP, DIAG_DEFER_NEEDED, DIAG_GRAIN, DIAG_PAIRS_NEEDED,
                                DIAG_PARTNER, DIAG_REBUILDS, DIAG_STATUS, DIAG_STEP, OK,
                                PAIR_OVERFLOW)


# The serial or the threaded passes, chosen by the type of the split (`sim.kernels.layout`:
# ``Serial`` or ``Split``) when the skeleton is compiled: a serial run compiles none of the
# threaded passes.
def rebuild(law, g, pairs, rows, cells, split, p):
    """A new pair list and its row layout (the threaded build also marks the grains two
    threads share); returns the number of pairs, which may exceed the arrays (overflow)."""


def forces(law, g, rows, split, deep2):
    """Add the contact forces (f zeroed by the kick); returns a pair closer than the overlap
    bound (that of the last such slot of the layout) or -1."""


def kicks(law, g, p, w, split, finish, start_next, accumulate, do_drift):
    """The kicks and the drift of every grain block (`sim.kernels.integrate`)."""


def _threaded(split):
    return split.instance_class is Split


@overload(rebuild)
def _rebuild(law, g, pairs, rows, cells, split, p):
    if _threaded(split):
        return lambda law, g, pairs, rows, cells, split, p: build_pairs_parallel(
            law, g, pairs, rows, cells, split, p)
    return lambda law, g, pairs, rows, cells, split, p: build_pairs(law, g, pairs, rows, cells,
                                                                    p, split.col_pair)


@overload(forces)
def _forces(law, g, rows, split, deep2):
    if _threaded(split):
        return lambda law, g, rows, split, deep2: forces_parallel(law, g, rows, split, deep2)

    def serial(law, g, rows, split, deep2):
        terms, acc = buffer_parts(law, split.bufs[0])
        deep = row_forces(law, g, rows, 0, rows.start.size - 1, deep2, terms, acc,
                          split.chunk_flags, split.mask, split.defer, split.defer_grain, 0)[0]
        return deep_pair(rows, deep)
    return serial


@overload(kicks)
def _kicks(law, g, p, w, split, finish, start_next, accumulate, do_drift):
    if _threaded(split):
        def threaded(law, g, p, w, split, finish, start_next, accumulate, do_drift):
            return kick_drift_parallel(law, g, p, w, split.threads, finish, start_next,
                                       accumulate, do_drift)
        return threaded

    def serial(law, g, p, w, split, finish, start_next, accumulate, do_drift):
        return kick_drift(law, g, p, w, finish, start_next, accumulate, do_drift)
    return serial


@kernel
def contact_forces(law, g, rows, split, deep2):
    """Zero f and add every contact force (the first step, tests, benchmarks); returns the
    index of a pair closer than sqrt(deep2) r_c, or -1."""
    g = borrowed(g)
    rows = borrowed(rows)
    split = borrowed(split)
    zero_forces(law, g, 0)
    if contact.mixed(law):  # (in the run loop the drift and the build keep them up to date)
        pack(g)
    return forces(law, g, rows, split, deep2)


@kernel
def deep_overlap(w, pairs, k, step, n_pairs):
    """Record a pair overlapping beyond the bound (the step's forces are computed, its
    closing kick is not applied) and return the status."""
    w.diag[DIAG_STATUS] = DEEP_OVERLAP
    w.diag[DIAG_GRAIN] = pairs.i[k]
    w.diag[DIAG_PARTNER] = pairs.j[k]
    w.diag[DIAG_STEP] = step
    pairs.count[0] = n_pairs
    return DEEP_OVERLAP


@kernel
def finish_rebuild(n_pairs, g, pairs, split, p, w, step):
    """After a pair-list build: count it, and either record a buffer overflow (return
    True; the caller grows the buffers and resumes) or take the new reference positions."""
    w.diag[DIAG_REBUILDS] += 1
    needed = split.defer_base[split.threads]
    if n_pairs > pairs.i.size or needed > split.defer_grain.size:
        w.diag[DIAG_STATUS] = PAIR_OVERFLOW
        w.diag[DIAG_PAIRS_NEEDED] = n_pairs
        w.diag[DIAG_DEFER_NEEDED] = needed
        w.diag[DIAG_STEP] = step
        pairs.count[0] = 0
        return True
    store_reference(g, p.period)
    store_bands(g, p.inv_band_h, w.band_range.shape[0] - 1)
    w.disp_range[0] = 0.0
    w.disp_range[1] = 0.0
    w.disp_bound[0] = 0.0
    for k in range(w.travel.size):
        w.travel[k] = 0.0
    return False


@kernel
def stopped(w, pairs, status, step, n_pairs):
    """Record a drift that found a grain outside the physical range; return the status."""
    w.diag[DIAG_STATUS] = status
    w.diag[DIAG_STEP] = step
    pairs.count[0] = n_pairs
    return status


@kernel
def advance(law, g, pairs, rows, cells, split, p, w, step0, n_steps, resume):
    if n_steps <= 0:
        return OK, 0
    # uncounted views: every helper below takes these structures (`sim.kernels.borrowed`;
    # one statement each, so that Numba's alias analysis sees what each view views)
    g = borrowed(g)
    pairs = borrowed(pairs)
    rows = borrowed(rows)
    cells = borrowed(cells)
    split = borrowed(split)
    w = borrowed(w)
    limit2 = 0.25 * p.skin * p.skin
    n_pairs = pairs.count[0]
    w.diag[DIAG_GRAIN] = -1
    if not resume:  # open the first step (with runtime flags: literal True / False would
        # compile a second copy of the passes, specialised to them)
        no, yes = resume, not resume
        st = kicks(law, g, p, w, split, no, yes, no, yes)
        if st != OK:  # pairs.count keeps its value
            return stopped(w, pairs, st, step0, n_pairs), 0
    for s in range(n_steps):
        if (resume and s == 0 or w.disp_range[0] ** 2 + w.disp_range[1] ** 2 > limit2
                or far_travelled(w)):
            n_pairs = rebuild(law, g, pairs, rows, cells, split, p)
            if finish_rebuild(n_pairs, g, pairs, split, p, w, step0 + s):
                return PAIR_OVERFLOW, s
            pairs.count[0] = n_pairs
        zero_forces(law, g, g.n_mobile)  # the base disks' (the kick zeroed the others)
        deep = forces(law, g, rows, split, p.deep2)
        if deep >= 0:
            return deep_overlap(w, pairs, deep, step0 + s, n_pairs), s
        if p.stress_stride > 0 and (step0 + s + 1) % p.stress_stride == 0:
            sample_stress(law, g, rows, p, split.bufs[0], w.stress_sums, w.base_force,
                          w.dissipation)
            w.n_stress_steps[0] += 1
        accumulate = p.n_layers > 0 and (step0 + s + 1) % p.profile_stride == 0
        more = s + 1 < n_steps
        st = kicks(law, g, p, w, split, True, more, accumulate, more)
        if accumulate:
            w.n_profile_steps[0] += 1
        if not more:
            break
        if st != OK:
            return stopped(w, pairs, st, step0 + s + 1, n_pairs), s + 1
    pairs.count[0] = n_pairs
    w.diag[DIAG_STATUS] = OK
    return OK, n_steps
