"""Contact forces over the pair list: a frictional and a frictionless variant.

The frictionless variant (no transverse force, MODEL.md) has no angular arrays and no
tangential arithmetic at all, so a scene without rotation pays nothing for it. Forces are
accumulated into fx, fy (and torque), which the caller zeroes; fixed base disks receive
forces too (harmless: their inverse mass is zero) so the loop has no branch on them.
"""

import math

from sim.kernels._jit import inline, kernel
from sim.kernels.pairs import min_image, repulsion_over_r, transverse_force

SIGMA_PER_RADIUS = 2.0 * 2.0 ** (-1.0 / 6.0)  # sigma = 2**(-1/6) d = 2**(5/6) R


@inline
def frictionless_forces(x, y, vx, vy, radius, pair_i, pair_j, n_pairs, period, gamma_n, fx, fy):
    for k in range(n_pairs):
        i = pair_i[k]
        j = pair_j[k]
        dx = min_image(x[i] - x[j], period)
        dy = y[i] - y[j]
        r2 = dx * dx + dy * dy
        rc = radius[i] + radius[j]
        if r2 >= rc * rc:
            continue
        sig = SIGMA_PER_RADIUS * rc * 0.5  # sigma_ij = (sigma_i + sigma_j) / 2
        inv_r2 = 1.0 / r2
        f_over_r = repulsion_over_r(inv_r2, sig * sig)
        # normal damping -gamma_n (v_ij . rhat), as a multiple of r_ij / r
        f_over_r -= gamma_n * ((vx[i] - vx[j]) * dx + (vy[i] - vy[j]) * dy) * inv_r2
        fx[i] += f_over_r * dx
        fy[i] += f_over_r * dy
        fx[j] -= f_over_r * dx
        fy[j] -= f_over_r * dy


@inline
def frictional_forces(x, y, vx, vy, omega, radius, pair_i, pair_j, n_pairs, period,
                      gamma_n, gamma_s, mu, fx, fy, torque):
    for k in range(n_pairs):
        i = pair_i[k]
        j = pair_j[k]
        dx = min_image(x[i] - x[j], period)
        dy = y[i] - y[j]
        r2 = dx * dx + dy * dy
        rc = radius[i] + radius[j]
        if r2 >= rc * rc:
            continue
        r = math.sqrt(r2)
        inv_r = 1.0 / r
        nx = dx * inv_r
        ny = dy * inv_r
        sig = SIGMA_PER_RADIUS * rc * 0.5
        dvx = vx[i] - vx[j]
        dvy = vy[i] - vy[j]
        f_normal = repulsion_over_r(inv_r * inv_r, sig * sig) * r - gamma_n * (dvx * nx + dvy * ny)
        # contact point a_i = r sigma_i / (sigma_i + sigma_j) from centre i (MODEL.md)
        a_i = radius[i] * (r / rc)
        a_j = r - a_i
        v_s = -dvx * ny + dvy * nx - (a_i * omega[i] + a_j * omega[j])
        f_t = transverse_force(v_s, f_normal, mu, gamma_s)
        # total force along rhat and shat = (-ny, nx)
        gx = f_normal * nx - f_t * ny
        gy = f_normal * ny + f_t * nx
        fx[i] += gx
        fy[i] += gy
        fx[j] -= gx
        fy[j] -= gy
        torque[i] -= a_i * f_t
        torque[j] -= a_j * f_t


@kernel
def contact_forces_frictionless(x, y, vx, vy, radius, pair_i, pair_j, n_pairs, period, gamma_n,
                                fx, fy):
    """Zero fx, fy and add all contact forces (for the first step and for tests)."""
    fx[:] = 0.0
    fy[:] = 0.0
    frictionless_forces(x, y, vx, vy, radius, pair_i, pair_j, n_pairs, period, gamma_n, fx, fy)


@kernel
def contact_forces_frictional(x, y, vx, vy, omega, radius, pair_i, pair_j, n_pairs, period,
                              gamma_n, gamma_s, mu, fx, fy, torque):
    fx[:] = 0.0
    fy[:] = 0.0
    torque[:] = 0.0
    frictional_forces(x, y, vx, vy, omega, radius, pair_i, pair_j, n_pairs, period,
                      gamma_n, gamma_s, mu, fx, fy, torque)
