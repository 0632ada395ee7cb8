"""Cell list and Verlet pair list with a skin, periodic along x.

A pair (i, j), i < j, is listed when r_ij < R_i + R_j + skin, so the list stays valid while
every pair's separation has changed by less than the skin. A separation changes by at most
|d_i - c| + |d_j - c| for ANY common vector c (d = displacement since the build), so with
c the midpoint of the displacements' range (fixed base disks count, with d = 0), the list
is rebuilt when the half range exceeds skin/2: in a sheared flow that is half as often as
the usual "some grain moved skin/2". By default the range is taken only over windows of a
few neighbouring height bands (`sim.kernels.integrate.rebuild_range`, which proves it),
which halves the rebuilds once more in the chute flow.
The y extent of the cells follows the grains (cell rows beyond ``max_rows`` are clamped
into the edge rows, which keeps the list exact because clamping never separates neighbours).
Fixed base disks sit at indices >= n_mobile; base-base pairs are never listed. Pairs are
stored as (min, max) index.
"""

import math

import numpy as np

from sim.kernels import contact
from sim.kernels._jit import helper, inline, kernel, simd
from sim.kernels.pairs import min_image, nearest_image
from sim.kernels.partners import store_build
from sim.kernels.rows import build_rows


@inline
def _cell_row(y, y_lo, cell_h, n_rows):
    r = int((y - y_lo) / cell_h)
    if r < 0:
        return 0
    if r >= n_rows:
        return n_rows - 1
    return r


@inline
def _cell_col(x, cell_w, n_cols):
    c = int(x / cell_w)
    if c < 0:
        return 0
    if c >= n_cols:
        return n_cols - 1
    return c


@inline
def _store_pair(law, i, j, g, period, n, pairs):
    """Pair n = (min, max) of (i, j) with its constants: the periodic shift of its x
    separation, (R_i + R_j)**2, R_i / (R_i + R_j) and the contact law's own."""
    a = min(i, j)
    b = max(i, j)
    pairs.i[n] = a
    pairs.j[n] = b
    d = g.x[a] - g.x[b]
    pairs.shift[n] = min_image(d, period) - d
    rc = g.radius[a] + g.radius[b]
    pairs.rc2[n] = rc * rc
    pairs.frac[n] = g.radius[a] / rc
    c = contact.pair_constants(law, g.radius[a], g.radius[b])
    for q in range(len(c)):
        pairs.c[q, n] = c[q]


@inline
def _candidate(i, j, xi, yi, ri, x, y, radius, period, out_i, out_j, slot):
    """Write candidate pair (i, j) to ``slot`` and return whether it is within reach
    (ri = R_i + skin): the caller's count grows by the answer, with no branch."""
    out_i[slot] = i
    out_j[slot] = j
    dx = min_image(xi - x[j], period)
    dy = yi - y[j]
    cut = ri + radius[j]
    return dx * dx + dy * dy < cut * cut


@inline
def cell_width(period, skin, small_radius):
    """Cell width for grains of radius <= small_radius (also called from Python: the engine
    sizes its buffers with it)."""
    return period / max(int(period / (2.0 * small_radius + skin)), 1)


@kernel
def build_pairs(law, g, pairs, rows, cells, p, col_pair):
    """Wrap x into [0, period), rebuild the pair list; returns the number of pairs found.

    Two size classes keep the cells small: cells are as wide as the largest listed distance
    between two grains of radius <= ``p.small_radius`` (2 R_s + skin). Small grains pair
    among themselves through a half stencil (own cell, later items; four forward cells).
    Each big grain (R > R_s, a few percent of the grains) pairs with every small grain and
    with the big grains of higher index through a full stencil wide enough for its reach.
    With D = 2 this visits a third of the candidates of one cell size for all.

    x of the mobile grains is wrapped here (g.image_x counts the periods), and only here:
    between builds it stays continuous, so that the stored shifts hold. ``p.small_radius``
    bounds the small class (>= every base disk), ``p.max_radius`` is the largest radius.
    ``cells`` is scratch; its start array (max_cells + 1) caps the row count. When more
    pairs exist than the arrays hold, the count is still returned in full (the caller grows
    the buffers and calls again) but only as many are stored. col_pair[c] (n_cols + 1) gets
    the index of the first pair found from cell column c. Then the list is laid out as rows
    for the force loop (`sim.kernels.rows`); when that layout needs more slots than ``rows``
    holds, the return value is a pair count above the list's capacity (the caller sizes the
    layout from the list: growing the list grows it).
    """
    grid = sort_into_cells(g, cells, p)
    n_cols = grid[0]
    n = search_columns(law, 0, n_cols, 0, pairs.i.size, g, pairs, cells, p, grid, col_pair)
    col_pair[n_cols] = n
    if n > pairs.i.size:
        return n
    slots = build_rows(g, pairs, rows, n)
    if slots > rows.j.size:  # ask for a list whose layout holds them
        return max(slots, pairs.i.size + 1)
    return n


@helper
def sort_into_cells(g, cells, p):
    """Wrap x and sort the grains into cells (cells.start, cells.items); returns the grid
    (n_cols, n_rows, big_span: the big grains' stencil half-width in cells). Mixed
    precision's positions at the build are stored here, after the wrap
    (`sim.kernels.partners`)."""
    x, y, image_x = g.x, g.y, g.image_x
    period = p.period
    n = x.size
    for i in range(g.n_mobile):
        if x[i] >= period or x[i] < 0.0:
            k = int(math.floor(x[i] / period))
            x[i] -= k * period
            image_x[i] += k
            if x[i] >= period:  # -tiny + period rounds to period
                x[i] -= period
                image_x[i] += 1
    store_build(g)
    cell_w = cell_width(period, p.skin, p.small_radius)
    n_cols = int(round(period / cell_w))
    big_span = int(math.ceil((2.0 * p.max_radius + p.skin) / cell_w))
    if p.max_radius <= p.small_radius:
        big_span = 0
    y_lo = y[0]
    y_hi = y[0]
    for i in range(n):
        if y[i] < y_lo:
            y_lo = y[i]
        if y[i] > y_hi:
            y_hi = y[i]
    cell_start, cell_fill, cell_of, cell_items = cells.start, cells.fill, cells.of, cells.items
    max_rows = (cell_start.size - 1) // n_cols
    n_rows = int((y_hi - y_lo) / cell_w) + 1
    if n_rows > max_rows:
        n_rows = max_rows
    n_cells = n_rows * n_cols

    # counting sort of grains into cells, numbered column by column (cell = col * n_rows +
    # row): a long chute has far more columns than rows, so neighbours stay close in
    # cell_items, and in memory once the engine sorts the grains into this order
    for c in range(n_cells + 1):
        cell_start[c] = 0
    for i in range(n):
        c = _cell_col(x[i], cell_w, n_cols) * n_rows + _cell_row(y[i], y_lo, cell_w, n_rows)
        cell_of[i] = c
        cell_start[c + 1] += 1
    for c in range(n_cells):
        cell_start[c + 1] += cell_start[c]
    for c in range(n_cells):
        cell_fill[c] = cell_start[c]
    for i in range(n):
        c = cell_of[i]
        cell_items[cell_fill[c]] = i
        cell_fill[c] += 1

    return n_cols, n_rows, big_span


@helper
def search_columns(law, col0, col1, out0, out_cap, g, pairs, cells, p, grid, col_pair):
    """The pairs whose first grain (in visiting order) lies in cell columns col0 <= c < col1,
    stored from index out0 on, at most out_cap of them; returns how many were found, and
    sets col_pair[c] to the index the first pair of column c got (or would have got).
    Reads the cells only, so disjoint column ranges can be searched at once.

    Written for the branch predictor (whether a candidate is within reach is a coin toss,
    and so is where a loop over a cell of one or two grains ends): every candidate is
    written to the next slot and the count grows by the test's outcome, and the small
    grains of a cell scan one list, the cell's own small grains then those of its four
    forward cells, instead of five short loops each. The pairs and their order are those
    of visiting the stencil cell by cell; their constants are stored in a pass after the
    search. Measured on the developed 2,020-grain chute at beta = 28: 163 -> 123 us a build.
    The loops over grains and candidates, and the stores, use unsigned indices: Numba tests
    a signed index for a negative value on every access (base flow: 88 -> 65 us a search).
    """
    x, y, radius = g.x, g.y, g.radius
    n_mobile, period, skin, small_radius = g.n_mobile, p.period, p.skin, p.small_radius
    n_cols, n_rows, big_span = grid
    cell_start, cell_items = cells.start, cells.items
    cap = out0 + out_cap
    # every candidate is written to slot min(count, last): a slot past the region's last
    # is never written (a region of no slot writes to a sink)
    out_i, out_j, last = pairs.i, pairs.j, cap - 1
    if out_cap <= 0:
        out_i, out_j, last = np.empty_like(pairs.i[:1]), np.empty_like(pairs.j[:1]), 0
    n_pairs = out0
    cand = np.empty(x.size, cells.items.dtype)  # a cell's small grains, then its forward cells'
    for col in range(col0, col1):
        col_pair[col] = n_pairs
        c_next = col + 1 if col + 1 < n_cols else 0
        c_prev = col - 1 if col > 0 else n_cols - 1
        for row in range(n_rows):
            cell = col * n_rows + row
            a0, a1 = cell_start[cell], cell_start[cell + 1]
            if a0 == a1:
                continue
            n_c = 0
            for a in range(np.uint64(a0), np.uint64(a1)):
                j = cell_items[a]
                cand[n_c] = j
                n_c += radius[j] <= small_radius
            # the half stencil's forward cells: (row, col + 1), then row + 1 at col - 1,
            # col, col + 1
            for nb in range(1, 5):
                r_o = row + (0 if nb == 1 else 1)
                if r_o >= n_rows:
                    continue
                c_o = c_next if nb == 1 or nb == 4 else (c_prev if nb == 2 else col)
                other = c_o * n_rows + r_o
                for b in range(np.uint64(cell_start[other]), np.uint64(cell_start[other + 1])):
                    j = cell_items[b]
                    cand[n_c] = j
                    n_c += radius[j] <= small_radius
            q = 0  # small grains of the cell seen so far
            for a in range(np.uint64(a0), np.uint64(a1)):
                i = cell_items[a]
                xi = x[i]
                yi = y[i]
                ri = radius[i] + skin
                i_base = i >= n_mobile
                if radius[i] > small_radius:
                    # big grain: full stencil, all small partners and higher-index big ones
                    for r_o in range(max(row - big_span, 0), min(row + big_span + 1, n_rows)):
                        for dc in range(-big_span, big_span + 1):
                            c_o = (col + dc) % n_cols
                            other = c_o * n_rows + r_o
                            for b in range(cell_start[other], cell_start[other + 1]):
                                j = cell_items[b]
                                if j == i or (radius[j] > small_radius and j < i):
                                    continue
                                if i_base and j >= n_mobile:
                                    continue
                                n_pairs += _candidate(i, j, xi, yi, ri, x, y, radius, period,
                                                      out_i, out_j, np.uint64(min(n_pairs, last)))
                    continue
                q += 1  # small grain: the later small grains of its cell, then the others
                for b in range(np.uint64(q), np.uint64(n_c)):
                    j = cand[b]
                    near = _candidate(i, j, xi, yi, ri, x, y, radius, period, out_i, out_j,
                                      np.uint64(min(n_pairs, last)))
                    n_pairs += near & ((not i_base) | (j < n_mobile))
    store_constants(law, g, period, pairs, out0, min(n_pairs, cap))
    return n_pairs - out0


@simd
def store_constants(law, g, period, pairs, k0, k1):
    """Pairs k0 <= k < k1 as (min, max) with their constants (`_store_pair`). A function of
    its own, so that its arguments carry the noalias attribute: LLVM then need not reload
    the grains' data after each store to the list (base flow, 6,600 pairs: 13.8 -> 11.6 us;
    still a scalar loop, and a vectorised form with gathers measured no faster)."""
    for k in range(np.uint64(k0), np.uint64(k1)):
        _store_pair(law, pairs.i[k], pairs.j[k], g, period, k, pairs)


@kernel
def brute_force_pairs(x, y, radius, n_mobile, period, skin):
    """All listed pairs by the O(n^2) definition; for tests only."""
    n = x.size
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            if i >= n_mobile and j >= n_mobile:
                continue
            dx = nearest_image(x[i] - x[j], period)
            dy = y[i] - y[j]
            cut = radius[i] + radius[j] + skin
            if dx * dx + dy * dy < cut * cut:
                out.append((i, j))
    return out


@inline
def store_reference(g, period):
    """The positions of this build, from which the displacements are measured."""
    for i in range(g.n_mobile):
        g.x_ref[i] = g.x[i] + g.image_x[i] * period
        g.y_ref[i] = g.y[i]
