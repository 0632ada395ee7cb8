"""The contact law of docs/model.md, in one place: LJ repulsion, normal damping,
transverse force.

Everything the rest of the code needs from a contact law lives here (`sim.kernels.contact`
lists the laws):

- the parameters (a namedtuple per variant: ``LJFrictional`` with the transverse force and
  spin, ``LJFrictionless`` without, for scenes with ``contact.rotation = false``, mu = 0 or
  gamma_s = 0, which then pay nothing for it);
- the per-pair constants the pair-list build stores (`pair_constants`: sigma_ij**2);
- the block pass: the law over a block of listed pairs, vectorised (`sim.kernels._jit.simd`),
  writing each pair's force terms into rows of a block buffer, and how those terms are
  added to the pair's two grains (`add_i`, `add_j`);
- the pair's elastic energy and the power its forces dissipate (`frictional_energy`,
  `frictionless_energy`), for the energy balance of runs with ``output.stress``;
- the force and stiffness behind the stability limit on dt (`repulsion`, `stiffness`,
  `contact_stiffness`, used by `sim.stability`).

Sign conventions (docs/model.md): r_ij = r_i - r_j, rhat = r_ij / r,
shat = (-rhat_y, rhat_x),
angular velocity counter-clockwise positive, contact point a_i = r sigma_i/(sigma_i+sigma_j)
from centre i. The arithmetic is that of the first scalar force loops, operation for
operation (the same FMA contractions included): from the same state a force evaluation
gives their forces bit for bit. Trajectories part from theirs at the last bit within a few
steps (a velocity's last bit in the kick pass; 1e-12 in the positions after 1000 steps).
"""

import math
from collections import namedtuple
from types import SimpleNamespace

import numpy as np

from sim.kernels._jit import inline, simd
from sim.kernels.layout import BLOCK

# (a namedtuple's type name must be its name in the module: Numba's cache pickles it by
# reference, and a class it cannot find again would be a new type, compiled anew, each run)
LJFrictional = namedtuple("LJFrictional", ["gamma_n", "gamma_s", "mu"])
LJFrictionless = namedtuple("LJFrictionless", ["gamma_n"])

SIGMA_PER_RADIUS = 2.0 * 2.0 ** (-1.0 / 6.0)  # sigma = 2**(-1/6) d = 2**(5/6) R
N_CONSTANTS = 1  # per pair: sigma_ij**2


def repulsion(s: float, rc: float) -> float:
    """The repulsive force at distance s * rc between two disks of contact distance rc (the
    potential is cut where it vanishes, at rc = 2**(1/6) sigma; epsilon = 1), in Python
    for the dt check (`sim.stability`)."""
    return 12.0 / rc * (s ** -13 - s ** -7)


def stiffness(s: float, rc: float) -> float:
    """-dF/dr at s * rc: 72 / rc**2 at contact, ~50x that at a third of rc."""
    return (156.0 * s ** -14 - 84.0 * s ** -8) / rc ** 2


def contact_stiffness(d_i: float, d_j: float) -> float:
    """The stiffness at contact, r = r_c = (d_i + d_j) / 2: 72 / r_c**2."""
    return stiffness(1.0, (d_i + d_j) / 2)


@inline
def pair_constants(r_i, r_j):
    """The law's constants of a pair of radii r_i, r_j, stored at each build: sigma_ij**2,
    with sigma_ij = (sigma_i + sigma_j) / 2."""
    sig = SIGMA_PER_RADIUS * 0.5 * (r_i + r_j)
    return (sig * sig,)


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
def frictional_pair(law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac):
    """One contact: the force on i, (gx, gy), the lever arms a_i, a_j and the transverse
    force f_t (the torques are -a_i f_t and -a_j f_t)."""
    r = math.sqrt(r2)
    inv_r = 1.0 / r
    nx = dx * inv_r
    ny = dy * inv_r
    f_normal = repulsion_over_r(inv_r * inv_r, sig2) * r - law.gamma_n * (dvx * nx + dvy * ny)
    # contact point a_i = r sigma_i / (sigma_i + sigma_j) from centre i (docs/model.md)
    a_i = frac * r
    a_j = r - a_i
    v_s = -dvx * ny + dvy * nx - (a_i * w_i + a_j * w_j)
    f_t = transverse_force(v_s, f_normal, law.mu, law.gamma_s)
    # total force along rhat and shat = (-ny, nx)
    return f_normal * nx - f_t * ny, f_normal * ny + f_t * nx, a_i, a_j, f_t


@inline
def frictionless_pair(law, dx, dy, r2, dvx, dvy, sig2):
    """One contact without the transverse force: the force on i divided by r (along r_ij)."""
    inv_r2 = 1.0 / r2
    # normal damping -gamma_n (v_ij . rhat), as a multiple of r_ij / r
    return repulsion_over_r(inv_r2, sig2) - law.gamma_n * (dvx * dx + dvy * dy) * inv_r2


@inline
def separation(g, pairs, k):
    """Pair k's grains i, j, the nearest-image separation r_i - r_j and its square."""
    i = pairs.i[k]
    j = pairs.j[k]
    dx = g.x[i] - g.x[j] + pairs.shift[k]
    dy = g.y[i] - g.y[j]
    return i, j, dx, dy, dx * dx + dy * dy


# Rows of the block buffer (row q holds field q of pairs b0 .. b0 + BLOCK - 1). A pair out of
# contact (r >= r_c) gets zero force terms, so adding it changes nothing: the loop then has no
# branch and vectorises (in contact or not is as unpredictable as a coin).
GX, GY, AI, AJ, FT = range(5)  # force on i; frictional only: lever arms, transverse force


@simd
def frictional_block(law, g, pairs, b0, m, deep2, buf):
    """Pairs b0 <= k < b0 + m into buf; returns the last pair closer than sqrt(deep2) r_c
    (or -1). b0 is unsigned: no negative-index test on the pair arrays."""
    deep = -1
    sig2 = pairs.c[0]
    for t in range(m):
        k = b0 + np.uint64(t)
        i, j, dx, dy, r2 = separation(g, pairs, k)
        rc2 = pairs.rc2[k]
        gx, gy, a_i, a_j, f_t = frictional_pair(law, dx, dy, r2, g.vdx[i] - g.vdx[j],
                                                g.vdy[i] - g.vdy[j], g.wd[i], g.wd[j],
                                                sig2[k], pairs.frac[k])
        on = r2 < rc2
        buf[GX * BLOCK + t] = gx if on else 0.0
        buf[GY * BLOCK + t] = gy if on else 0.0
        buf[AI * BLOCK + t] = a_i
        buf[AJ * BLOCK + t] = a_j
        buf[FT * BLOCK + t] = f_t if on else 0.0
        deep = max(deep, np.int64(k) if r2 < deep2 * rc2 else -1)
    return deep


# A pair's terms on its first grain i go through `load_i` / `sum_i` / `store_i`, so that
# the scatter can hold grain i's sums in registers over a run of pairs with the same i
# (`sim.kernels.forces.add_block`); `add_i` is the three in one.
@inline
def frictional_load_i(g, i):
    """Grain i's force and torque sums, to add pair terms to."""
    return g.fx[i], g.fy[i], g.torque[i]


@inline
def frictional_sum_i(acc, src, t, stride):
    """acc (`frictional_load_i`) plus the terms in column t of src (rows `stride` apart)."""
    fx, fy, torque = acc
    return (fx + src[GX * stride + t], fy + src[GY * stride + t],
            torque - src[AI * stride + t] * src[FT * stride + t])


@inline
def frictional_store_i(g, i, acc):
    g.fx[i], g.fy[i], g.torque[i] = acc


@inline
def frictional_add_i(g, src, t, stride, i):
    """Add the terms in column t of src (rows `stride` apart) to grain i."""
    frictional_store_i(g, i, frictional_sum_i(frictional_load_i(g, i), src, t, stride))


@inline
def frictional_add_j(g, src, t, stride, j):
    g.fx[j] -= src[GX * stride + t]
    g.fy[j] -= src[GY * stride + t]
    g.torque[j] -= src[AJ * stride + t] * src[FT * stride + t]


@simd
def frictionless_block(law, g, pairs, b0, m, deep2, buf):
    deep = -1
    sig2 = pairs.c[0]
    for t in range(m):
        k = b0 + np.uint64(t)
        i, j, dx, dy, r2 = separation(g, pairs, k)
        rc2 = pairs.rc2[k]
        f_over_r = frictionless_pair(law, dx, dy, r2, g.vdx[i] - g.vdx[j],
                                     g.vdy[i] - g.vdy[j], sig2[k])
        on = r2 < rc2
        buf[GX * BLOCK + t] = f_over_r * dx if on else 0.0
        buf[GY * BLOCK + t] = f_over_r * dy if on else 0.0
        deep = max(deep, np.int64(k) if r2 < deep2 * rc2 else -1)
    return deep


@inline
def frictionless_load_i(g, i):
    return g.fx[i], g.fy[i]


@inline
def frictionless_sum_i(acc, src, t, stride):
    fx, fy = acc
    return fx + src[GX * stride + t], fy + src[GY * stride + t]


@inline
def frictionless_store_i(g, i, acc):
    g.fx[i], g.fy[i] = acc


@inline
def frictionless_add_i(g, src, t, stride, i):
    frictionless_store_i(g, i, frictionless_sum_i(frictionless_load_i(g, i), src, t, stride))


@inline
def frictionless_add_j(g, src, t, stride, j):
    g.fx[j] -= src[GX * stride + t]
    g.fy[j] -= src[GY * stride + t]


@inline
def frictionless_scalar(law, g, pairs, b0, m, deep2):
    """The frictionless law as one scalar loop over pairs b0 <= k < b0 + m, adding to the
    grains at once and skipping pairs out of contact. Its few flops per pair do not pay for
    the block buffer's extra stores and loads (measured in scripts/bench_step.py), so blocks
    without a pair shared by two threads take this loop; same bits as the block pass."""
    deep = -1
    sig2 = pairs.c[0]
    for t in range(m):
        k = b0 + np.uint64(t)
        i, j, dx, dy, r2 = separation(g, pairs, k)
        rc2 = pairs.rc2[k]
        if r2 < rc2:
            f = frictionless_pair(law, dx, dy, r2, g.vdx[i] - g.vdx[j],
                                  g.vdy[i] - g.vdy[j], sig2[k])
            # each product feeds two sums, so it is rounded once, as in the block buffer
            gx = f * dx
            gy = f * dy
            g.fx[i] += gx
            g.fy[i] += gy
            g.fx[j] -= gx
            g.fy[j] -= gy
            if r2 < deep2 * rc2:
                deep = np.int64(k)
    return deep


# --- energies, for the observers (sim.kernels.stress): not on the force loop's path -------

@inline
def elastic_energy(r2, sig2):
    """The WCA potential of a contact, zero at r_c: 4 ((s/r)^12 - (s/r)^6) + 1."""
    sr2 = sig2 / r2
    sr6 = sr2 * sr2 * sr2
    return 4.0 * sr6 * (sr6 - 1.0) + 1.0


@inline
def frictional_energy(law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac):
    """One contact (r2 < r_c**2): (elastic energy, power dissipated by the normal damping,
    by the transverse force below its Coulomb limit, and by Coulomb-limited sliding), with
    the velocities the force loop damps with (dv = vd_i - vd_j, w the damping spins)."""
    r = math.sqrt(r2)
    nx = dx / r
    ny = dy / r
    v_n = dvx * nx + dvy * ny
    f_normal = repulsion_over_r(1.0 / r2, sig2) * r - law.gamma_n * v_n
    a_i = frac * r
    v_s = -dvx * ny + dvy * nx - (a_i * w_i + (r - a_i) * w_j)
    limit = law.mu * abs(f_normal)
    viscous = law.gamma_s * abs(v_s)
    p_t = min(limit, viscous) * abs(v_s)
    coulomb = limit < viscous
    return (elastic_energy(r2, sig2), law.gamma_n * v_n * v_n, 0.0 if coulomb else p_t,
            p_t if coulomb else 0.0)


@inline
def frictionless_energy(law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac):
    v_n = (dvx * dx + dvy * dy) / math.sqrt(r2)
    return elastic_energy(r2, sig2), law.gamma_n * v_n * v_n, 0.0, 0.0


FRICTIONAL = SimpleNamespace(rotates=True, n_out=5, block=frictional_block,
                             add_i=frictional_add_i, add_j=frictional_add_j,
                             load_i=frictional_load_i, sum_i=frictional_sum_i,
                             store_i=frictional_store_i, scalar=None, energy=frictional_energy)
FRICTIONLESS = SimpleNamespace(rotates=False, n_out=2, block=frictionless_block,
                               add_i=frictionless_add_i, add_j=frictionless_add_j,
                               load_i=frictionless_load_i, sum_i=frictionless_sum_i,
                               store_i=frictionless_store_i, scalar=frictionless_scalar,
                               energy=frictionless_energy)
VARIANTS = {LJFrictional: FRICTIONAL, LJFrictionless: FRICTIONLESS}


def parameters(contact, rotating):
    """The law's parameters from a scene's [contact] section (``gamma_n``, ``gamma_s``,
    ``mu``), for the variant with (``rotating``) or without the transverse force."""
    if rotating:
        return LJFrictional(float(contact.gamma_n), float(contact.gamma_s), float(contact.mu))
    return LJFrictionless(float(contact.gamma_n))
