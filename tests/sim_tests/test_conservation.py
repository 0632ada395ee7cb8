"""Conservation laws of the simulator (many disks), checked against exact statements.

* Free collisions (no base, no walls, no gravity; periodic in x): pair forces are equal and
  opposite, and the torques satisfy tau_i + tau_j = -r F, so kick-drift-kick conserves total
  momentum and total angular momentum (orbital about a fixed point, with unwrapped x, plus spin)
  exactly, up to round-off, with friction and damping on.
* No damping at all (gamma_n = 0, no transverse force): total energy (kinetic + the LJ potential
  whose -d/dr is the force, shifted to vanish at r_c, + gravity) is conserved up to the
  leapfrog's bounded O(dt^2) fluctuation.
* The frictionless kernel is the frictional kernel with mu = 0, trajectory by trajectory.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest

_TESTS = Path(__file__).resolve().parents[1]
if str(_TESTS) not in sys.path:
    sys.path.insert(0, str(_TESTS))

from reference.two_disk_ode import inertia, lj_energy, mass  # noqa: E402
from sim.config import scene_from_dict  # noqa: E402
from sim.engine import Engine  # noqa: E402


def make_scene(grains, *, dt, gamma_n, mu=0.5, gamma_s=100.0, rotation=True, base=False,
               top_wall=False, gravity=False, beta_deg=0.0, length=12.0, height=20.0,
               precision="double"):
    return scene_from_dict({
        "grains": {"explicit": grains},
        "chute": {"length": length, "height": height, "base": base, "top_wall": top_wall},
        "protocol": {"gravity": gravity, "settle_steps": 0, "dt": dt, "steps": 1000,
                     "beta_deg": beta_deg},
        "contact": {"mu": mu, "gamma_n": gamma_n, "gamma_s": gamma_s, "rotation": rotation,
                    "precision": precision},
    })


def grid_grains(n_cols, n_rows, *, length, y0, dy, seed, speed=1.0, spin=0.0, jitter=0.05,
                large_every=7, x_span=None):
    """Disks on a jittered grid, every `large_every`-th of diameter 2, random velocities.

    The columns are spread over [0, x_span) (default: the whole period `length`)."""
    rng = np.random.default_rng(seed)
    span = length if x_span is None else x_span
    out = []
    for k in range(n_cols * n_rows):
        i, j = k % n_cols, k // n_cols
        d = 2.0 if k % large_every == 3 else 1.0
        out.append(dict(x=(i + 0.5) * span / n_cols + jitter * rng.uniform(-1, 1),
                        y=y0 + dy * j + jitter * rng.uniform(-1, 1),
                        vx=speed * rng.normal(), vy=speed * rng.normal(),
                        omega=spin * rng.normal(), diameter=d))
    return out


def assert_no_initial_contacts(eng):
    s = eng.state
    d = 2 * s.radius
    L = eng.scene.chute.length
    for i in range(s.n_mobile):
        dx = s.x - s.x[i]
        dx -= L * np.round(dx / L)
        r = np.hypot(dx, s.y - s.y[i])
        r[i] = np.inf
        assert np.all(r > 0.5 * (d + d[i])), f"grain {i} starts in contact"


def unwrapped_x(eng):
    s = eng.state
    m = s.n_mobile
    return s.x[:m] + s.image_x[:m] * eng.scene.chute.length


# ------------------------------------------------------------------------------------------
# momentum and angular momentum, friction on
# ------------------------------------------------------------------------------------------
def _momenta(eng, origin):
    s = eng.state
    m_ = s.n_mobile
    d = 2 * s.radius[:m_]
    m = mass(d)
    x = unwrapped_x(eng) - origin[0]
    y = s.y[:m_] - origin[1]
    px, py = m * s.vx[:m_], m * s.vy[:m_]
    orb = x * py - y * px
    spin = inertia(d) * s.omega[:m_]
    P = np.array([px.sum(), py.sum()])
    P_scale = np.sum(np.hypot(px, py))
    L = orb.sum() + spin.sum()
    L_scale = np.sum(np.abs(orb)) + np.sum(np.abs(spin))
    return P, P_scale, L, L_scale


def _pairs_consistent_with_unwrapped(eng):
    """Angular momentum with unwrapped x is only conserved if every interacting pair's
    unwrapped separation is its minimum-image separation; check it for touching pairs."""
    s = eng.state
    xu = unwrapped_x(eng)
    L = eng.scene.chute.length
    d = 2 * s.radius[: s.n_mobile]
    for i in range(s.n_mobile):
        du = xu - xu[i]
        dmin = du - L * np.round(du / L)
        touching = np.hypot(dmin, s.y[: s.n_mobile] - s.y[i]) < 0.5 * (d + d[i]) * 1.05
        assert np.allclose(du[touching], dmin[touching]), "a contact spans a periodic image"


# A cluster in the left part of a long period: grains of the left column leave through x = 0
# (negative unwrapped x) into the empty right part, so the boundary is crossed but no contact
# spans a periodic image (then orbital angular momentum with unwrapped x would not balance).
FREE_LENGTH, FREE_SPAN = 30.0, 12.0


def _free_cluster(seed, speed, spin, large_every=3, n_rows=4):
    grains = grid_grains(4, n_rows, length=FREE_LENGTH, x_span=FREE_SPAN, y0=2.0, dy=2.6,
                         seed=seed, speed=speed, spin=spin, large_every=large_every)
    for k in range(0, len(grains), 4):  # the left column leaves through x = 0
        grains[k]["vx"] = -abs(grains[k]["vx"]) - 1.5
    return grains


@pytest.mark.parametrize("gamma_n,mu,gamma_s,precision", [
    (100.0, 0.5, 100.0, "double"), (10.0, 0.5, 100.0, "double"), (0.0, 0.3, 20.0, "double"),
    (100.0, 0.5, 100.0, "mixed")])
def test_momentum_and_angular_momentum_conserved_in_free_collisions(gamma_n, mu, gamma_s,
                                                                    precision):
    """(In mixed precision too: each pair's force is computed once and added to both grains
    with opposite signs, whatever precision the separation was computed in.)"""
    grains = _free_cluster(seed=11, speed=1.5, spin=1.0)
    eng = Engine(make_scene(grains, dt=1e-4, gamma_n=gamma_n, mu=mu, gamma_s=gamma_s,
                            length=FREE_LENGTH, precision=precision))
    assert eng.rotating
    assert_no_initial_contacts(eng)
    origin = (0.5 * FREE_SPAN, 6.0)
    P0, P_scale, L0, L_scale = _momenta(eng, origin)
    w0 = eng.in_grain_order(eng.state.omega)
    worst_P = worst_L = 0.0
    for _ in range(20):
        eng.advance(500)
        _pairs_consistent_with_unwrapped(eng)
        P, _, Lt, _ = _momenta(eng, origin)
        worst_P = max(worst_P, np.max(np.abs(P - P0)) / P_scale)
        worst_L = max(worst_L, abs(Lt - L0) / L_scale)
    s = eng.state
    assert np.any(s.image_x[: s.n_mobile] != 0), "no grain crossed the periodic boundary"
    assert np.max(np.abs(eng.in_grain_order(s.omega) - w0)) > 0.1, "no frictional collision happened"
    assert worst_P < 1e-12, f"relative momentum change {worst_P:.2e}"
    assert worst_L < 1e-10, f"relative angular momentum change {worst_L:.2e}"


def test_angular_momentum_about_any_fixed_point():
    """Another run, several reference points: conserved about all of them."""
    grains = _free_cluster(seed=7, speed=2.0, spin=2.0, large_every=5, n_rows=3)
    eng = Engine(make_scene(grains, dt=5e-5, gamma_n=30.0, length=FREE_LENGTH))
    origins = [(0.0, 0.0), (-40.0, 17.0), (6.0, 6.0)]
    before = [_momenta(eng, o) for o in origins]
    w0 = eng.in_grain_order(eng.state.omega)
    eng.advance(20000)
    _pairs_consistent_with_unwrapped(eng)
    assert np.max(np.abs(eng.in_grain_order(eng.state.omega) - w0)) > 0.1
    for o, (P0, _, L0, Ls) in zip(origins, before):
        _, _, Lt, _ = _momenta(eng, o)
        assert abs(Lt - L0) < 1e-10 * Ls, (o, Lt - L0)


# ------------------------------------------------------------------------------------------
# energy without any damping
# ------------------------------------------------------------------------------------------
ENERGY_LENGTH, ENERGY_HEIGHT, G = 20.0, 12.0, 10.0


def _energy_grains(seed):
    return grid_grains(10, 3, length=ENERGY_LENGTH, y0=1.6, dy=2.2, seed=seed, speed=1.0,
                       spin=1.0)


def _zero_mu(eng):
    """Run the frictional kernel with mu = 0 (the engine itself picks the frictionless one
    when mu = 0): the engine reads scene.contact at every advance call."""
    assert eng.rotating
    c = dataclasses.replace(eng.scene.contact, mu=0.0)
    eng.scene = dataclasses.replace(eng.scene, contact=c)
    return eng


def _total_energy(eng, gravity, beta_deg):
    s = eng.state
    m_ = s.n_mobile
    d = 2 * s.radius
    m = mass(d[:m_])
    K = 0.5 * np.sum(m * (s.vx[:m_] ** 2 + s.vy[:m_] ** 2))
    if s.omega is not None:
        K += 0.5 * np.sum(inertia(d[:m_]) * s.omega[:m_] ** 2)
    fixed = np.arange(s.n) >= m_
    U = lj_energy(s.x, s.y, d, period_x=eng.scene.chute.length, fixed=fixed)
    Ug = 0.0
    if gravity:
        b = math.radians(beta_deg)
        # g_vec = g (sin b, -cos b): U = -m g_vec . r, with the unwrapped x
        Ug = np.sum(m * G * (math.cos(b) * s.y[:m_] - math.sin(b) * unwrapped_x(eng)))
    return K + U + Ug, K, U


def _energy_series(variant, dt, gravity, beta_deg, seed, t_end=1.0, n_samples=100):
    rotation = not variant.startswith("rotation-off")
    eng = Engine(make_scene(_energy_grains(seed), dt=dt, gamma_n=0.0,
                            mu=0.5 if variant == "frictional-kernel-mu0" else 0.0,
                            rotation=rotation, base=True, top_wall=True, gravity=gravity,
                            beta_deg=beta_deg, length=ENERGY_LENGTH, height=ENERGY_HEIGHT,
                            precision="mixed" if variant.endswith("-mixed") else "double"))
    if variant == "frictional-kernel-mu0":
        _zero_mu(eng)
    else:
        assert not eng.rotating
    assert_no_initial_contacts(eng)
    k = int(round(t_end / dt / n_samples))
    E, K, U = [], [], []
    ymax = 0.0
    for i in range(n_samples + 1):
        if i:
            eng.advance(k)
        e, kin, u = _total_energy(eng, gravity, beta_deg)
        E.append(e)
        K.append(kin)
        U.append(u)
        s = eng.state
        ymax = max(ymax, float(np.max(s.y[: s.n_mobile] + s.radius[: s.n_mobile])))
    return np.array(E), np.array(K), np.array(U), ymax, eng


ENERGY_CASES = [
    pytest.param("rotation-off", False, 0.0, id="rotation-off-no-gravity"),
    pytest.param("rotation-off", True, 0.0, id="rotation-off-gravity"),
    pytest.param("rotation-off", True, 20.0, id="rotation-off-tilted-20deg"),
    pytest.param("mu0", True, 0.0, id="mu0-gravity"),
    pytest.param("frictional-kernel-mu0", True, 20.0, id="frictional-kernel-mu0-tilted"),
    pytest.param("rotation-off-mixed", True, 20.0, id="rotation-off-tilted-20deg-mixed"),
]
ENERGY_SEEDS = (3, 4, 5, 6)  # the dt^2 law is checked on the sum over a few configurations:
                             # one run's largest deviation depends on where the contacts fall
                             # within the steps (single-run ratios spread over ~2.8 to 6.5)


@pytest.mark.parametrize("variant,gravity,beta_deg", ENERGY_CASES)
def test_energy_conserved_without_damping(variant, gravity, beta_deg):
    """30 disks, base and top wall, t = 1: max |E - E0| stays below 3e-5 of the largest kinetic
    energy at dt = 1e-4 (measured: 1.4e-7 without gravity, 4.4e-6 with it) and scales as dt^2
    (measured ratio for dt halved: 3.96 to 4.24)."""
    dts = (1e-4, 5e-5)
    dev = np.zeros(len(dts))
    for seed in ENERGY_SEEDS:
        for k, dt in enumerate(dts):
            E, K, U, ymax, eng = _energy_series(variant, dt, gravity, beta_deg, seed)
            assert U.max() > 0.1, "the run should contain contacts"
            if gravity:
                # the top wall reflects positions, which is exact for the kinetic energy but
                # not for the potential energy under gravity: keep away from it
                assert ymax < ENERGY_HEIGHT
            # relative to the largest kinetic energy of the run (the energy that passes
            # through the contacts; under gravity grains fall ~6 d onto the base)
            fluct = np.max(np.abs(E - E[0])) / K.max()
            assert fluct < 3e-5 * (dt / 1e-4) ** 2, (
                f"seed {seed} dt={dt}: energy deviation {fluct:.2e} of max K")
            dev[k] += fluct
    ratio = dev[0] / dev[1]
    assert 3.0 < ratio < 5.5, f"energy fluctuation ratio {ratio:.2f} for dt halved (expect ~4)"


# ------------------------------------------------------------------------------------------
# the frictionless kernel equals the frictional one with mu = 0
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("gamma_n", [100.0, 10.0])
def test_frictionless_variant_equals_frictional_kernel_with_mu0(gamma_n):
    grains = _energy_grains(seed=8)
    kw = dict(dt=1e-4, gamma_n=gamma_n, base=True, top_wall=True, gravity=True, beta_deg=15.0,
              length=ENERGY_LENGTH, height=ENERGY_HEIGHT)
    plain = Engine(make_scene(grains, rotation=False, mu=0.5, **kw))
    zero = _zero_mu(Engine(make_scene(grains, rotation=True, mu=0.5, **kw)))
    control = Engine(make_scene(grains, rotation=True, mu=0.5, **kw))
    assert not plain.rotating and plain.state.omega is None
    assert_no_initial_contacts(plain)
    w0 = zero.in_grain_order(zero.state.omega)
    for _ in range(5):
        for e in (plain, zero, control):
            e.advance(1000)
        for q in ("x", "y", "vx", "vy", "image_x"):  # in grain-id order: storage is re-sorted
            got, want = (e.in_grain_order(getattr(e.state, q)) for e in (zero, plain))
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12,
                                       err_msg=f"{q} at step {plain.step}")
        np.testing.assert_array_equal(zero.in_grain_order(zero.state.omega), w0)  # no torque
    # the comparison is not vacuous: friction changes the trajectory
    vx_c, vx_p = (e.in_grain_order(e.state.vx) for e in (control, plain))
    assert np.max(np.abs(vx_c - vx_p)) > 1e-3
    assert np.max(np.abs(control.in_grain_order(control.state.omega) - w0)) > 1e-2
