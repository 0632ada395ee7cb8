"""Contact forces over the row layout of the pair list, ROW_LANES pairs at a time.

The pairs are laid out in rows of grains (`sim.kernels.rows`): a chunk's ROW_LANES lanes are
ROW_LANES different grains, and its slots hold each row's pairs in turn. Per chunk, the
contact law's row pass (`sim.kernels.contact.row_terms`) computes a vector of ROW_LANES
pairs at a time, one lane a row, with no branch (slots out of contact, the padding
included, give zero terms): the lanes' grains are loaded once a chunk, their force sums
stay in registers, and only the partners' data are gathered. With the noalias attribute
(`sim.kernels._jit.simd`) LLVM vectorises it, 8 pairs a vector on AVX-512 (packed vsqrtpd /
vdivpd: `scripts/bench_step.py` checks the assembly). The partners' terms go through a
buffer that stays in the L1 cache (ROW_PIECE rows' pairs at a time) and are added to the
partners by a scalar loop, slot by slot; then the lanes' sums are added to their grains.
The order of the additions is fixed by the layout (chunk by chunk: the partners in slot
order, then the lanes), so a grain's forces are summed in the same order on any number of
threads.

What a pair needs besides the positions and velocities is computed once per neighbour build
(`sim.kernels.neighbors.build_pairs`, `sim.kernels.rows.build_rows`): the periodic shift of
its x separation, (R_i + R_j)**2, R_a / (R_i + R_j) for the row's grain a and the law's own
constants. x must then not be wrapped between builds, and it is not (the drift leaves it
continuous; the build wraps it). Fixed base disks receive forces too (harmless: their
inverse mass is zero), so the loops have no branch on them.

Threads (`sim.kernels.parallel`) each take a run of chunks. A grain touched by the chunks of
two threads (as a lane or as a partner) is marked at the build (``mask``, and the chunks
that touch one in ``chunk_flags``); its terms are not added by the threads but set aside in
``defer`` and added after them in the serial order: the forces do not depend on the number
of threads, bit for bit.
"""

import numpy as np

from sim.kernels import contact
from sim.kernels._jit import helper, inline, simd
from sim.kernels.layout import CACHE_LINE, ROW_LANES, ROW_PIECE
from sim.kernels.prefetch import prefetch

# Columns of the force buffer: the slots of one piece of a chunk.
PIECE_SLOTS = ROW_PIECE * ROW_LANES
# How far ahead the row pass prefetches the grain arrays: 256 grains, two windows of the
# layout's ordering (`sim.kernels.rows.SORT_WINDOW`), within which a chunk's lanes may be any
# of the window's grains.
PREFETCH_CHUNKS = 32
# ... on chutes of this many grains or more: below it the grain arrays stay in the caches
# (the long-chute table costs the same a grain-step at 2,020 and 20,200 grains without it),
# and the prefetches would only add instructions.
PREFETCH_MIN_GRAINS = 50_000


def buffer_size(n_terms: int, n_sums: int) -> int:
    """Doubles of one thread's force buffer: a piece's terms, then the lanes' sums and
    their least r**2 - deep2 r_c**2 (`row_forces`); rounded up to whole cache lines, so
    that the threads' buffers, rows of one array aligned to a line
    (`sim.kernels.layout.line_aligned_zeros`), share no line."""
    doubles = n_terms * PIECE_SLOTS + (n_sums + 1) * ROW_LANES
    per_line = CACHE_LINE // 8
    return -(-doubles // per_line) * per_line


@inline
def buffer_parts(law, buf):
    """A thread's force buffer (`buffer_size`) as `row_forces` takes it: the piece's terms,
    then the lanes' sums (two arguments, so that the noalias attribute covers each)."""
    width = contact.n_terms(law) * PIECE_SLOTS
    return buf[:width], buf[width:]


@inline
def deep_pair(rows, slot):
    """The pair in ``slot`` of the layout (`row_forces`'s deep answer), or -1 for none."""
    return np.int64(rows.pair[slot]) if slot >= 0 else -1


@simd
def row_forces(law, g, rows, c0, c1, deep2, buf, acc, flags, mask, defer, defer_grain, slot):
    """Add the forces of chunks c0 <= c < c1 of the row layout (terms of grains marked in
    ``mask``, in chunks with ``flags`` set, go to ``defer`` from slot on); returns (the
    last slot closer than sqrt(deep2) r_c or -1, the next free defer slot)."""
    m = g.n_mobile
    n_sums = contact.n_sums(law)
    deep_row = n_sums * ROW_LANES
    # A term for a grain marked in ``mask`` goes to slot ``slot`` of defer (rows of cap; the
    # build counted the slots and the caller grew defer to fit). Written out at both places,
    # not as an inlined helper: Numba gave such a helper's array arguments two reference-
    # count calls each, with a vzeroupper and the vector constants reloaded after them, per
    # term (2,020 grains on two threads: one thread's half of the chunks took 18 of the 26
    # us all of them take on one thread).
    cap = defer_grain.size
    far = m >= PREFETCH_MIN_GRAINS
    for lane in range(ROW_LANES):
        acc[deep_row + lane] = 0.0
    for c in range(c0, c1):
        s0 = np.uint64(rows.start[c])
        length = (rows.start[c + 1] - rows.start[c]) // ROW_LANES
        r0 = np.uint64(c * ROW_LANES)
        shared = flags[c] != 0
        if far:  # the grains of the chunks PREFETCH_CHUNKS on (`sim.kernels.prefetch`)
            ahead = np.uint64(min((c + PREFETCH_CHUNKS) * ROW_LANES, m - 1))
            prefetch(g.x, ahead)
            prefetch(g.y, ahead)
            prefetch(g.vdx, ahead)
            prefetch(g.vdy, ahead)
            prefetch(g.fx, ahead)
            prefetch(g.fy, ahead)
            if contact.rotates(law):
                prefetch(g.wd, ahead)
                prefetch(g.torque, ahead)
        for q in range(n_sums * ROW_LANES):
            acc[q] = 0.0
        for q0 in range(0, length, ROW_PIECE):
            q1 = min(q0 + ROW_PIECE, length)
            contact.row_terms(law, g, rows, s0, q0, q1, r0, deep2, buf, PIECE_SLOTS, acc)
            piece0 = s0 + np.uint64(q0 * ROW_LANES)
            for t in range(np.uint64(0), np.uint64((q1 - q0) * ROW_LANES)):  # (unsigned)
                j = rows.j[piece0 + t]
                terms = contact.j_terms(law, buf, t, PIECE_SLOTS)
                if shared and mask[j]:  # set aside (see above)
                    if slot < cap:
                        defer_grain[slot] = j
                        for q in range(len(terms)):
                            defer[q * cap + slot] = terms[q]
                    slot += 1
                else:
                    contact.add(law, g, j, terms)
        for lane in range(min(ROW_LANES, m - c * ROW_LANES)):
            a = rows.grain[r0 + np.uint64(lane)]
            sums = contact.lane_sums(law, acc, lane)
            if shared and mask[a]:
                if slot < cap:
                    defer_grain[slot] = a
                    for q in range(len(sums)):
                        defer[q * cap + slot] = sums[q]
                slot += 1
            else:
                contact.add(law, g, a, sums)
    closest = 0.0
    for lane in range(ROW_LANES):
        closest = min(closest, acc[deep_row + lane])
    return (last_deep_slot(g, rows, c0, c1, deep2) if closest < 0.0 else -1), slot


@helper
def last_deep_slot(g, rows, c0, c1, deep2):
    """The last slot of chunks c0 <= c < c1 closer than sqrt(deep2) r_c, or -1: looked for
    only when the row pass saw one (a deep overlap stops the run), so that the pass itself
    keeps a running minimum, not the slot."""
    deep = -1
    for c in range(c0, c1):
        for s in range(rows.start[c], rows.start[c + 1]):
            i = rows.grain[c * ROW_LANES + (s - rows.start[c]) % ROW_LANES]
            j = rows.j[s]
            dx = g.x[i] - g.x[j] + rows.shift[s]
            dy = g.y[i] - g.y[j]
            if dx * dx + dy * dy < deep2 * rows.rc2[s]:
                deep = s
    return deep


@helper
def add_deferred(law, g, split):
    """The terms the threads set aside (split.defer), added in slot order, which is the
    serial order of the additions."""
    defer, grain = split.defer, split.defer_grain
    cap = grain.size
    for s in range(split.defer_base[split.threads]):
        a = grain[s]
        g.fx[a] += defer[s]
        g.fy[a] += defer[cap + s]
        if contact.rotates(law):
            g.torque[a] += defer[2 * cap + s]


@inline
def zero_forces(law, g, first):
    """f (and the torques) of grains first.. set to zero."""
    for b in range(first, g.fx.size):
        g.fx[b] = 0.0
        g.fy[b] = 0.0
    if contact.rotates(law):
        for b in range(first, g.torque.size):
            g.torque[b] = 0.0
