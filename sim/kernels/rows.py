"""The pair list laid out as rows of grains, for the vectorised force loop.

The force loop (`sim.kernels.forces`) computes ROW_LANES pairs at once, one in each lane of a
vector. Taken straight from the pair list, the eight pairs of a vector need the data of 16
grains through indexed (gather) loads, and the forces on the pairs' first grains are added
one pair at a time. Laid out in rows (`sim.kernels.layout.Rows`), the eight lanes are eight
different grains, the same for every slot of their chunk: their positions and velocities
are loaded once a chunk and their force sums stay in vector registers, so a pair costs the
gathers of its partner only (measured on the developed base flow with rotation: the force
pass 34.7 -> 24.3 us at 2,020 grains; a prototype at 202,000 grains 0.62 of the pair-list
loop's time).

The padding is what the layout costs: a chunk is as long as its longest row. Two choices
keep it small (slots a pair, developed base flow: 1.59 with every pair in its first grain's
row and the rows in grain order; 1.03 with both):
- each pair goes to the row of whichever of its grains holds fewer pairs so far, in list
  order (greedy: the rows then hold 3 or 4 pairs where they held 0 to 8); a fixed base disk
  never has a row (its pairs go to their mobile grain), so that a base disk is touched only
  by the chunks of the grains above it, which keeps the threads' shares apart (the base
  disks are stored after all the mobile grains, but lie along the whole chute);
- within each window of SORT_WINDOW grains (neighbours in storage, which is cell order) the
  rows are ordered by length, longest first, so that a chunk holds rows of one length.

Everything here is a function of the pair list and the radii alone, in a fixed order, so the
layout, and with it the forces, do not depend on the number of threads (the threaded build
shares out only the passes whose result does not depend on the split: `place_pairs`,
`fill_slots`).
"""

import numpy as np

from sim.kernels._jit import helper
from sim.kernels.layout import ROW_LANES

# Grains whose rows are ordered by length among themselves (a multiple of ROW_LANES, so
# that a window holds whole chunks and a chunk's first row is its longest): long
# enough to find rows of equal length, short enough to keep a chunk's grains neighbours.
SORT_WINDOW = 128


def capacity(pair_capacity: int, n_mobile: int) -> int:
    """Slots to allocate for a pair list of ``pair_capacity``, which the engine sizes at 1.5x
    the pairs it holds: the padding measured on the developed flows is 3-25 %, and the
    build asks for a larger list when a layout needs more."""
    return pair_capacity + ROW_LANES * n_chunks(n_mobile)


def n_chunks(n_mobile: int) -> int:
    """Chunks of the layout: the mobile grains' rows, ROW_LANES a chunk."""
    return -(-n_mobile // ROW_LANES)


@helper
def build_rows(g, pairs, rows, n_pairs):
    """Lay out pairs 0 <= k < n_pairs as rows (module docstring); returns the number of
    slots the layout needs, which may exceed the arrays (then nothing past them is stored,
    and the caller grows them and builds again). The threaded build runs the same passes
    with `place_pairs` and `fill_slots` shared out."""
    orient_pairs(g, pairs, rows, n_pairs)
    slots = order_rows(g, rows)
    if slots <= rows.j.size:
        place_pairs(pairs, rows, 0, n_pairs)
        fill_slots(g, pairs, rows, 0, rows.start.size - 1)
    return slots


@helper
def orient_pairs(g, pairs, rows, n_pairs):
    """Give each pair to a row (rows.flip) and a place in it (rows.rank), in list order;
    rows.load gets each row's length."""
    load, flip, rank = rows.load, rows.flip, rows.rank
    m = g.n_mobile
    for a in range(g.x.size):
        load[a] = 0
    # each pair to the shorter row so far (no branch on the outcome: a coin toss). The list
    # holds a grain's pairs mostly one after another: grain a's count is held over its run
    # (through memory, each pair would wait for the store of the one before)
    cur = pairs.i[0] if n_pairs > 0 else 0
    held = 0
    for k in range(n_pairs):
        a = pairs.i[k]
        b = pairs.j[k]  # b > a: a base disk (index >= n_mobile) is always b, and gets no row
        if a != cur:
            load[cur] += held
            cur = a
            held = 0
        la = load[a] + held
        lb = load[b]
        f = (lb < la) & (b < m)
        flip[k] = f
        rank[k] = lb if f else la
        held += 1 - f
        load[b] = lb + f
    if n_pairs > 0:
        load[cur] += held


@helper
def order_rows(g, rows):
    """The lanes (rows.grain: the rows by length within each window, longest first), the
    chunks' slots (rows.start) and each row's first slot (rows.place) from the rows'
    lengths; returns the number of slots."""
    r = rows
    m = g.n_mobile
    load, place = r.load, r.place
    count = np.zeros(64, np.int64)
    for w0 in range(0, m, SORT_WINDOW):  # counting sort within each window
        w1 = min(w0 + SORT_WINDOW, m)
        longest = 0
        for a in range(w0, w1):
            longest = max(longest, load[a])
        if longest >= count.size:
            count = np.zeros(longest + 1, np.int64)
        for length in range(longest + 1):
            count[length] = 0
        for a in range(w0, w1):
            count[longest - load[a]] += 1
        lane = w0
        for key in range(longest + 1):
            held = count[key]
            count[key] = lane
            lane += held
        for a in range(w0, w1):
            key = longest - load[a]
            lane = count[key]
            count[key] = lane + 1
            r.grain[lane] = a
    for lane in range(m, r.grain.size):  # lanes past the last mobile grain: no pairs
        r.grain[lane] = r.grain[m - 1]
    chunks = r.start.size - 1
    r.start[0] = 0
    for c in range(chunks):  # a chunk's first row is its longest (windows hold whole chunks)
        r.start[c + 1] = r.start[c] + load[r.grain[c * ROW_LANES]] * ROW_LANES
    for lane in range(m):
        place[r.grain[lane]] = r.start[lane // ROW_LANES] + lane % ROW_LANES
    return r.start[chunks]


@helper
def place_pairs(pairs, rows, k0, k1):
    """rows.pair of the slots of pairs k0 <= k < k1 (each slot is written by one pair:
    threads may place disjoint ranges at once)."""
    r = rows
    lanes = np.uint64(ROW_LANES)
    # unsigned indices: no negative-index test on each access
    for k in range(np.uint64(k0), np.uint64(k1)):
        row = pairs.j[k] if r.flip[k] else pairs.i[k]
        r.pair[np.uint64(r.place[row]) + np.uint64(r.rank[k]) * lanes] = k


@helper
def fill_slots(g, pairs, rows, c0, c1):
    """The slots of chunks c0 <= c < c1, in memory order, from the pairs `place_pairs` put
    there: the partner, the shift seen from the row's grain, the constants; past a row's
    pairs, inert padding (never in contact, zero terms). Reading the pair list where it
    lies and writing the slots in order costs less than the other way round, one cache
    line a slot and array (base flow, 6,600 pairs: 35 -> 28 us with the padding)."""
    r = rows
    m = np.uint64(g.n_mobile)
    lanes = np.uint64(ROW_LANES)
    n_c = r.c.shape[0]
    with_base = r.base_dx.size > 0  # mixed precision (`sim.kernels.partners`)
    for c in range(np.uint64(c0), np.uint64(c1)):
        s0 = np.uint64(r.start[c])
        length = (np.uint64(r.start[c + 1]) - s0) // lanes
        for lane in range(lanes):
            a = r.grain[c * lanes + lane]
            held = np.uint64(r.load[a]) if c * lanes + lane < m else np.uint64(0)
            for q in range(length):
                s = s0 + q * lanes + lane
                if q < held:
                    k = np.uint64(r.pair[s])
                    b = pairs.j[k]
                    flip = b == a  # the pair sits in its second grain's row
                    r.j[s] = pairs.i[k] if flip else b
                    r.shift[s] = -pairs.shift[k] if flip else pairs.shift[k]
                    r.rc2[s] = pairs.rc2[k]
                    # R_row / (R_i + R_j): the contact point's fraction of r from the row's
                    # grain (seen from j it is what the law takes as j's lever arm, r - frac
                    # r, divided by r)
                    r.frac[s] = 1.0 - pairs.frac[k] if flip else pairs.frac[k]
                    for q2 in range(n_c):
                        r.c[q2, s] = pairs.c[q2, k]
                    if with_base:
                        r.base_dx[s] = g.x[a] - g.x[r.j[s]] + r.shift[s]
                        r.base_dy[s] = g.y[a] - g.y[r.j[s]]
                else:
                    r.j[s] = a
                    r.shift[s] = 0.0
                    r.rc2[s] = 0.0
                    r.frac[s] = 0.0
                    for q2 in range(n_c):
                        r.c[q2, s] = 0.0
                    r.pair[s] = 0
                    if with_base:
                        r.base_dx[s] = 0.0
                        r.base_dy[s] = 0.0
