"""Random sequential placement of non-overlapping disks (the start of the protocol).

Candidates come from the caller's seeded numpy generator, so the result is a deterministic
function of the seed; this kernel only accepts or rejects them, using a grid whose cells are
small enough (side d_min / sqrt(2)) to hold at most one grain centre.
"""

import math

from sim.kernels._jit import kernel


@kernel
def place_disks(diameter, y_lo, y_hi, cand_u, cand_v, start, period, grid, grid_rows,
                grid_cols, cell, x_out, y_out, first_grain):
    """Place grains first_grain.. in order; returns (next grain to place, candidates used).

    Grain i takes candidate k at x = u_k * period, y = y_lo[i] + v_k (y_hi[i] - y_lo[i]) if it
    overlaps no grain placed so far. ``grid`` holds -1 or a grain index per cell.
    """
    n = diameter.size
    d_max = 0.0
    for i in range(n):
        if diameter[i] > d_max:
            d_max = diameter[i]
    k = start
    i = first_grain
    while i < n and k < cand_u.size:
        xc = cand_u[k] * period
        yc = y_lo[i] + cand_v[k] * (y_hi[i] - y_lo[i])
        k += 1
        col = int(xc / cell)
        row = int(yc / cell)
        if row < 0 or row >= grid_rows:
            continue
        if col >= grid_cols:
            col = grid_cols - 1
        reach = 0.5 * (diameter[i] + d_max)
        span = int(math.ceil(reach / cell))
        ok = True
        for dr in range(-span, span + 1):
            rr = row + dr
            if rr < 0 or rr >= grid_rows:
                continue
            for dc in range(-span, span + 1):
                cc = (col + dc) % grid_cols
                j = grid[rr * grid_cols + cc]
                if j < 0:
                    continue
                dx = xc - x_out[j]
                if dx > 0.5 * period:
                    dx -= period
                elif dx < -0.5 * period:
                    dx += period
                dy = yc - y_out[j]
                contact = 0.5 * (diameter[i] + diameter[j])
                if dx * dx + dy * dy < contact * contact:
                    ok = False
                    break
            if not ok:
                break
        if ok:
            x_out[i] = xc
            y_out[i] = yc
            grid[row * grid_cols + col] = i
            i += 1
    return i, k
