"""The contact law of docs/model.md, in one place: LJ repulsion, normal damping,
transverse force.

Everything the rest of the code needs from a contact law lives here (`sim.kernels.contact`
lists the laws):

- the parameters (a namedtuple per variant: ``LJFrictional`` with the transverse force and
  spin, ``LJFrictionless`` without, for scenes with ``contact.rotation = false``, mu = 0 or
  gamma_s = 0, which then pay nothing for it; ``LJFrictionalMixed``,
  ``LJFrictionlessMixed`` the same for ``contact.precision = "mixed"``);
- the per-pair constants the pair-list build stores (`pair_constants`: sigma_ij**2);
- the row pass: the law over the slots of a chunk of the row layout (`sim.kernels.rows`),
  one lane a grain, vectorised by the force loop's noalias kernel (`sim.kernels.forces`),
  writing the partners' terms into rows of a buffer and the lanes' sums (`row_terms`), and
  how those are added to the grains (`j_terms`, `lane_sums`, `add`); written once over what
  a slot reads of its grains (`sim.kernels.partners`: ``exact`` in double precision,
  ``mixed`` from the packed float32 data), one variant each;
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

from sim.kernels import partners
from sim.kernels._jit import inline
from sim.kernels.layout import ROW_LANES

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


# The row pass (`sim.kernels.forces`): rows of the force buffer, one column a slot of the
# piece of a chunk being computed (`sim.kernels.layout.Rows`): the force on the row's grain
# (x, y) and, frictional only, the torque on the partner; and rows of the lane sums (ROW_LANES
# each): the force (and torque) sums of the lanes' grains, then each lane's least
# r**2 - deep2 r_c**2 (negative: a pair closer than the overlap bound, which the force loop
# then looks for).
GX, GY, TJ = range(3)
SX, SY, ST = range(3)


def _frictional_row_terms(partners):
    """The frictional row pass over what ``partners`` reads of a slot
    (`sim.kernels.partners`: ``exact`` or ``mixed``)."""
    @inline
    def row_terms(law, g, rows, s0, q0, q1, r0, deep2, buf, stride, acc):
        """Pairs q0 <= q < q1 of the rows of the chunk whose slots start at s0 and whose
        lanes start at r0: terms into buf (column (q - q0) ROW_LANES + lane), the lanes'
        sums and least r**2 - deep2 r_c**2 into acc.
        A slot out of contact (r >= r_c, the padding included) gives zero terms: no branch,
        so that LLVM computes the ROW_LANES lanes as one vector; the lanes' grains are
        loaded once, their partners through gathers."""
        deep_row = 3 * ROW_LANES
        for qq in range(q1 - q0):
            for lane in range(ROW_LANES):
                t, s, i, j, dx, dy, r2, rc2, dvx, dvy = partners(g, rows, s0, q0, qq, r0, lane)
                gx, gy, a_i, a_j, f_t = frictional_pair(law, dx, dy, r2, dvx, dvy, g.wd[i],
                                                        g.wd[j], rows.c[0, s], rows.frac[s])
                on = r2 < rc2
                gx = gx if on else 0.0
                gy = gy if on else 0.0
                f_t = f_t if on else 0.0
                buf[GX * stride + t] = gx
                buf[GY * stride + t] = gy
                buf[TJ * stride + t] = a_j * f_t
                acc[SX * ROW_LANES + lane] += gx
                acc[SY * ROW_LANES + lane] += gy
                acc[ST * ROW_LANES + lane] -= a_i * f_t
                acc[deep_row + lane] = min(acc[deep_row + lane], r2 - deep2 * rc2)
    return row_terms


@inline
def frictional_j_terms(src, t, stride):
    """What slot column t of src adds to the partner's force and torque sums."""
    return (-src[np.uint64(GX * stride) + t], -src[np.uint64(GY * stride) + t],
            -src[np.uint64(TJ * stride) + t])


@inline
def frictional_lane_sums(acc, lane):
    """What the pairs of a lane's row add to its grain."""
    return (acc[SX * ROW_LANES + lane], acc[SY * ROW_LANES + lane],
            acc[ST * ROW_LANES + lane])


@inline
def frictional_add(g, a, terms):
    """Add terms (`frictional_j_terms`, `frictional_lane_sums`) to grain a. (x + (-y) is x - y,
    bit for bit.)"""
    g.fx[a] += terms[0]
    g.fy[a] += terms[1]
    g.torque[a] += terms[2]


def _frictionless_row_terms(partners):
    """`_frictional_row_terms` without the transverse force."""
    @inline
    def row_terms(law, g, rows, s0, q0, q1, r0, deep2, buf, stride, acc):
        deep_row = 2 * ROW_LANES
        for qq in range(q1 - q0):
            for lane in range(ROW_LANES):
                t, s, i, j, dx, dy, r2, rc2, dvx, dvy = partners(g, rows, s0, q0, qq, r0, lane)
                f_over_r = frictionless_pair(law, dx, dy, r2, dvx, dvy, rows.c[0, s])
                on = r2 < rc2
                gx = f_over_r * dx if on else 0.0
                gy = f_over_r * dy if on else 0.0
                buf[GX * stride + t] = gx
                buf[GY * stride + t] = gy
                acc[SX * ROW_LANES + lane] += gx
                acc[SY * ROW_LANES + lane] += gy
                acc[deep_row + lane] = min(acc[deep_row + lane], r2 - deep2 * rc2)
    return row_terms


@inline
def frictionless_j_terms(src, t, stride):
    return -src[np.uint64(GX * stride) + t], -src[np.uint64(GY * stride) + t]


@inline
def frictionless_lane_sums(acc, lane):
    return acc[SX * ROW_LANES + lane], acc[SY * ROW_LANES + lane]


@inline
def frictionless_add(g, a, terms):
    g.fx[a] += terms[0]
    g.fy[a] += terms[1]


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


def _variant(rotates, row_terms, mixed):
    if rotates:
        return SimpleNamespace(rotates=True, n_terms=3, n_sums=3, row_terms=row_terms,
                               j_terms=frictional_j_terms, lane_sums=frictional_lane_sums,
                               add=frictional_add, energy=frictional_energy, mixed=mixed)
    return SimpleNamespace(rotates=False, n_terms=2, n_sums=2, row_terms=row_terms,
                           j_terms=frictionless_j_terms, lane_sums=frictionless_lane_sums,
                           add=frictionless_add, energy=frictionless_energy, mixed=mixed)


# (contact.precision = "mixed": the partners' data as float32 pairs, `sim.kernels.partners`)
LJFrictionalMixed = namedtuple("LJFrictionalMixed", LJFrictional._fields)
LJFrictionlessMixed = namedtuple("LJFrictionlessMixed", LJFrictionless._fields)
VARIANTS = {
    LJFrictional: _variant(True, _frictional_row_terms(partners.exact), False),
    LJFrictionless: _variant(False, _frictionless_row_terms(partners.exact), False),
    LJFrictionalMixed: _variant(True, _frictional_row_terms(partners.mixed), True),
    LJFrictionlessMixed: _variant(False, _frictionless_row_terms(partners.mixed), True),
}


def parameters(contact, rotating):
    """The law's parameters from a scene's [contact] section (``gamma_n``, ``gamma_s``,
    ``mu``, ``precision``), for the variant with (``rotating``) or without the transverse
    force."""
    mixed = contact.precision == "mixed"
    if rotating:
        cls = LJFrictionalMixed if mixed else LJFrictional
        return cls(float(contact.gamma_n), float(contact.gamma_s), float(contact.mu))
    return (LJFrictionlessMixed if mixed else LJFrictionless)(float(contact.gamma_n))
