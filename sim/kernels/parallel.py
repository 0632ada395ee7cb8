"""The passes of the step on several threads; the result is that of one thread, bit for bit.

- Pair-list build: the cell columns are cut into ``threads`` slabs holding equal numbers of
  grains; each slab is searched on its own thread into its own region of the pair arrays,
  and the regions are closed up in slab order, which gives exactly the serial list (the
  serial build visits the columns in the same order). Slab t's pairs are then
  split.chunk[t] <= k < split.chunk[t + 1].
- Forces: the row layout (`sim.kernels.rows`, built from the closed-up list: its
  orientation and order on one thread, its filling, padding and marking shared out) is cut
  into ``threads`` runs of chunks holding equal numbers of slots (split.part), and each
  thread adds its run's forces into the one set of force arrays. A grain touched by the
  chunks of two threads (as a lane or as a partner) would be written by both: the build
  marks such grains exactly (`touch_grains`, `mark_shared`: every chunk's grains are
  scanned) and flags the chunks that touch one (`flag_chunks`); their terms are set aside
  by the threads and added after them in the serial order (`sim.kernels.forces`). Every
  grain's forces are thus summed in the serial order; no per-thread copies, one parallel
  region. The grains are stored in cell order (`sim.engine.Engine._sort_grains`), so a run
  of chunks is a stretch of the chute and only the grains near its two ends are shared (the
  fixed base disks have no rows: they are touched only from above).
- Kicks and drift: the fixed grain blocks of `sim.kernels.integrate` shared out, a run of
  whole blocks a thread; each block keeps its own profile sums, so nothing depends on
  which thread ran it.

A step is two parallel regions (forces; kicks and drift), a step whose displacement ranges
are taken one more (`sim.kernels.integrate.drift_status`), a rebuild one more. Threads never
change the trajectory, the profiles or the failure reports, and the engine uses the same
skeleton (`sim.kernels.advance`) with these passes.
"""

from numba import prange

from sim.kernels._jit import helper, parallel_kernel
from sim.kernels.layout import ROW_LANES
from sim.kernels.forces import add_deferred, buffer_parts, deep_pair, row_forces
from sim.kernels.integrate import (drift_status, kick_drift_part, take_ranges, widen_part,
                                   will_widen)
from sim.kernels.neighbors import search_columns, sort_into_cells
from sim.kernels.rows import fill_slots, order_rows, orient_pairs, place_pairs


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
def build_pairs_parallel(law, g, pairs, rows, cells, split, p):
    """`sim.kernels.neighbors.build_pairs` with the search split into slabs (module
    docstring), then the row layout and the marking of the grains two threads share.
    Returns the pair count, or (when a region or the layout overflowed) a pair capacity
    that fits: more than pairs.i.size. When the set-aside terms do not fit in split.defer,
    split.defer_base[threads] says how many slots are needed."""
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
    # the row layout: its orientation and order on one thread (each pair's place depends on
    # the pairs before it), the copying and the marking shared out
    orient_pairs(g, pairs, rows, n)
    slots = order_rows(g, rows)
    if slots > rows.j.size:  # ask for a list whose layout holds them
        return max(slots, pairs.i.size + 1)
    share_chunks(rows, split.part)
    part, touch, mask, flags = split.part, split.touch, split.mask, split.chunk_flags
    base = split.defer_base
    n_grains = g.x.size
    for t in prange(threads):  # slab t's pairs (anywhere in the layout)
        place_pairs(pairs, rows, chunk[t], chunk[t + 1])
    for t in prange(threads):  # share t's slots (after every pair is placed)
        fill_slots(g, pairs, rows, part[t], part[t + 1])
    for t in prange(threads):  # (after every slot is written)
        touch_grains(g, rows, part[t], part[t + 1], touch[t])
    for t in prange(threads):
        mark_shared(touch, mask, t * n_grains // threads, (t + 1) * n_grains // threads)
    for t in prange(threads):  # base[t + 1]: share t's count, for now
        base[t + 1] = flag_chunks(g, rows, mask, flags, part[t], part[t + 1])
    base[0] = 0
    for t in range(threads):
        base[t + 1] += base[t]
    return n


@helper
def share_chunks(rows, part):
    """Cut the row chunks into part.size - 1 runs holding (nearly) equal numbers of slots:
    part[t] is the first chunk of thread t's share."""
    threads = part.size - 1
    chunks = rows.start.size - 1
    slots = rows.start[chunks]
    c = 0
    part[0] = 0
    for t in range(1, threads):
        while c < chunks and rows.start[c] * threads < t * slots:
            c += 1
        part[t] = c
    part[threads] = chunks


@helper
def touch_grains(g, rows, c0, c1, touched):
    """touched[a] = 1 for every grain that chunks c0 <= c < c1 touch (a lane's grain or a
    partner), 0 for the others."""
    m = g.n_mobile
    for a in range(touched.size):
        touched[a] = 0
    for c in range(c0, c1):
        for lane in range(c * ROW_LANES, min((c + 1) * ROW_LANES, m)):
            touched[rows.grain[lane]] = 1
        for s in range(rows.start[c], rows.start[c + 1]):
            touched[rows.j[s]] = 1


@helper
def mark_shared(touch, mask, a0, a1):
    """mask[a] = 1 for grains a0 <= a < a1 that two threads' shares touch, else 0."""
    for a in range(a0, a1):
        k = 0
        for t in range(touch.shape[0]):
            k += touch[t, a]
        mask[a] = 1 if k > 1 else 0


@helper
def flag_chunks(g, rows, mask, flags, c0, c1):
    """Flag the chunks c0 <= c < c1 that touch a shared grain; returns how many terms they
    set aside (one a slot whose partner is shared, one a lane whose grain is)."""
    m = g.n_mobile
    total = 0
    for c in range(c0, c1):
        here = 0
        for s in range(rows.start[c], rows.start[c + 1]):
            here += mask[rows.j[s]]
        for lane in range(c * ROW_LANES, min((c + 1) * ROW_LANES, m)):
            here += mask[rows.grain[lane]]
        flags[c] = here > 0
        total += here
    return total


@parallel_kernel
def forces_parallel(law, g, rows, split, deep2):
    """The forces of each thread's chunks on its own thread, then the set-aside terms;
    returns the pair of the last slot closer than sqrt(deep2) r_c, or -1."""
    part, bufs, defer_base, deep_out = split.part, split.bufs, split.defer_base, split.deep
    flags, mask, defer, defer_grain = split.chunk_flags, split.mask, split.defer, split.defer_grain
    for t in prange(split.threads):
        terms, acc = buffer_parts(law, bufs[t])
        deep_out[t] = row_forces(law, g, rows, part[t], part[t + 1], deep2, terms, acc, flags,
                                 mask, defer, defer_grain, defer_base[t])[0]
    add_deferred(law, g, split)
    deep = -1
    for t in range(split.threads):
        deep = max(deep, deep_out[t])
    return deep_pair(rows, deep)


@parallel_kernel
def kick_drift_parallel(law, g, p, w, threads, finish, start_next, accumulate, do_drift):
    """`sim.kernels.integrate.kick_drift` with the grain blocks shared out among the
    threads, a run of whole blocks each."""
    n_parts = min(threads, w.layer_sums.shape[0])
    widen = will_widen(p, w, do_drift)
    for part in prange(n_parts):
        kick_drift_part(law, g, p, w, part, n_parts, finish, start_next, accumulate, do_drift,
                        widen)
    status, take = drift_status(g, p, w, n_parts, do_drift)
    if take and not widen:  # the rebuild criterion's ranges, on the steps that need them
        for part in prange(n_parts):
            widen_part(g, p, w, part, n_parts)
    if take or widen:
        take_ranges(g, w, n_parts)
    return status
