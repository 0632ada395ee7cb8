"""Contact forces over the pair list, a block of BLOCK pairs at a time.

Per block: the contact law's block pass (`sim.kernels.contact.block`) reads the two grains
of each pair through the pair indices and writes the pair's force terms into rows of a
block buffer, with no branch (pairs out of contact get zero terms); with the noalias
attribute (`sim.kernels._jit.simd`) LLVM vectorises it, 4 pairs a vector on AVX2, 8 on
AVX-512 (packed vsqrtpd / vdivpd: `scripts/bench_step.py` checks the assembly). A scalar
loop then adds the terms to the grains (holding a grain's sums over its run of pairs on a
short list, pair by pair on a long one: `RUN_SUMS_MAX_PAIRS`). The law arithmetic and the
order of the additions are those of a plain scalar loop over the pairs, so the forces are
bit-identical to it. The buffer (a few KB) stays in the L1 cache, at any chute size. A law
whose arithmetic is too short to pay for the buffer's stores and loads (the frictionless
one) has a scalar loop instead, taken by every block that holds no pair shared by two
threads, with the same bits.

What a pair needs besides the positions and velocities is computed once per neighbour build
(`sim.kernels.neighbors.build_pairs`): the periodic shift of its x separation, (R_i + R_j)**2,
R_i / (R_i + R_j) and the law's own constants. x must then not be wrapped between builds,
and it is not (the drift leaves it continuous; the build wraps it). Fixed base disks
receive forces too (harmless: their inverse mass is zero), so the loops have no branch on
them.

Threads (`sim.kernels.parallel`) each take a slab of the list. A grain whose pairs lie in
two slabs is flagged at the build (``flags``); its terms are not added by the threads but
copied into ``defer`` and added after them in list order, which is the order the serial
loop adds them in: the forces do not depend on the number of threads, bit for bit.
"""

import numpy as np

from sim.kernels import contact
from sim.kernels._jit import helper, inline
from sim.kernels.layout import BLOCK


# The two scatters are compiled functions of their own, called once a block, not inlined
# into `pair_forces`: Numba's inliner copies the grain and pair structures into the inlined
# body, and the reference counts of their 26 arrays were then updated around every block
# (measured: the force loop of the base scene with rotation 11 % slower; same bits).
@helper
def add_block(law, g, pairs, b0, m, buf):
    """Add the terms of pairs b0 <= k < b0 + m (columns of buf) to their grains, in list
    order.

    The build lists a grain's pairs one after another (about half the pairs share their
    first grain with the pair before), so grain i's sums are held in registers over a run
    of pairs with the same i: added through memory, each addition would wait for the store
    of the one before (measured: the force loop of the base scene with rotation 9 % faster).
    Each sum receives the same additions in the same order (j is never the run's i), so the
    bits are those of adding pair by pair."""
    cur = pairs.i[b0]
    acc = contact.load_i(law, g, cur)
    for t in range(m):
        k = b0 + np.uint64(t)
        i = pairs.i[k]
        if i != cur:
            contact.store_i(law, g, cur, acc)
            cur = i
            acc = contact.load_i(law, g, i)
        acc = contact.sum_i(law, acc, buf, t, BLOCK)
        contact.add_j(law, g, buf, t, BLOCK, pairs.j[k])
    contact.store_i(law, g, cur, acc)


@helper
def add_block_pairwise(law, g, pairs, b0, m, buf):
    """`add_block` pair by pair through memory (the same additions in the same order, so
    the same bits), for lists too long to take the run-holding branch well (`pair_forces`)."""
    for t in range(m):
        k = b0 + np.uint64(t)
        contact.add_i(law, g, buf, t, BLOCK, pairs.i[k])
        contact.add_j(law, g, buf, t, BLOCK, pairs.j[k])


@helper
def add_block_flagged(law, g, pairs, flags, b0, m, buf, defer, slot):
    """`add_block` for a block holding flagged pairs: a flagged pair's terms go to the next
    slot of defer instead, for its flagged grain(s). Returns the next free slot."""
    rows = contact.n_out(law)
    cap = defer.size // rows
    for t in range(m):
        k = b0 + np.uint64(t)
        i = pairs.i[k]
        j = pairs.j[k]
        f = flags[k]
        if f == 0:
            contact.add_i(law, g, buf, t, BLOCK, i)
            contact.add_j(law, g, buf, t, BLOCK, j)
        else:
            for q in range(rows):
                defer[q * cap + slot] = buf[q * BLOCK + t]
            if not f & 1:
                contact.add_i(law, g, buf, t, BLOCK, i)
            if not f & 2:
                contact.add_j(law, g, buf, t, BLOCK, j)
            slot += 1
    return slot


# The longest share of the list (pairs a thread) whose scatter holds grain i's sums over its
# runs (`add_block`); a longer one adds pair by pair (`add_block_pairwise`). Whether a pair
# starts a new run is a branch that the CPU predicts well only when it has seen the same
# list before: the list is the same every step between rebuilds, and a short one's pattern
# is learnt. Measured on the Zen 5 (frictional block loop with its scatter, developed
# chutes, ns a pair, runs / pairwise): 26,300 pairs 5.04 / 5.16, 32,900 pairs 5.61 / 5.21,
# 66,000 pairs 7.08 / 5.34, 3.3 million 9.03 / 7.07; 6,600 pairs (the base case) 4.69 / 5.09.
RUN_SUMS_MAX_PAIRS = 30000


@helper
def pair_forces(law, g, pairs, split, part, k0, k1, deep2, buf, slot):
    """Add the forces of pairs k0 <= k < k1, which are part ``part`` of the list (deferring
    the flagged grains' terms from slot on); returns the last pair closer than
    sqrt(deep2) r_c, or -1. A block with no flagged pair (split.block_flags, set by
    `sim.kernels.parallel.classify`: all blocks on one thread) takes the plain loop, or the
    law's scalar loop where it has one."""
    deep = -1
    runs = k1 - k0 <= RUN_SUMS_MAX_PAIRS
    first = k0 // BLOCK + part
    for b0 in range(k0, k1, BLOCK):
        m = min(BLOCK, k1 - b0)
        ub0 = np.uint64(b0)
        flagged = split.block_flags[first + (b0 - k0) // BLOCK]
        if contact.has_scalar(law) and not flagged:
            deep = max(deep, contact.scalar(law, g, pairs, ub0, m, deep2))
            continue
        deep = max(deep, contact.block(law, g, pairs, ub0, m, deep2, buf))
        if flagged:
            slot = add_block_flagged(law, g, pairs, split.flags, ub0, m, buf, split.defer, slot)
        elif runs:
            add_block(law, g, pairs, ub0, m, buf)
        else:
            add_block_pairwise(law, g, pairs, ub0, m, buf)
    return deep


@helper
def add_deferred(law, g, pairs, split):
    """The terms the threads left in split.defer, added in list order (slot order)."""
    defer = split.defer
    cap = defer.size // contact.n_out(law)
    for s in range(split.defer_base[split.threads]):
        k = split.defer_pair[s]
        f = split.flags[k]
        if f & 1:
            contact.add_i(law, g, defer, s, cap, pairs.i[k])
        if f & 2:
            contact.add_j(law, g, defer, s, cap, pairs.j[k])


@inline
def zero_forces(law, g, first):
    """f (and the torques) of grains first.. set to zero."""
    for b in range(first, g.fx.size):
        g.fx[b] = 0.0
        g.fy[b] = 0.0
    if contact.rotates(law):
        for b in range(first, g.torque.size):
            g.torque[b] = 0.0
