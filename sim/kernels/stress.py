"""Layer stresses and the force of the grains on the base, sampled in the run loop.

Taken right after a force evaluation (every ``output.stress_stride`` steps, only in scenes
with ``output.stress = true``), from the forces the dynamics uses: the contact law's block
pass is evaluated again on the same positions and damping velocities, so each pair's force
is, bit for bit, the one just applied (rows 0 and 1 of every law's block buffer are the
force on grain i, `sim.kernels.contact`).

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
sums the contacts' elastic energy at a record. `sim.engine.Engine.take_stress` turns the sums into stresses.
"""

import math

import numpy as np

from sim.kernels import contact
from sim.kernels._jit import helper, inline
from sim.kernels.layout import BLOCK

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
    if span <= 1e-12:  # horizontal: the layer of its height
        lo = int(math.floor(a))
        hi = lo
    else:
        lo = int(math.floor(a))
        hi = int(math.floor(b))
    lo = max(lo, 0)
    hi = min(hi, n_layers - 1)
    for layer in range(lo, hi + 1):
        if span <= 1e-12:
            w = 1.0
        else:
            w = (min(b, layer + 1.0) - max(a, float(layer))) / span
            if w <= 0.0:
                continue
        sums[layer, C_XX] += w * dx * fx
        sums[layer, C_XY] += w * dx * fy
        sums[layer, C_YX] += w * dy * fx
        sums[layer, C_YY] += w * dy * fy


@helper
def sample_stress(law, g, pairs, p, buf, sums, base_force, dissipation):
    """Add one sample of the layer sums, of the base force and of the power dissipated by
    the contacts (dissipation: normal damping, viscous and Coulomb-limited transverse
    sliding; `sim.kernels.contact.energy`) (module doc). buf: a block buffer (its contents
    are spent after the force pass)."""
    inv_h, n_layers = p.inv_layer_width, p.n_layers
    half_dt = 0.5 * p.dt
    for i in range(g.n_mobile):
        y = g.y[i]
        if y < 0.0:
            continue
        layer = int(y * inv_h)
        if layer >= n_layers:
            continue
        inv_m = g.inv_mass[i]
        m = 1.0 / inv_m
        vx = g.vx[i] + half_dt * (g.fx[i] * inv_m + p.gx)
        vy = g.vy[i] + half_dt * (g.fy[i] * inv_m + p.gy)
        sums[layer, K_M] += m
        sums[layer, K_MVX] += m * vx
        sums[layer, K_MVY] += m * vy
        sums[layer, K_MVXVX] += m * vx * vx
        sums[layer, K_MVYVY] += m * vy * vy
        sums[layer, K_MVXVY] += m * vx * vy
    for b in range(g.n_mobile, g.x.size):
        base_force[0] += g.fx[b]
        base_force[1] += g.fy[b]
    n = pairs.count[0]
    for b0 in range(0, n, BLOCK):
        m = min(BLOCK, n - b0)
        contact.block(law, g, pairs, np.uint64(b0), m, 0.0, buf)
        for t in range(m):
            fx = buf[t]
            fy = buf[BLOCK + t]
            if fx == 0.0 and fy == 0.0:  # out of contact
                continue
            k = b0 + t
            i = pairs.i[k]
            j = pairs.j[k]
            dx = g.x[i] - g.x[j] + pairs.shift[k]
            dy = g.y[i] - g.y[j]
            add_branch(sums, g.y[i], g.y[j], dx, dy, fx, fy, inv_h, n_layers)
            touching, _, p_n, p_v, p_c = contact.energy(law, g, pairs, np.uint64(k))
            if touching:
                dissipation[0] += p_n
                dissipation[1] += p_v
                dissipation[2] += p_c


@helper
def elastic_energy(law, g, pairs):
    """The elastic energy of every contact of the pair list at the current positions."""
    total = 0.0
    for k in range(pairs.count[0]):
        touching, u, _, _, _ = contact.energy(law, g, pairs, np.uint64(k))
        if touching:
            total += u
    return total
