"""Two-body collisions of the simulator against the independent ODE reference (tests/reference).

What a fixed-step leapfrog can and cannot do here, which sets the tolerances below:

* Smooth, position-only forces (LJ repulsion inside a contact; the Coulomb branch of the
  transverse force with gamma_n = 0) are integrated to second order: the error at a fixed time
  falls 4x per halving of dt.
* The normal damping force jumps from 0 to -gamma_n v_n when a contact begins (and back when it
  ends).  A fixed step resolves the instant only to within dt/2, so every contact onset/end adds
  a velocity error of up to ~(gamma_n / m_red) v dt / 2 whose sign depends on where the instant
  falls inside the step ("phase noise", first order in dt but erratic).  The collision tables
  therefore check an absolute, first-order tolerance, and the *order* is measured separately in
  runs that start inside a contact and stop before it ends (no onset/end inside the run).
* Velocity-dependent forces (normal damping, the viscous branch of the transverse force) must
  see the velocity at the time of the force for second order; the second-order tests below say
  so and fail if the kernel uses a lagged (half-step) velocity.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

_TESTS = Path(__file__).resolve().parents[1]
if str(_TESTS) not in sys.path:
    sys.path.insert(0, str(_TESTS))

from reference.two_disk_ode import Disk, simulate, two_disks  # noqa: E402
from sim.config import scene_from_dict  # noqa: E402
from sim.engine import Engine  # noqa: E402

LENGTH = 50.0
FRICTION = dict(mu=0.5, gamma_s=100.0)


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------
def make_scene(disks, *, dt, gamma_n, mu=0.5, gamma_s=100.0, rotation=True, base=False,
               gravity=False, length=LENGTH, height=20.0, top_wall=False, beta_deg=0.0,
               damping_velocity="predicted"):
    grains = [dict(x=float(d.x), y=float(d.y), vx=float(d.vx), vy=float(d.vy),
                   omega=float(d.omega), diameter=float(d.diameter)) for d in disks if not d.fixed]
    return scene_from_dict({
        "grains": {"explicit": grains},
        "chute": {"length": length, "height": height, "base": base, "top_wall": top_wall},
        "protocol": {"gravity": gravity, "settle_steps": 0, "dt": dt, "steps": 1000,
                     "beta_deg": beta_deg, "damping_velocity": damping_velocity},
        "contact": {"mu": mu, "gamma_n": gamma_n, "gamma_s": gamma_s, "rotation": rotation},
    })


def run_sim(disks, t_end, *, dt, **contact):
    eng = Engine(make_scene(disks, dt=dt, **contact))
    n = int(round(t_end / dt))
    assert abs(n * dt - t_end) < 1e-9 * max(1.0, t_end), "t_end must be a whole number of steps"
    eng.advance(n)
    return eng


def sim_arrays(eng):
    s = eng.state
    m = s.n_mobile
    omega = s.omega[:m] if s.omega is not None else np.zeros(m)
    x = s.x[:m] + s.image_x[:m] * eng.scene.chute.length
    return dict(x=x, y=s.y[:m].copy(), vx=s.vx[:m].copy(), vy=s.vy[:m].copy(), omega=omega.copy())


def reduced_mass(d1, d2):
    m1, m2 = d1**2, d2**2
    return m1 * m2 / (m1 + m2)


def contact_omega2(d1, d2):
    """Squared frequency of the linearised LJ contact at r_c: k = 72 / r_c^2 over m_red."""
    rc = 0.5 * (d1 + d2)
    return 72.0 / rc**2 / reduced_mass(d1, d2)


def observed_orders(errors):
    e = np.asarray(errors)
    return np.log2(e[:-1] / e[1:])


def range_order(errors, dts):
    """Order over the whole dt range (first against last): a kink of the force law inside
    the interval (Coulomb <-> viscous switch) makes pairwise orders scatter around it."""
    e = np.asarray(errors)
    return float(np.log(e[0] / e[-1]) / np.log(dts[0] / dts[-1]))


def _snap_to_step(t, dt):
    return round(t / dt) * dt


# ------------------------------------------------------------------------------------------
# head-on collisions: restitution table against the reference
# ------------------------------------------------------------------------------------------
HEAD_ON_DTS = (2e-5, 1e-5)
HEAD_ON_GAP = 0.0123  # not a round number of steps: a generic onset phase


def head_on_tolerance(speed, gamma_n, d1, d2, dt):
    """Velocity tolerance for a whole collision (onset and end inside the run).

    First-order part: the damping force jumps by gamma_n v_n at the onset, which a step
    resolves to within dt/2, an error of up to (gamma_n / m_red) v dt / 2 (similar, smaller, at
    the end of the contact, plus any velocity lag): coefficient 0.5; the largest measured over
    this table is 0.12 (gamma_n = 10, v = 3).
    Second-order part: the LJ contact, ~ v (omega_c dt)^2 (largest measured coefficient 0.1).
    """
    return speed * dt * (0.5 * gamma_n / reduced_mass(d1, d2)
                         + contact_omega2(d1, d2) * dt) + 1e-10


@pytest.mark.parametrize("d2", [1.0, 2.0])
@pytest.mark.parametrize("gamma_n", [0.0, 10.0, 30.0, 100.0])
@pytest.mark.parametrize("speed", [0.3, 1.0, 3.0])
def test_head_on_collision_matches_reference(d2, gamma_n, speed):
    d1 = 1.0
    disks = two_disks(d1, d2, speed=speed, gap=HEAD_ON_GAP)
    t_end = _snap_to_step(HEAD_ON_GAP / speed + 1.5, max(HEAD_ON_DTS))
    ref = simulate(disks, t_end, gamma_n=gamma_n, **FRICTION)
    assert ref.log[0][1] == "onset"
    separated = any(e[1].startswith("separate") for e in ref.log)
    e_ref = (ref.vx[1] - ref.vx[0]) / speed  # restitution measured at t_end
    rc = 0.5 * (d1 + d2)
    for dt in HEAD_ON_DTS:
        got = sim_arrays(run_sim(disks, t_end, dt=dt, gamma_n=gamma_n, **FRICTION))
        tol = head_on_tolerance(speed, gamma_n, d1, d2, dt)
        e_sim = (got["vx"][1] - got["vx"][0]) / speed
        msg = (f"d2={d2} gamma_n={gamma_n} v={speed} dt={dt}: e_sim={e_sim:.8f} "
               f"e_ref={e_ref:.8f} (separated in ref: {separated}); vx sim={got['vx']} "
               f"ref={ref.vx}; tol={tol:.2e}")
        np.testing.assert_allclose(got["vx"], ref.vx, rtol=0, atol=tol, err_msg=msg)
        assert abs(e_sim - e_ref) <= 2 * tol / speed, msg
        np.testing.assert_allclose(got["vy"], 0.0, atol=1e-13)
        np.testing.assert_allclose(got["omega"], 0.0, atol=1e-13)
        # positions: the velocity error integrated over the run
        np.testing.assert_allclose(got["x"], ref.x, rtol=0, atol=tol * t_end + 1e-10,
                                   err_msg=msg)
        # stuck or apart: the same answer as the reference unless it is marginal
        r_sim, r_ref = got["x"][1] - got["x"][0], ref.x[1] - ref.x[0]
        if abs(r_ref - rc) > 10 * tol * t_end:
            assert (r_sim < rc) == (r_ref < rc), msg
        if gamma_n == 0.0:
            assert separated
            assert e_sim == pytest.approx(1.0, abs=2 * tol / speed)


def test_elastic_head_on_equal_disks_exchange_velocities():
    disks = two_disks(1.0, 1.0, speed=2.0, gap=HEAD_ON_GAP)
    got = sim_arrays(run_sim(disks, 0.5, dt=1e-5, gamma_n=0.0, **FRICTION))
    np.testing.assert_allclose(got["vx"], [-1.0, 1.0], atol=2.0 * (contact_omega2(1, 1) * 1e-10))


# ------------------------------------------------------------------------------------------
# order of convergence, measured where no contact begins or ends during the run
# ------------------------------------------------------------------------------------------
ORDER_DTS = (1e-4, 5e-5, 2.5e-5)
IN_CONTACT = -1e-12  # start just inside the contact distance: the contact is on from t = 0
T_MID = 0.05         # the contacts below are all still on at this time (checked)


def _errors_against_reference(disks, t_end, params, quantities=("vx", "vy", "omega"),
                              damping_velocity="predicted"):
    ref = simulate(disks, t_end, **params)
    assert not any(e[1].rstrip("*") in ("separate", "onset") for e in ref.log), ref.log
    errs = []
    for dt in ORDER_DTS:
        got = sim_arrays(run_sim(disks, t_end, dt=dt, damping_velocity=damping_velocity,
                                 **params))
        errs.append(max(np.max(np.abs(got[q] - getattr(ref, q))) for q in quantities))
    return np.array(errs), ref


ORDER_CASES = [  # (contact parameters, impact parameter b, initial spin of disk 1)
    pytest.param(dict(gamma_n=0.0, mu=0.5, gamma_s=100.0), 0.0, 0.0, id="elastic-head-on"),
    # gamma_n = 0, sliding contact: the transverse force stays on its Coulomb branch
    # mu |f_r| (positions only) throughout the interval
    pytest.param(dict(gamma_n=0.0, mu=0.5, gamma_s=100.0), 0.5, 0.0, id="gn0-coulomb-oblique"),
    pytest.param(dict(gamma_n=10.0, mu=0.5, gamma_s=100.0), 0.0, 0.0, id="gn10-head-on"),
    pytest.param(dict(gamma_n=100.0, mu=0.5, gamma_s=100.0), 0.0, 0.0, id="gn100-head-on"),
    pytest.param(dict(gamma_n=100.0, mu=0.5, gamma_s=100.0), 0.5, 0.5, id="gn100-oblique"),
    pytest.param(dict(gamma_n=10.0, mu=0.5, gamma_s=3.0), 0.5, 0.5, id="gn10-gs3-oblique"),
    # gamma_n = 0 but spinning, weak gamma_s: the viscous transverse branch -gamma_s v_s
    # (velocity dependent) takes over early in the contact
    pytest.param(dict(gamma_n=0.0, mu=0.5, gamma_s=3.0), 0.0, 0.5, id="gn0-viscous-spin"),
]


@pytest.mark.parametrize("speed", [1.0, 3.0])
@pytest.mark.parametrize("params,b,omega1", ORDER_CASES)
def test_contact_converges_to_reference(params, b, omega1, speed):
    """Inside a contact the simulator converges to the reference ODE (at least first order)."""
    disks = two_disks(1.0, 2.0, speed=speed, b=b, gap=IN_CONTACT, omega1=omega1)
    errs, _ = _errors_against_reference(disks, T_MID, params)
    p = observed_orders(errs)
    assert np.all(p > 0.85), f"errors {errs} for dt {ORDER_DTS}: observed orders {p}"
    assert errs[0] < 1e-2 * speed, errs


@pytest.mark.parametrize("speed", [1.0, 3.0])
@pytest.mark.parametrize("params,b,omega1", ORDER_CASES)
def test_contact_is_second_order(params, b, omega1, speed):
    """Leapfrog (kick-drift-kick) is second order: the error falls ~4x per halving of dt.

    Fails when velocity-dependent forces (damping, viscous transverse force) are evaluated
    with the half-step velocity v(t + dt/2) instead of an estimate of v(t + dt): that lag is
    a first-order error (the default protocol.damping_velocity = "predicted" removes it).
    """
    disks = two_disks(1.0, 2.0, speed=speed, b=b, gap=IN_CONTACT, omega1=omega1)
    errs, ref = _errors_against_reference(disks, T_MID, params)
    p = range_order(errs, ORDER_DTS)
    assert 1.7 < p < 2.4, (
        f"observed order {p:.3f} (pairwise {np.round(observed_orders(errs), 3)}, errors {errs} "
        f"at dt {ORDER_DTS}); expected ~2; reference events {[e[1] for e in ref.log]}")


def test_half_step_damping_velocity_is_first_order():
    """The literal two-part leapfrog (damping with v(t + dt/2)) converges at first order in a
    damped contact: the finding that made "predicted" the default."""
    disks = two_disks(1.0, 2.0, speed=1.0, b=0.0, gap=IN_CONTACT, omega1=0.0)
    params = dict(gamma_n=10.0, mu=0.5, gamma_s=100.0)
    errs, _ = _errors_against_reference(disks, T_MID, params, damping_velocity="half_step")
    p = range_order(errs, ORDER_DTS)
    assert 0.8 < p < 1.2, f"observed order {p:.3f}, errors {errs}"


@pytest.mark.parametrize("gamma_n", [30.0, 100.0])
def test_sticking_regime_converges(gamma_n):
    """Slow approach with strong damping: the pair stays together; compare late in the contact."""
    disks = two_disks(1.0, 1.0, speed=0.3, gap=IN_CONTACT)
    errs, ref = _errors_against_reference(disks, 1.0, dict(gamma_n=gamma_n, **FRICTION))
    assert abs(ref.vx[1] - ref.vx[0]) < 0.01 * 0.3  # restitution ~ 0: stuck
    p = observed_orders(errs)
    assert np.all(p > 0.85), f"errors {errs}: observed orders {p}"
    assert errs[0] < 1e-4


# ------------------------------------------------------------------------------------------
# oblique collision with friction and rotation: small (d = 1) onto large (d = 2)
# ------------------------------------------------------------------------------------------
OBLIQUE_CASES = [
    pytest.param(dict(gamma_n=100.0, mu=0.5, gamma_s=100.0), 0.0, id="paper-params"),
    pytest.param(dict(gamma_n=10.0, mu=0.5, gamma_s=100.0), 0.0, id="gn10"),
    pytest.param(dict(gamma_n=0.0, mu=0.5, gamma_s=100.0), 0.0, id="gn0"),
    pytest.param(dict(gamma_n=10.0, mu=0.1, gamma_s=100.0), 0.0, id="coulomb-mu0.1"),
    pytest.param(dict(gamma_n=10.0, mu=0.5, gamma_s=3.0), 0.0, id="viscous-gs3"),
    pytest.param(dict(gamma_n=10.0, mu=0.5, gamma_s=100.0), 3.0, id="gn10-spinning"),
]


@pytest.mark.parametrize("params,omega1", OBLIQUE_CASES)
def test_oblique_frictional_collision_matches_reference(params, omega1):
    speed, b = 2.0, 0.5  # impact parameter 0.5 d of the small disk
    disks = two_disks(1.0, 2.0, speed=speed, b=b, gap=HEAD_ON_GAP, omega1=omega1)
    t_end = 1.0
    ref = simulate(disks, t_end, **params)
    assert abs(ref.omega[0] - omega1) > 0.1, "friction must spin the disks"
    for dt in (1e-4, 5e-5):
        got = sim_arrays(run_sim(disks, t_end, dt=dt, **params))
        # first order as for head-on (the normal-force jump at onset, coefficient 0.5 per
        # gamma_n / m_red), plus the lag of the viscous transverse force (largest measured
        # coefficient 0.006 per gamma_s / m_red; allowed 0.05)
        m_red = reduced_mass(1.0, 2.0)
        tol = speed * dt * ((0.5 * params["gamma_n"] + 0.05 * params["gamma_s"]) / m_red
                            + contact_omega2(1.0, 2.0) * dt) + 1e-10
        for q, scale in (("vx", 1.0), ("vy", 1.0), ("omega", 2.0)):  # omega * radius ~ speed
            np.testing.assert_allclose(
                got[q], getattr(ref, q), rtol=0, atol=tol * scale,
                err_msg=f"{q} at dt={dt}: sim {got[q]} ref {getattr(ref, q)} tol {tol * scale:.2e}")
        np.testing.assert_allclose(got["x"], ref.x, rtol=0, atol=tol * t_end)
        np.testing.assert_allclose(got["y"], ref.y, rtol=0, atol=tol * t_end)


def test_oblique_collision_spins_in_the_sense_of_the_friction():
    """Disk 2 (upper right, moving -x) brushes the upper right of disk 1 (moving +x).

    The friction on disk 1 acts at its upper right and points back (-x, up): it spins disk 1
    counter-clockwise (omega > 0); disk 2 is dragged +x at its lower left: also counter-
    clockwise. (docs/model.md: tau_i and tau_j have the same sign.)
    """
    disks = two_disks(1.0, 2.0, speed=2.0, b=0.5, gap=HEAD_ON_GAP)
    got = sim_arrays(run_sim(disks, 1.0, dt=5e-5, gamma_n=10.0, **FRICTION))
    assert np.all(got["omega"] > 0.05), got["omega"]
    # angular momentum bookkeeping: the large disk spins less (I = d^4 / 8)
    assert got["omega"][0] > got["omega"][1]


# ------------------------------------------------------------------------------------------
# a disk sliding on the base: it must start rolling (docs/model.md, the sign of v_s)
# ------------------------------------------------------------------------------------------
def test_disk_sliding_on_base_spins_up_in_rolling_sense():
    dt, speed = 1e-4, 2.0
    length = 20.0
    probe = Engine(make_scene([Disk(10.0, 2.0)], dt=dt, gamma_n=100.0, base=True, gravity=True,
                              length=length))
    s = probe.state
    base_x = np.sort(s.x[s.n_mobile:])
    pitch = base_x[1] - base_x[0]
    k = int(np.searchsorted(base_x, 10.0))
    x0 = 0.5 * (base_x[k - 1] + base_x[k])  # in the dip between two base disks
    rc = 0.5 * (1.0 + 2.0 / 3.0)
    y0 = math.sqrt(rc**2 - (0.5 * pitch) ** 2) + 1e-9  # just touching both
    disk = Disk(x0, y0, vx=speed, diameter=1.0)
    eng = Engine(make_scene([disk], dt=dt, gamma_n=100.0, base=True, gravity=True,
                            length=length))
    times = np.round(np.arange(0.0, 0.5001, 0.05), 10)
    base = [Disk(float(bx), 0.0, diameter=2.0 / 3.0, fixed=True)
            for bx in base_x if abs(bx - x0) < 4.0]
    ref = simulate([disk] + base, 0.5, gravity=(0.0, -10.0), t_eval=times, gamma_n=100.0,
                   **FRICTION)
    vx, w, y = [speed], [0.0], [y0]
    for _ in times[1:]:
        eng.advance(int(round(0.05 / dt)))
        st = eng.state
        vx.append(st.vx[0])
        w.append(st.omega[0])
        y.append(st.y[0])
    vx, w = np.array(vx), np.array(w)
    slip = np.abs(vx + w * 0.5)  # surface speed at the bottom of the disk
    # moving to +x on the floor => rolling is clockwise => omega < 0
    assert np.all(w[1:] < -0.5), w
    assert slip[2] < 0.1 * slip[0], slip  # slip has decayed by t = 0.1
    assert np.all(slip[2:] < 0.1 * speed), slip
    # and the numbers are those of the reference (fixed base disks, gravity)
    S = ref.samples
    np.testing.assert_allclose(vx, S["vx"][:, 0], atol=2e-3)
    np.testing.assert_allclose(w, S["omega"][:, 0], atol=4e-3)
    np.testing.assert_allclose(y, S["y"][:, 0], atol=2e-4)


def test_sigma_and_contact_distance_consistent():
    """Grains interact exactly while r < (d_i + d_j) / 2 = 2**(1/6) sigma_ij (no force beyond)."""
    rc = 1.5  # sigma_ij = 2**(-1/6) * 1.5
    # just outside: nothing happens
    disks = [Disk(10.0, 5.0, 0.0, 0.0, 0.0, 1.0), Disk(10.0 + rc * (1 + 1e-9), 5.0, 0, 0, 0, 2.0)]
    got = sim_arrays(run_sim(disks, 0.01, dt=1e-4, gamma_n=100.0, **FRICTION))
    np.testing.assert_array_equal(got["vx"], 0.0)
    # just inside, at rest: a (tiny) push apart
    disks[1] = Disk(10.0 + rc * (1 - 1e-6), 5.0, 0, 0, 0, 2.0)
    got = sim_arrays(run_sim(disks, 0.01, dt=1e-4, gamma_n=0.0, **FRICTION))
    assert got["vx"][0] < 0.0 < got["vx"][1]
