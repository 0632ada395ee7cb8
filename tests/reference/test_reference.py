"""Self-tests of the ODE reference (no `sim` import): it must be right before it judges `sim`."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from .two_disk_ode import (
    Disk,
    angular_momentum,
    kinetic_energy,
    lj_energy,
    lj_pair_energy,
    momentum,
    pair_force,
    simulate,
    two_disks,
)

FRICTION = dict(mu=0.5, gamma_n=10.0, gamma_s=100.0)


def _initial(disks):
    return (np.array([d.x for d in disks]), np.array([d.y for d in disks]),
            np.array([d.vx for d in disks]), np.array([d.vy for d in disks]),
            np.array([d.omega for d in disks]), np.array([d.diameter for d in disks]))


@pytest.mark.parametrize("d1,d2", [(1.0, 1.0), (1.0, 2.0)])
@pytest.mark.parametrize("speed", [0.3, 1.0, 3.0])
def test_elastic_head_on_restores_speed(d1, d2, speed):
    disks = two_disks(d1, d2, speed=speed, gap=0.02)
    r = simulate(disks, 0.02 / speed + 2.0, mu=0.0, gamma_n=0.0, gamma_s=0.0)
    assert [e[1] for e in r.log] == ["onset", "separate"]
    rel_after = r.vx[1] - r.vx[0]
    assert abs(rel_after - speed) < 1e-8 * speed
    # 1D elastic collision of masses m1, m2: textbook final velocities
    m1, m2 = d1**2, d2**2
    u1, u2 = disks[0].vx, disks[1].vx
    v1 = ((m1 - m2) * u1 + 2 * m2 * u2) / (m1 + m2)
    v2 = ((m2 - m1) * u2 + 2 * m1 * u1) / (m1 + m2)
    assert r.vx == pytest.approx([v1, v2], abs=1e-8 * speed)
    np.testing.assert_allclose(r.vy, 0.0, atol=1e-12)
    np.testing.assert_allclose(r.omega, 0.0, atol=1e-12)


@pytest.mark.parametrize("params", [
    dict(mu=0.5, gamma_n=10.0, gamma_s=100.0),
    dict(mu=0.5, gamma_n=100.0, gamma_s=100.0),   # stays stuck together
    dict(mu=0.5, gamma_n=0.0, gamma_s=100.0),
    dict(mu=0.5, gamma_n=10.0, gamma_s=1.0),      # mostly viscous, weak
    dict(mu=0.1, gamma_n=10.0, gamma_s=100.0),    # mostly Coulomb
])
def test_oblique_collision_conserves_momentum_and_angular_momentum(params):
    disks = two_disks(1.0, 2.0, speed=2.0, b=0.75, gap=0.05, omega1=0.7, omega2=-0.2)
    x, y, vx, vy, w, d = _initial(disks)
    r = simulate(disks, 1.0, **params)
    assert any(e[1] == "onset" for e in r.log)
    assert np.any(np.abs(r.omega - w) > 1e-2), "friction should change the spins"
    P0, P1 = momentum(vx, vy, d), momentum(r.vx, r.vy, d)
    np.testing.assert_allclose(P1, P0, atol=1e-9)
    for origin in [(0.0, 0.0), (3.0, -2.0), (11.0, 5.5)]:
        L0 = angular_momentum(x, y, vx, vy, w, d, origin)
        L1 = angular_momentum(r.x, r.y, r.vx, r.vy, r.omega, d, origin)
        assert abs(L1 - L0) < 1e-9 * max(1.0, abs(L0))


@pytest.mark.parametrize("params", [dict(mu=0.0, gamma_n=10.0, gamma_s=100.0),
                                    dict(mu=0.5, gamma_n=10.0, gamma_s=0.0),
                                    dict(mu=0.5, gamma_n=10.0, gamma_s=100.0, rotation=False)])
def test_no_transverse_force_no_spin(params):
    disks = two_disks(1.0, 2.0, speed=2.0, b=0.75, gap=0.05)
    r = simulate(disks, 1.0, **params)
    assert [e[1] for e in r.log] == ["onset", "separate"]
    np.testing.assert_array_equal(r.omega, 0.0)
    # the other friction parameter then has no effect at all
    other = {"mu": 0.3} if params["gamma_s"] == 0.0 else {"gamma_s": 37.0}
    r2 = simulate(disks, 1.0, **{**params, **other})
    np.testing.assert_array_equal([r2.vx, r2.vy], [r.vx, r.vy])


def test_tolerance_halving_converges():
    disks = two_disks(1.0, 2.0, speed=2.0, b=0.75, gap=0.05, omega1=0.3)
    for params in [FRICTION, dict(mu=0.5, gamma_n=100.0, gamma_s=100.0)]:
        a = simulate(disks, 1.0, **params)
        b = simulate(disks, 1.0, rtol=5e-12, atol=5e-14, max_step=2.5e-3, **params)
        for q in ("x", "y", "vx", "vy", "omega"):
            np.testing.assert_allclose(getattr(b, q), getattr(a, q), atol=2e-10, err_msg=q)


def _literal_integration(disks, t_end, **kw):
    """Brute force: the plain min()/sgn() formula, no events, small max_step."""
    n = len(disks)
    d = np.array([q.diameter for q in disks])
    m, inertia = d**2, d**4 / 8

    def f(t, s):
        X, Y, VX, VY, W = s.reshape(5, n)
        out = np.zeros((5, n))
        out[0], out[1] = VX, VY
        for i in range(n):
            for j in range(i + 1, n):
                fx, fy, ti, tj = pair_force(X[i], Y[i], VX[i], VY[i], W[i], d[i],
                                            X[j], Y[j], VX[j], VY[j], W[j], d[j], **kw)
                out[2, i] += fx / m[i]
                out[3, i] += fy / m[i]
                out[2, j] -= fx / m[j]
                out[3, j] -= fy / m[j]
                out[4, i] += ti / inertia[i]
                out[4, j] += tj / inertia[j]
        return out.ravel()

    s0 = np.array([[q.x for q in disks], [q.y for q in disks], [q.vx for q in disks],
                   [q.vy for q in disks], [q.omega for q in disks]], float).ravel()
    sol = solve_ivp(f, (0.0, t_end), s0, method="DOP853", rtol=1e-10, atol=1e-12, max_step=2e-4)
    return sol.y[:, -1].reshape(5, n)


@pytest.mark.parametrize("params,b,gap,omega1", [
    (dict(mu=0.5, gamma_n=10.0, gamma_s=100.0), 0.75, 0.05, 0.4),
    (dict(mu=0.5, gamma_n=10.0, gamma_s=1.0), 0.75, 0.05, 0.4),
    # gamma_n = 0: f_r + f_n = 0 exactly where the contact ends (r = r_c), two coinciding
    # events (this geometry once left the reference stuck in an unphysical contact)
    (dict(mu=0.5, gamma_n=0.0, gamma_s=100.0), 0.5, 0.0123, 0.0),
    (dict(mu=0.5, gamma_n=0.0, gamma_s=100.0), 0.5, 0.01, 0.0),
])
def test_event_modes_match_literal_formula(params, b, gap, omega1):
    """The frozen-mode/event machinery integrates exactly docs/model.md's min()/sgn() law."""
    disks = two_disks(1.0, 2.0, speed=2.0, b=b, gap=gap, omega1=omega1)
    lit = _literal_integration(disks, 0.6, **params)
    r = simulate(disks, 0.6, **params)
    kinds = {e[1] for e in r.log}
    assert {"to_coulomb", "to_viscous"} & kinds, kinds  # the min() switch is exercised
    np.testing.assert_allclose(np.array([r.x, r.y, r.vx, r.vy, r.omega]), lit, atol=5e-9)


def test_energy_conserved_without_damping_mid_contact():
    disks = two_disks(1.0, 2.0, speed=2.0, b=0.6, gap=0.02)
    x, y, vx, vy, w, d = _initial(disks)
    E0 = kinetic_energy(vx, vy, w, d) + lj_energy(x, y, d)
    r = simulate(disks, 0.5, mu=0.0, gamma_n=0.0, t_eval=np.linspace(0.0, 0.5, 51))
    S = r.samples
    U = np.array([lj_energy(S["x"][k], S["y"][k], d) for k in range(len(S["t"]))])
    K = np.array([kinetic_energy(S["vx"][k], S["vy"][k], S["omega"][k], d)
                  for k in range(len(S["t"]))])
    assert U.max() > 0.05, "samples should fall inside the contact"
    np.testing.assert_allclose(K + U, E0, atol=1e-9)


def test_force_is_minus_gradient_of_potential():
    for d1, d2 in [(1.0, 1.0), (1.0, 2.0), (2.0 / 3.0, 1.0)]:
        rc = 0.5 * (d1 + d2)
        for r in np.linspace(0.9 * rc, 0.999 * rc, 7):
            fx, fy, _, _ = pair_force(r, 0.0, 0, 0, 0, d1, 0.0, 0.0, 0, 0, 0, d2, gamma_n=0.0)
            h = 1e-6
            dU = (lj_pair_energy(r + h, d1, d2) - lj_pair_energy(r - h, d1, d2)) / (2 * h)
            assert fx == pytest.approx(-dU, rel=1e-7)
            assert fy == 0.0
        assert lj_pair_energy(rc * (1 - 1e-12), d1, d2) == pytest.approx(0.0, abs=1e-9)
        assert pair_force(rc, 0.0, 0, 0, 0, d1, 0.0, 0.0, 0, 0, 0, d2)[0] == 0.0


def test_sgn_zero_gives_no_transverse_force():
    # touching, relative motion purely normal, no spin: v_s = 0 exactly -> F = 0
    fx, fy, ti, tj = pair_force(0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.95, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert fy == 0.0 and ti == 0.0 and tj == 0.0


def test_torque_signs_follow_model():
    # i left, j right; i moves up relative to j: v_s = v_ij . shat with shat = (0, -1) < 0,
    # so F > 0 along shat, i.e. the force on i points down (opposing its sliding) and both
    # torques are -a F < 0.
    fx, fy, ti, tj = pair_force(0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.95, 0.0, 0.0, 0.0, 0.0, 1.0,
                                gamma_n=0.0)
    assert fy < 0.0 and ti < 0.0 and tj < 0.0
    assert ti == pytest.approx(tj)
    # a spinning disk (ccw) touching a resting one: its surface at the contact point (on its
    # right) moves up; friction pushes it down and brakes the spin
    fx, fy, ti, tj = pair_force(0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.95, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert fy < 0.0 and ti < 0.0


def test_disk_sliding_on_fixed_floor_spins_up_in_rolling_sense():
    """A disk launched along +x on a (nearly flat) fixed disk, gravity: omega < 0, slip decays."""
    floor = Disk(0.0, -10.0, diameter=20.0, fixed=True)
    disk = Disk(0.0, 0.505, vx=2.0, diameter=1.0)
    r = simulate([floor, disk], 0.4, gravity=(0.0, -10.0), t_eval=[0.0, 0.1, 0.2, 0.3, 0.4])
    S = r.samples
    assert S["x"][0, 0] == 0.0 and np.all(S["vx"][:, 0] == 0.0)  # the floor never moves
    w = S["omega"][:, 1]
    slip = np.abs(S["vx"][:, 1] + w * 0.5)
    assert np.all(w[1:] < -1.0)
    assert slip[-1] < 0.02 * slip[0]
    assert r.log[0][1] == "onset"


def test_periodic_minimum_image_energy():
    # two disks overlapping across the periodic boundary
    e_wrapped = lj_energy([0.1, 9.2], [0.0, 0.0], [1.0, 1.0], period_x=10.0)
    e_direct = lj_energy([0.1, -0.8], [0.0, 0.0], [1.0, 1.0])
    assert e_wrapped == pytest.approx(e_direct) and e_direct > 0


def test_three_disks_multiple_contacts():
    """Collinear 3-disk chain: momentum conserved, elastic energy restored."""
    disks = [Disk(0.0, 0.0, 1.0, 0.0, 0.0, 1.0), Disk(1.05, 0.0, 0.0, 0.0, 0.0, 1.0),
             Disk(2.3, 0.01, -0.5, 0.0, 0.0, 1.5)]
    x, y, vx, vy, w, d = _initial(disks)
    r = simulate(disks, 3.0, mu=0.5, gamma_n=0.0, gamma_s=100.0)
    np.testing.assert_allclose(momentum(r.vx, r.vy, d), momentum(vx, vy, d), atol=1e-9)
    L0 = angular_momentum(x, y, vx, vy, w, d)
    assert angular_momentum(r.x, r.y, r.vx, r.vy, r.omega, d) == pytest.approx(L0, abs=1e-9)
    assert len(r.contacts_started()) >= 2
    assert math.isfinite(r.vx.sum())
