"""The time-step check: the largest dt a scene can run at, estimated before it runs.

Three limits, each a rule the engine enforces or a failure the stability map shows
(`scripts/stress_stability.py`):

1. **Damping.** A damping rate c = gamma / m_red needs dt * c below a bound that depends
   on the damping-velocity variant; the transverse force, which also spins both disks,
   counts three times, and so does the normal damping, for a grain's contacts in a dense
   pile damp it together (`NORMAL_WEIGHT`).
2. **Speed.** A grain may move at most `MAX_STEP` of its diameter in one step (the engine's
   TOO_FAST stop). The speeds the scene produces: the fall from the initial placement
   (from the top of the placement band to the base line: sqrt(2 g h)), the explicit
   grains' own speeds, or those of the state a run starts from. Without normal damping the
   grains never settle and collisions pass energy on: single grains then reach twice that
   (`ELASTIC_SPEEDUP`).
3. **Contact stiffness at the load.** The LJ wall stiffens steeply under compression
   (72 / r_c**2 at contact, ~50x that at a third of the contact distance; the law's own
   force and stiffness, `sim.kernels.contact_lj`), so what matters
   is the overlap the load produces: the larger of the weight of the bed on its bottom
   contact (`FORCE_CHAIN` x the mean weight of a column one grain wide) and a collision at
   the speed above, integrated as a damped two-body impact. The contact frequency there,
   omega = sqrt(k(overlap) / m_red), needs omega * dt <= `STIFFNESS_LIMIT`. A load that
   presses the grains deeper than `MAX_LOAD_OVERLAP` cannot run at any dt (the engine stops
   at an overlap of half the contact distance).

Everything is evaluated for the lightest pair: two of the smallest grains (reduced mass
m / 2), or one against a fixed base disk (reduced mass m). How the constants were set is
in the README ("Accuracy against cost, stability"); `tests/sim_tests/test_stability.py`
holds the map's points the check must refuse and accept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# The engine's bounds (sim.engine; config must not import the engine: a test checks that
# the values agree).
MAX_STEP = 0.1                 # sim.engine.MAX_STEP_FRACTION / 2: diameters a step
MAX_OVERLAP = 0.5              # sim.engine.MAX_OVERLAP: of the contact distance

# Calibrated on the stability map (README): each is the value between the largest dt that
# ran and the smallest that failed, rounded towards refusing.
DAMPING_LIMIT = {"half_step": 1.6, "predicted": 0.8}   # dt * gamma / m_red
TRANSVERSE_WEIGHT = 3.0        # the transverse damping also spins both disks
# In a dense pile a grain's normal contacts damp it together (the damping matrix of a
# packing has eigenvalues a few times a lone pair's). Measured on the base scene with
# gamma_n = 300 (gamma_s = 100), t = 300 after the tilt, 3 seeds: dt = 1.2e-3 failed 3/3
# while settling, 1e-3 failed 1/3 (at t = 234), 8.5e-4 ran 3/3; the lone-pair bound gave
# 2.7e-3. With the weight the check gives 8.9e-4; where gamma_n = gamma_s (the map) the
# transverse limit was already the same.
NORMAL_WEIGHT = 3.0
ELASTIC_SPEEDUP = 2.0          # fastest grain over the fall speed without normal damping
STIFFNESS_LIMIT = 0.75         # omega * dt at the load's overlap
MAX_LOAD_OVERLAP = 0.475       # 0.95 x MAX_OVERLAP: many-body contacts add the rest
FORCE_CHAIN = 3.0              # largest contact force / mean column weight (the base flow
                               # peaks at an overlap of ~0.27-0.3, which this reproduces)
PLACEMENT_CLEARANCE = 0.05     # sim.build: the band starts this far above the base disks


@dataclass(frozen=True)
class Load:
    """What presses the grains together at the start: the speed of the fastest grain and
    where it comes from (for the messages)."""

    speed: float
    source: str


def _law(law):
    """The contact law module (`sim.kernels.contact`): its force and stiffness are the ones
    the kernels use. Imported on demand: it brings Numba, which config checks do not need
    otherwise."""
    from sim.kernels.contact import LAWS

    return LAWS[law]


def static_overlap(force: float, rc: float, law: str = "lj") -> float:
    """Overlap (fraction of rc) at which the law's repulsion balances `force`."""
    if force <= 0:
        return 0.0
    repulsion = _law(law).repulsion
    lo, hi = 0.2, 1.0  # LJ at 0.2 rc: ~1e10, above any load of a real scene
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if repulsion(mid, rc) > force:
            lo = mid
        else:
            hi = mid
    return 1.0 - hi


def impact_overlap(speed: float, m_red: float, gamma: float, rc: float,
                   law: str = "lj") -> float:
    """Deepest overlap (fraction of rc) of a head-on collision at closing `speed` with
    normal damping `gamma` (m_red r'' = F(r) - gamma r'), integrated by velocity Verlet with
    a step well inside the contact's own period."""
    if speed <= 0:
        return 0.0
    repulsion, stiffness = _law(law).repulsion, _law(law).stiffness
    k_contact = stiffness(1.0, rc)
    r, v = rc, -speed
    for _ in range(200_000):
        if v >= 0 or r <= 0.2 * rc:
            break
        omega = math.sqrt(max(stiffness(r / rc, rc), k_contact) / m_red)
        h = min(0.01 * rc / abs(v), 0.02 / omega, 0.2 * m_red / gamma if gamma > 0 else math.inf)
        v += 0.5 * h * (repulsion(r / rc, rc) - gamma * v) / m_red
        r += h * v
        v += 0.5 * h * (repulsion(r / rc, rc) - gamma * v) / m_red
    return 1.0 - r / rc


def placement_load(scene) -> Load:
    """The fastest grain a scene's own start produces: the fall from its placement."""
    g, ch, pr = scene.grains, scene.chute, scene.protocol
    grav = pr.g if pr.gravity else 0.0
    floor = (ch.base_diameter / 2 if ch.base else 0.0) + PLACEMENT_CLEARANCE
    if g.explicit:
        top = max(e.y + e.diameter / 2 for e in g.explicit)
        own = max(math.hypot(e.vx, e.vy) + abs(e.omega) * e.diameter / 2
                  for e in g.explicit)
        # two explicit grains may meet head on
        own *= 2.0 if len(g.explicit) > 1 else 1.0
        fall = math.sqrt(2.0 * grav * max(top, 0.0))
        speed = math.hypot(fall, own)
        return Load(speed, f"the explicit grains (falling from y = {top:.3g} and moving)"
                    if fall else "the explicit grains' own speeds")
    area_small = g.n_small * math.pi / 4 * (
        (g.d_small ** 3 - g.d_small_min ** 3) / (3 * (g.d_small - g.d_small_min))
        if g.polydisperse else g.d_small ** 2)
    area = area_small + g.n_large * math.pi / 4 * g.d_large ** 2
    top = floor + area / (g.fill_fraction * ch.length)
    if g.large_placement == "base" and g.n_large:
        top = max(top, floor + max(g.n_large * math.pi / 4 * g.d_large ** 2
                                   / (g.fill_fraction * ch.length), g.d_large))
    return Load(math.sqrt(2.0 * grav * top),
                f"the fall from the initial placement (up to y = {top:.3g})")


def dt_limit(scene, load: Load | None = None) -> tuple[float, str, str | None]:
    """``(dt_max, why, infeasible)``: the largest dt the scene is expected to run at and
    what sets it; `infeasible` is a sentence (naming the key) when no dt can run it.
    `load` replaces the placement's fall (a run that starts from a saved state)."""
    g, c, ch, pr = scene.grains, scene.contact, scene.chute, scene.protocol
    if g.explicit:
        diams = [e.diameter for e in g.explicit]
        n = len(diams)
    else:
        diams = [g.d_small_min if g.polydisperse else g.d_small] * bool(g.n_small)
        diams += [g.d_large] * bool(g.n_large)
        n = g.n_small + g.n_large
    d_min = min(diams)
    m_min = d_min ** 2
    # (contact distance, reduced mass, what, hit at full speed): the falling grains land on
    # grains; only the lowest reach the base, from a height of the order of the clearance
    pairs = []
    if n >= 2:
        pairs.append((d_min, m_min / 2, f"two of the smallest grains (d = {d_min:g})", True))
    if ch.base:
        pairs.append(((d_min + ch.base_diameter) / 2, m_min,
                      f"a smallest grain (d = {d_min:g}) on a base disk", n < 2))
    if not pairs:  # one grain, no base: nothing to collide with
        pairs.append((d_min, m_min, f"the grain (d = {d_min:g})", False))
    load = load or placement_load(scene)
    elastic = c.gamma_n <= 0.0
    speed = load.speed * (ELASTIC_SPEEDUP if elastic else 1.0)
    speed_note = (f"{load.source}: speed {load.speed:.3g}" + (
        f", x {ELASTIC_SPEEDUP:g} without normal damping (contact.gamma_n = 0)"
        if elastic else ""))
    limits = []
    if speed > 0:
        limits.append((MAX_STEP * d_min / speed,
                       f"{speed_note}; a grain of d = {d_min:g} may move {MAX_STEP:g} d a step"))
    variant = f'protocol.damping_velocity = "{pr.damping_velocity}"'
    bound = DAMPING_LIMIT.get(pr.damping_velocity, min(DAMPING_LIMIT.values()))
    inv_m_red = max(1.0 / mu for _, mu, _, _ in pairs)
    if c.gamma_n > 0:
        limits.append((bound / (NORMAL_WEIGHT * c.gamma_n * inv_m_red),
                       f"contact.gamma_n = {c.gamma_n:g} on the smallest grains (d = {d_min:g}) "
                       f"with {variant}"))
    if scene.rotating:
        limits.append((bound / (TRANSVERSE_WEIGHT * c.gamma_s * inv_m_red),
                       f"contact.gamma_s = {c.gamma_s:g} on the smallest grains (d = {d_min:g}) "
                       f"with {variant}"))
    weight = (pr.g if pr.gravity else 0.0) * _mass_per_length(scene) * d_min
    law = getattr(c, "law", "lj")  # the only law so far has no scene key
    infeasible = None
    for rc, mu, what, hit in pairs:
        # the weight presses grains on grains and on the base; the fall grains on grains
        ov_static = static_overlap(FORCE_CHAIN * weight, rc, law)
        ov_impact = impact_overlap(speed if hit else 0.0, mu, c.gamma_n, rc, law)
        ov = max(ov_static, ov_impact)
        cause = (f"the weight of the bed (protocol.g = {pr.g:g})" if ov_static >= ov_impact
                 else speed_note)
        if ov >= MAX_LOAD_OVERLAP and infeasible is None:
            key = "protocol.g" if pr.gravity and pr.g > 0 else "grains.explicit"
            now = f"{key} = {pr.g:g}" if key == "protocol.g" else key
            infeasible = (f"{now} presses {what} together by {ov:.2f} of their contact "
                          f"distance ({cause}), beyond the {MAX_LOAD_OVERLAP:g} a run can take "
                          f"at any protocol.dt; lower protocol.g or start the grains lower "
                          f"(raise grains.fill_fraction)")
        omega = math.sqrt(_law(law).stiffness(1.0 - min(ov, 0.6), rc) / mu)
        limits.append((STIFFNESS_LIMIT / omega,
                       f"the contact stiffness of {what} at the overlap {ov:.2f} that "
                       f"{cause} produces"))
    dt_max, why = min(limits)
    return dt_max, why, infeasible


def _mass_per_length(scene) -> float:
    g, ch = scene.grains, scene.chute
    if g.explicit:
        mass = sum(e.diameter ** 2 for e in g.explicit)
    else:
        m_small = ((g.d_small ** 3 - g.d_small_min ** 3) / (3 * (g.d_small - g.d_small_min))
                   if g.polydisperse else g.d_small ** 2)
        mass = g.n_small * m_small + g.n_large * g.d_large ** 2
    return mass / ch.length
