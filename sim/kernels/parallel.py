"""The passes of the step on several threads; the result is that of one thread, bit for bit.

- Pair-list build: the cell columns are cut into ``threads`` slabs holding equal numbers of
  grains; each slab is searched on its own thread into its own region of the pair arrays,
  and the regions are closed up in slab order, which gives exactly the serial list (the
  serial build visits the columns in the same order). Slab t's pairs are then
  split.chunk[t] <= k < split.chunk[t + 1].
- Forces: each thread adds its slab's pairs into the one set of force arrays. A grain
  touched by pairs of two slabs would be written by two threads: `classify` flags such
  grains (exactly, from the pairs near the slab boundaries), their terms are set aside by
  the threads and added after them in list order (`sim.kernels.forces`). Every grain's
  forces are thus summed in the serial order; no per-thread copies, one parallel region.
- Kicks and drift: the fixed grain blocks of `sim.kernels.integrate` shared out, a run of
  whole blocks a thread; each block keeps its own profile sums, so nothing depends on
  which thread ran it.

A step is two parallel regions (forces; kicks and drift), a rebuild one more. Threads never
change the trajectory, the profiles or the failure reports, and the engine uses the same
skeleton (`sim.kernels.advance`) with these passes.
"""

import numpy as np
from numba import prange

from sim.kernels._jit import helper, parallel_kernel
from sim.kernels.layout import BLOCK
from sim.kernels.forces import add_deferred, pair_forces
from sim.kernels.integrate import combine_parts, kick_drift_part
from sim.kernels.neighbors import search_columns, sort_into_cells


@helper
def balance_slabs(cells, grid, col):
    """Cut the n_cols cell columns into col.size - 1 slabs of (nearly) equal grain counts:
    col[t] is the first column of slab t."""
    n_cols, n_rows = grid[0], grid[1]
    threads = col.size - 1
    total = cells.start[n_cols * n_rows]
    c = 0
    col[0] = 0
    for t in range(1, threads):
        while c < n_cols and cells.start[c * n_rows] * threads < t * total:
            c += 1
        col[t] = c
    col[threads] = n_cols


@parallel_kernel
def build_pairs_parallel(law, g, pairs, cells, split, p):
    """`sim.kernels.neighbors.build_pairs` with the search split into slabs (module
    docstring), then `classify`. Returns the pair count, or (when a region overflowed) a
    capacity that fits: more than pairs.i.size. When the deferred pairs do not fit in
    split.defer, split.defer_base[threads] says how many slots are needed."""
    grid = sort_into_cells(g, cells, p)
    n_cols = grid[0]
    balance_slabs(cells, grid, split.col)
    # (inside prange, only local names are written: a store through a namedtuple field
    # there is lost in Numba's parallel lowering)
    threads = split.threads
    col, col_pair, chunk = split.col, split.col_pair, split.chunk
    region = pairs.i.size // threads
    for t in prange(threads):  # chunk[t + 1] holds slab t's count for now
        chunk[t + 1] = search_columns(law, col[t], col[t + 1], t * region, region, g, pairs,
                                      cells, p, grid, col_pair)
    worst = 0
    for t in range(threads):
        worst = max(worst, chunk[t + 1])
    if worst > region:
        return max(worst * threads, pairs.i.size + 1)
    chunk[0] = 0
    for t in range(threads):  # close up, moving down: never overwrites a later region
        src = t * region
        dst = chunk[t]
        count = chunk[t + 1]
        if dst != src:
            for k in range(count):
                pairs.i[dst + k] = pairs.i[src + k]
                pairs.j[dst + k] = pairs.j[src + k]
                pairs.shift[dst + k] = pairs.shift[src + k]
                pairs.rc2[dst + k] = pairs.rc2[src + k]
                pairs.frac[dst + k] = pairs.frac[src + k]
                for q in range(pairs.c.shape[0]):
                    pairs.c[q, dst + k] = pairs.c[q, src + k]
            for c in range(col[t], col[t + 1]):
                col_pair[c] += dst - src
        chunk[t + 1] = dst + count
    n = chunk[threads]
    col_pair[n_cols] = n
    classify(pairs, split, grid, n)
    return n


@helper
def classify(pairs, split, grid, n_pairs):
    """Flag the grains that pairs of two slabs touch (bit 0: grain i of the pair, bit 1:
    grain j) and give each flagged pair a slot, in list order (split.defer_pair; slab t's
    slots start at split.defer_base[t]).

    A grain in cell column c is touched only by pairs found from columns c - S .. c + S
    (S: the stencil's reach in columns), so only grains within S columns of a slab boundary
    C can be touched from both sides, and all their pairs are found from the 4 S columns
    C - 2 S .. C + 2 S - 1. Those pairs are scanned, each marking its grains with its slab;
    a grain with two marks is flagged. Grains in the scanned pairs but farther from the
    boundary have one mark (all their pairs are in one slab): exact, at a cost that does not
    grow with the chute.
    """
    n_cols, big_span = grid[0], grid[2]
    threads = split.threads
    col, col_pair, flags, mask = split.col, split.col_pair, split.flags, split.mask
    chunk, block_flags = split.chunk, split.block_flags
    for k in range(n_pairs):
        flags[k] = 0
    for b in range(min(n_pairs // BLOCK + threads + 1, block_flags.size)):
        block_flags[b] = 0
    reach = max(big_span, 1)
    scan = np.zeros(n_cols, np.bool_)
    slab_of = np.empty(n_cols, np.int64)
    for t in range(threads):
        for c in range(col[t], col[t + 1]):
            slab_of[c] = t
        if threads > 1:
            for d in range(-2 * reach, 2 * reach):
                scan[(col[t] + d) % n_cols] = True
    for c in range(n_cols):  # clear the marks of every grain about to be marked
        if scan[c]:
            for k in range(col_pair[c], col_pair[c + 1]):
                mask[pairs.i[k]] = 0
                mask[pairs.j[k]] = 0
    for c in range(n_cols):
        if scan[c]:
            bit = np.uint64(1) << np.uint64(slab_of[c])
            for k in range(col_pair[c], col_pair[c + 1]):
                mask[pairs.i[k]] |= bit
                mask[pairs.j[k]] |= bit
    cap = split.defer_pair.size
    slot = 0
    t_next = 0
    for c in range(n_cols):  # column order is list order: slots in list order
        while t_next < threads and col[t_next] <= c:
            split.defer_base[t_next] = slot
            t_next += 1
        if not scan[c]:
            continue
        t = slab_of[c]
        for k in range(col_pair[c], col_pair[c + 1]):
            mi = mask[pairs.i[k]]
            mj = mask[pairs.j[k]]
            f = (1 if mi & (mi - np.uint64(1)) else 0) | (2 if mj & (mj - np.uint64(1)) else 0)
            if f:
                flags[k] = f
                block_flags[chunk[t] // BLOCK + t + (k - chunk[t]) // BLOCK] = 1
                if slot < cap:
                    split.defer_pair[slot] = k
                slot += 1
    while t_next <= threads:
        split.defer_base[t_next] = slot
        t_next += 1


@parallel_kernel
def forces_parallel(law, g, pairs, split, deep2):
    """The forces of each slab on its own thread, then the set-aside terms; returns the
    last pair closer than sqrt(deep2) r_c, or -1."""
    deep_out, chunk, bufs, defer_base = split.deep, split.chunk, split.bufs, split.defer_base
    for t in prange(split.threads):
        deep_out[t] = pair_forces(law, g, pairs, split, t, chunk[t], chunk[t + 1], deep2,
                                  bufs[t], defer_base[t])
    add_deferred(law, g, pairs, split)
    deep = -1
    for t in range(split.threads):
        deep = max(deep, deep_out[t])
    return deep


@parallel_kernel
def kick_drift_parallel(law, g, p, w, threads, finish, start_next, accumulate, do_drift):
    """`sim.kernels.integrate.kick_drift` with the grain blocks shared out among the
    threads, a run of whole blocks each."""
    n_parts = min(threads, w.layer_sums.shape[0])
    for part in prange(n_parts):
        kick_drift_part(law, g, p, w, part, n_parts, finish, start_next, accumulate, do_drift)
    return combine_parts(g, w, n_parts, do_drift)
