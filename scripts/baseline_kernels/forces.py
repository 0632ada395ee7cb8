"""Contact forces over the pair list: a frictional and a frictionless variant.

What a pair needs besides the positions and velocities is computed once per neighbour
build (`sim.kernels.neighbors.build_pairs`): the periodic shift of its x separation, its
squared contact distance, sigma_ij**2, and R_i / (R_i + R_j) (contact point). That saves
two random loads and the nearest-image branches per pair and step (measured: 12.6 -> 10.0
ns a pair); x must then not be wrapped between builds, and it is not (the drift leaves it
continuous; the build wraps it).

The frictionless variant (no transverse force, docs/model.md) has no angular arrays and no
tangential arithmetic at all, so a scene without rotation pays nothing for it. Forces are
accumulated into fx, fy (and torque), which the caller zeroes; fixed base disks receive
forces too (harmless: their inverse mass is zero) so the loop has no branch on them.
"""

import math

from baseline_kernels._jit import inline, kernel
from baseline_kernels.pairs import repulsion_over_r, transverse_force


@inline
def frictionless_forces(x, y, vx, vy, pair_i, pair_j, n_pairs, pair_shift, pair_rc2, pair_sig2,
                        gamma_n, fx, fy):
    for k in range(n_pairs):
        i = pair_i[k]
        j = pair_j[k]
        dx = x[i] - x[j] + pair_shift[k]
        dy = y[i] - y[j]
        r2 = dx * dx + dy * dy
        if r2 >= pair_rc2[k]:
            continue
        inv_r2 = 1.0 / r2
        f_over_r = repulsion_over_r(inv_r2, pair_sig2[k])
        # normal damping -gamma_n (v_ij . rhat), as a multiple of r_ij / r
        f_over_r -= gamma_n * ((vx[i] - vx[j]) * dx + (vy[i] - vy[j]) * dy) * inv_r2
        fx[i] += f_over_r * dx
        fy[i] += f_over_r * dy
        fx[j] -= f_over_r * dx
        fy[j] -= f_over_r * dy


@inline
def frictional_forces(x, y, vx, vy, omega, pair_i, pair_j, n_pairs, pair_shift, pair_rc2,
                      pair_sig2, pair_frac, gamma_n, gamma_s, mu, fx, fy, torque):
    for k in range(n_pairs):
        i = pair_i[k]
        j = pair_j[k]
        dx = x[i] - x[j] + pair_shift[k]
        dy = y[i] - y[j]
        r2 = dx * dx + dy * dy
        if r2 >= pair_rc2[k]:
            continue
        r = math.sqrt(r2)
        inv_r = 1.0 / r
        nx = dx * inv_r
        ny = dy * inv_r
        dvx = vx[i] - vx[j]
        dvy = vy[i] - vy[j]
        f_normal = repulsion_over_r(inv_r * inv_r, pair_sig2[k]) * r - gamma_n * (dvx * nx + dvy * ny)
        # contact point a_i = r sigma_i / (sigma_i + sigma_j) from centre i (docs/model.md)
        a_i = pair_frac[k] * r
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
def contact_forces_frictionless(x, y, vx, vy, pair_i, pair_j, n_pairs, pair_shift, pair_rc2,
                                pair_sig2, gamma_n, fx, fy):
    """Zero fx, fy and add all contact forces (for the first step and for tests)."""
    fx[:] = 0.0
    fy[:] = 0.0
    frictionless_forces(x, y, vx, vy, pair_i, pair_j, n_pairs, pair_shift, pair_rc2, pair_sig2,
                        gamma_n, fx, fy)


@kernel
def contact_forces_frictional(x, y, vx, vy, omega, pair_i, pair_j, n_pairs, pair_shift, pair_rc2,
                              pair_sig2, pair_frac, gamma_n, gamma_s, mu, fx, fy, torque):
    fx[:] = 0.0
    fy[:] = 0.0
    torque[:] = 0.0
    frictional_forces(x, y, vx, vy, omega, pair_i, pair_j, n_pairs, pair_shift, pair_rc2,
                      pair_sig2, pair_frac, gamma_n, gamma_s, mu, fx, fy, torque)
