"""Layer stresses and the force of the grains on the base, sampled in the run loop.

Taken right after a force evaluation (every ``output.stress_stride`` steps, only in scenes
with ``output.stress = true``), from the forces the dynamics uses: the contact law's row
pass is evaluated again on the same positions and damping velocities, over the same row
layout, so each pair's force is, bit for bit, the one just applied (rows 0 and 1 of every
law's force buffer are the force on the row's grain, `sim.kernels.contact`; a pair's
branch vector is taken from that grain to its partner).

Per layer of height h (the profile layers) the sums are

- kinetic: the mass and the first and second moments of the full-step velocity,
  v(t) = v(t - dt/2) + dt/2 (f/m + g), the value the closing half kick gives, of the grains
  whose centre lies in the layer: sum m, m v_a, m v_a v_b;
- contact: sum over the pairs in contact of r_a f_b, r = r_i - r_j the branch vector, f the
  force on i from j, each pair's term split over the layers its branch vector crosses in
  proportion to the part of its height range inside each (the Irving-Kirkwood line
  integral with a box kernel in height, uniform along the periodic chute; horizontal
  branches count in the layer of their height). This coarse graining makes the layer
  stress the average over the layer of the method-of-planes traction, so the momentum
  balance holds layer by layer (docs/model.md, "Stress").

and the base's: the sum of the forces on the fixed base disks (which the force loop fills,
their inverse mass being zero); and the power the contacts dissipate, split into normal
damping, transverse force below its Coulomb limit and Coulomb-limited sliding (times
stress_stride dt per sample: the energy dissipated over an interval). `elastic_energy`
sums the contacts' elastic energy at a record. `sim.engine.Engine.take_stress` turns the
sums into stresses.
"""

import math

import numpy as np

from sim.kernels import contact
from sim.kernels._jit import helper, inline
from sim.kernels.forces import PIECE_SLOTS, buffer_parts
from sim.kernels.layout import ROW_LANES, ROW_PIECE

# Columns of the (n_layers, N_STRESS_SUMS) sums.
K_M, K_MVX, K_MVY, K_MVXVX, K_MVYVY, K_MVXVY = range(6)
C_XX, C_XY, C_YX, C_YY = range(6, 10)  # sum of r_a f_b: C_XY is r_x f_y
N_STRESS_SUMS = 10


@inline
def add_branch(sums, y_i, y_j, dx, dy, fx, fy, inv_h, n_layers):
    """Add r_a f_b of one pair to the layers its branch vector crosses (module doc)."""
    a = min(y_i, y_j) * inv_h  # height range, in layers
    b = max(y_i, y_j) * inv_h
    span = b - a
    lo = max(int(math.floor(a)), 0)
    hi = int(math.floor(b)) if span > 1e-12 else lo  # horizontal: the layer of its height
    hi = min(hi, n_layers - 1)
    for layer in range(lo, hi + 1):
        w = 1.0 if span <= 1e-12 else (min(b, layer + 1.0) - max(a, float(layer))) / span
        if w > 0.0:
            sums[layer, C_XX] += w * dx * fx
            sums[layer, C_XY] += w * dx * fy
            sums[layer, C_YX] += w * dy * fx
            sums[layer, C_YY] += w * dy * fy


@inline
def contact_energy(law, vdx, vdy, wd, i, j, dx, dy, sig2, frac):
    """A contact's (elastic energy, the three dissipated powers) through the law
    (`sim.kernels.contact.energy`), from arrays bound before the caller's loop; wd is only
    read by a law with rotation."""
    w_i = wd[i] if contact.rotates(law) else 0.0
    w_j = wd[j] if contact.rotates(law) else 0.0
    return contact.energy(law, dx, dy, dx * dx + dy * dy, vdx[i] - vdx[j], vdy[i] - vdy[j],
                          w_i, w_j, sig2, frac)


@helper
def sample_stress(law, g, rows, p, buf, sums, base_force, dissipation):
    """Add one sample of the layer sums, of the base force and of the power dissipated by
    the contacts (dissipation: normal damping, viscous and Coulomb-limited transverse
    sliding; `sim.kernels.contact.energy`) (module doc). buf: a thread's force buffer (its contents
    are spent after the force pass)."""
    inv_h, n_layers = p.inv_layer_width, p.n_layers
    half_dt = 0.5 * p.dt
    gx, gy = p.gx, p.gy
    # arrays bound once, before the loops (a field read inside a loop costs a reference
    # count update each time)
    x, y, vx, vy, fx, fy, inv_mass = g.x, g.y, g.vx, g.vy, g.fx, g.fy, g.inv_mass
    vdx, vdy, wd = g.vdx, g.vdy, g.wd
    for i in range(g.n_mobile):
        yi = y[i]
        if yi < 0.0:
            continue
        layer = int(yi * inv_h)
        if layer >= n_layers:
            continue
        inv_m = inv_mass[i]
        m = 1.0 / inv_m
        ux = vx[i] + half_dt * (fx[i] * inv_m + gx)
        uy = vy[i] + half_dt * (fy[i] * inv_m + gy)
        sums[layer, K_M] += m
        sums[layer, K_MVX] += m * ux
        sums[layer, K_MVY] += m * uy
        sums[layer, K_MVXVX] += m * ux * ux
        sums[layer, K_MVYVY] += m * uy * uy
        sums[layer, K_MVXVY] += m * ux * uy
    for b in range(g.n_mobile, x.size):
        base_force[0] += fx[b]
        base_force[1] += fy[b]
    r_j, r_shift, r_frac, r_sig2, grain = rows.j, rows.shift, rows.frac, rows.c[0], rows.grain
    terms, acc = buffer_parts(law, buf)
    p_n = p_v = p_c = 0.0
    for c in range(rows.start.size - 1):
        s0 = np.uint64(rows.start[c])
        length = (rows.start[c + 1] - rows.start[c]) // ROW_LANES
        r0 = np.uint64(c * ROW_LANES)
        for q0 in range(0, length, ROW_PIECE):
            q1 = min(q0 + ROW_PIECE, length)
            contact.row_terms(law, g, rows, s0, q0, q1, r0, 0.0, terms, PIECE_SLOTS, acc)
            for t in range((q1 - q0) * ROW_LANES):
                f_x = terms[t]
                f_y = terms[PIECE_SLOTS + t]
                if f_x == 0.0 and f_y == 0.0:  # out of contact (or padding)
                    continue
                k = s0 + np.uint64(q0 * ROW_LANES + t)
                i = grain[r0 + np.uint64(t % ROW_LANES)]
                j = r_j[k]
                dx = x[i] - x[j] + r_shift[k]
                dy = y[i] - y[j]
                add_branch(sums, y[i], y[j], dx, dy, f_x, f_y, inv_h, n_layers)
                _, e_n, e_v, e_c = contact_energy(law, vdx, vdy, wd, i, j, dx, dy, r_sig2[k],
                                                  r_frac[k])
                p_n += e_n
                p_v += e_v
                p_c += e_c
    dissipation[0] += p_n
    dissipation[1] += p_v
    dissipation[2] += p_c


@helper
def elastic_energy(law, g, pairs):
    """The elastic energy of every contact of the pair list at the current positions."""
    x, y, vdx, vdy, wd = g.x, g.y, g.vdx, g.vdy, g.wd
    pi, pj, shift, rc2, frac, sig2 = (pairs.i, pairs.j, pairs.shift, pairs.rc2, pairs.frac,
                                      pairs.c[0])
    total = 0.0
    for k in range(np.uint64(0), np.uint64(pairs.count[0])):
        i = pi[k]
        j = pj[k]
        dx = x[i] - x[j] + shift[k]
        dy = y[i] - y[j]
        if dx * dx + dy * dy < rc2[k]:
            total += contact_energy(law, vdx, vdy, wd, i, j, dx, dy, sig2[k], frac[k])[0]
    return total
