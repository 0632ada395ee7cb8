"""Scalar contact laws of docs/model.md, inlined into the force loops.

Sign conventions (docs/model.md): r_ij = r_i - r_j, rhat = r_ij / r, shat = (-rhat_y, rhat_x),
angular velocity counter-clockwise positive, contact point a_i = r sigma_i/(sigma_i+sigma_j)
from centre i.
"""

import math

from baseline_kernels._jit import inline


@inline
def repulsion_over_r(inv_r2, sigma2):
    """LJ repulsion magnitude divided by r: f_r / r = 48/r^2 ((s/r)^12 - (s/r)^6 / 2)."""
    sr2 = sigma2 * inv_r2
    sr6 = sr2 * sr2 * sr2
    return 48.0 * sr6 * (sr6 - 0.5) * inv_r2


@inline
def transverse_force(v_s, f_normal, mu, gamma_s):
    """F = -sgn(v_s) min(mu |f_r + f_n|, gamma_s |v_s|), along shat.

    Branch-free (min and copysign): the sign of v_s is unpredictable, and a mispredicted
    branch costs more than the arithmetic. v_s = 0 gives gamma_s |v_s| = 0, hence F = 0.
    """
    return math.copysign(min(mu * abs(f_normal), gamma_s * abs(v_s)), -v_s)


@inline
def nearest_image(dx, period):
    """Nearest periodic image of any separation along x."""
    return dx - period * math.floor(dx / period + 0.5)


@inline
def min_image(dx, period):
    """Nearest periodic image along x for |dx| < 1.5 period (positions wrapped into the box)."""
    half = 0.5 * period
    if dx > half:
        return dx - period
    if dx < -half:
        return dx + period
    return dx
