"""Reductions the samplers need, kept out of the integration loops.

Layer profiles are accumulated inside the fused integration pass (`sim.kernels.integrate`);
everything here is read at sample times only.
"""

import math

import numpy as np

from sim.kernels._jit import kernel
from sim.kernels.pairs import nearest_image


@kernel
def max_overlap(x, y, radius, pair_i, pair_j, n_pairs, period):
    """Largest (R_i + R_j - r_ij) / (R_i + R_j) over listed pairs in contact (0 if none)."""
    worst = 0.0
    for k in range(n_pairs):
        i = pair_i[k]
        j = pair_j[k]
        dx = nearest_image(x[i] - x[j], period)
        dy = y[i] - y[j]
        rc = radius[i] + radius[j]
        r2 = dx * dx + dy * dy
        if r2 < rc * rc:
            ov = (rc - math.sqrt(r2)) / rc
            if ov > worst:
                worst = ov
    return worst


@kernel
def surface_height(x, y, radius, n_mobile, period, column_width):
    """Mean over columns of the highest grain top (y + R); empty columns are skipped."""
    n_cols = max(int(period / column_width), 1)
    w = period / n_cols
    top = np.full(n_cols, -np.inf)
    for i in range(n_mobile):
        c = int((x[i] - period * math.floor(x[i] / period)) / w)  # x is not wrapped between builds
        if c >= n_cols:
            c = n_cols - 1
        h = y[i] + radius[i]
        if h > top[c]:
            top[c] = h
    s = 0.0
    m = 0
    for c in range(n_cols):
        if top[c] > -np.inf:
            s += top[c]
            m += 1
    return s / m if m else np.nan
