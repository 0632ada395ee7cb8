"""High-precision reference for docs/model.md's contact law: a few free disks in the plane.

Independent of `sim` (numpy, scipy and math only).  The state of each disk is
(x, y, vx, vy, omega); omega is counter-clockwise positive.  docs/model.md, "Contact forces" (on grain i
from grain j), while r_ij < (d_i + d_j) / 2:

* repulsion      f_r = 48 / r * ((s_ij / r)**12 - 0.5 * (s_ij / r)**6)          along rhat
* normal damping f_n = -gamma_n * (v_ij . rhat)                                  along rhat
* transverse     F   = -sgn(v_s) * min(mu * |f_r + f_n|, gamma_s * |v_s|)         along shat
  with shat = (-rhat_y, rhat_x), v_s = v_ij . shat - (a_i w_i + a_j w_j),
  a_i = r s_i / (s_i + s_j); grain j gets the opposite force; tau_i = -a_i F, tau_j = -a_j F.
* m = d**2, I = m d**2 / 8, s_i = d_i * 2**(-1/6), s_ij = (s_i + s_j) / 2.

How the piecewise-smooth law is integrated exactly
--------------------------------------------------
The right-hand side switches (jumps or kinks) where a contact begins or ends, where the `min()`
changes branch, and where `f_r + f_n` or `v_s` changes sign in the Coulomb branch.  Instead of
letting the integrator step across these switches, every contact carries a frozen *mode*:

* ``VISCOUS``  (F = -gamma_s v_s, valid while gamma_s |v_s| <= mu |f_r + f_n|),
* ``COULOMB``  (F = -sv * mu * sf * (f_r + f_n), frozen signs sv = sgn(v_s), sf = sgn(f_r + f_n)),
* ``NONE``     (no transverse force: rotation off, mu = 0 or gamma_s = 0),

and the contact force is applied (as its analytic continuation) until a terminal event says the
mode is no longer valid: the contact ends (r = r_c, growing), the branch switches, or a frozen
sign becomes wrong.  Integration then restarts in the new mode.  Within each segment the
right-hand side is therefore analytic and DOP853 (scipy.integrate.solve_ivp) reaches its
tolerance; event times are found by root finding on the dense output.

Between contacts the motion is integrated analytically (uniform gravity keeps the relative
motion of two free disks linear; a free disk against a fixed one is a quartic in t), and the
next contact onset is found as the first root of |r_ij(t)| = r_c.

`sgn(0) = 0`: a contact starting with v_s = 0 and no tangential drive stays in the viscous mode
with F = 0 (the same value the formula gives).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

__all__ = [
    "SIXTH_ROOT_2",
    "Disk",
    "Result",
    "simulate",
    "two_disks",
    "mass",
    "inertia",
    "pair_force",
    "lj_pair_energy",
    "lj_energy",
    "kinetic_energy",
    "momentum",
    "angular_momentum",
    "ModeSwitchLoop",
]

SIXTH_ROOT_2 = 2.0 ** (1.0 / 6.0)

NONE, VISCOUS, COULOMB = 0, 1, 2


class ModeSwitchLoop(RuntimeError):
    """Raised when the event machinery stops making progress (chattering between modes)."""


def _sgn(v: float) -> int:
    v = float(v)
    return int(v > 0) - int(v < 0)


def mass(d):
    """m = d**2 (2D, unit density scaled so that d = 1 has m = 1)."""
    return np.asarray(d, dtype=float) ** 2


def inertia(d):
    """Disk moment of inertia I = m d**2 / 8."""
    d = np.asarray(d, dtype=float)
    return d**4 / 8.0


@dataclass
class Disk:
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    omega: float = 0.0
    diameter: float = 1.0
    fixed: bool = False


@dataclass
class Result:
    """State at `t` (arrays of shape (N,)), optional samples at `t_eval`, and an event log."""

    t: float
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    omega: np.ndarray
    diameter: np.ndarray
    samples: dict = field(default_factory=dict)  # 't' (K,), 'x', 'y', 'vx', 'vy', 'omega' (K, N)
    log: list = field(default_factory=list)  # (t, kind, i, j)
    n_rhs: int = 0

    def contacts_started(self):
        return [e for e in self.log if e[1] == "onset"]


# --------------------------------------------------------------------------------------------
# pair law (plain scalars; used by the right-hand side and the event functions)
# --------------------------------------------------------------------------------------------
def _pair_terms(i, j, X, Y, VX, VY, W, sig, gamma_n):
    dx = X[i] - X[j]
    dy = Y[i] - Y[j]
    r = math.sqrt(dx * dx + dy * dy)
    rhx = dx / r
    rhy = dy / r
    si, sj = sig[i], sig[j]
    sij = 0.5 * (si + sj)
    u6 = (sij / r) ** 6
    f_r = 48.0 / r * (u6 * u6 - 0.5 * u6)
    dvx = VX[i] - VX[j]
    dvy = VY[i] - VY[j]
    vn = dvx * rhx + dvy * rhy
    f_n = -gamma_n * vn
    ai = r * si / (si + sj)
    aj = r * sj / (si + sj)
    vs = -dvx * rhy + dvy * rhx - (ai * W[i] + aj * W[j])
    return r, rhx, rhy, f_r + f_n, vs, ai, aj


def pair_force(xi, yi, vxi, vyi, wi, di, xj, yj, vxj, vyj, wj, dj, *, mu=0.5, gamma_n=100.0,
               gamma_s=100.0, rotation=True):
    """Force (fx, fy) on i from j and the torques (tau_i, tau_j), straight from docs/model.md.

    Returns zeros when the disks do not touch (r >= (d_i + d_j) / 2).  This is the plain
    formula with `min()` and `sgn()`; the integrator uses the same law with frozen modes.
    """
    dx, dy = xi - xj, yi - yj
    r = math.hypot(dx, dy)
    if r >= 0.5 * (di + dj):
        return 0.0, 0.0, 0.0, 0.0
    si, sj = di / SIXTH_ROOT_2, dj / SIXTH_ROOT_2
    rhx, rhy = dx / r, dy / r
    sij = 0.5 * (si + sj)
    u6 = (sij / r) ** 6
    f_r = 48.0 / r * (u6 * u6 - 0.5 * u6)
    dvx, dvy = vxi - vxj, vyi - vyj
    fN = f_r - gamma_n * (dvx * rhx + dvy * rhy)
    ai, aj = r * si / (si + sj), r * sj / (si + sj)
    if rotation:
        vs = -dvx * rhy + dvy * rhx - (ai * wi + aj * wj)
        F = -_sgn(vs) * min(mu * abs(fN), gamma_s * abs(vs))
    else:
        F = 0.0
    fx = fN * rhx - F * rhy
    fy = fN * rhy + F * rhx
    return fx, fy, -ai * F, -aj * F


def lj_pair_energy(r, d_i, d_j):
    """Potential whose -d/dr is f_r: 4[(s/r)^12 - (s/r)^6] + 1 for r < r_c, else 0.

    The force is unshifted (it vanishes at r_c); the matching potential is shifted by +eps so
    that it is continuous at r_c (the WCA form).  Energy conservation holds for this U.
    """
    r = np.asarray(r, dtype=float)
    s = 0.5 * (np.asarray(d_i, float) + np.asarray(d_j, float)) / SIXTH_ROOT_2
    rc = s * SIXTH_ROOT_2
    u6 = (s / r) ** 6
    return np.where(r < rc, 4.0 * (u6 * u6 - u6) + 1.0, 0.0)


def lj_energy(x, y, d, period_x=None, fixed=None):
    """Total pair potential, O(N^2); `period_x`: minimum image in x; fixed-fixed pairs skipped."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    d = np.asarray(d, float)
    n = x.size
    fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    iu, ju = np.triu_indices(n, 1)
    keep = ~(fixed[iu] & fixed[ju])
    iu, ju = iu[keep], ju[keep]
    dx = x[iu] - x[ju]
    if period_x is not None:
        dx -= period_x * np.round(dx / period_x)
    dy = y[iu] - y[ju]
    r = np.hypot(dx, dy)
    return float(np.sum(lj_pair_energy(r, d[iu], d[ju])))


def kinetic_energy(vx, vy, omega, d):
    m = mass(d)
    e = 0.5 * np.sum(m * (np.asarray(vx) ** 2 + np.asarray(vy) ** 2))
    if omega is not None:
        e += 0.5 * np.sum(inertia(d) * np.asarray(omega) ** 2)
    return float(e)


def momentum(vx, vy, d):
    m = mass(d)
    return float(np.sum(m * vx)), float(np.sum(m * vy))


def angular_momentum(x, y, vx, vy, omega, d, origin=(0.0, 0.0)):
    """Orbital (about `origin`) plus spin angular momentum, counter-clockwise positive."""
    m = mass(d)
    X = np.asarray(x) - origin[0]
    Y = np.asarray(y) - origin[1]
    L = np.sum(m * (X * np.asarray(vy) - Y * np.asarray(vx)))
    if omega is not None:
        L += np.sum(inertia(d) * np.asarray(omega))
    return float(L)


# --------------------------------------------------------------------------------------------
# integrator
# --------------------------------------------------------------------------------------------
class _System:
    def __init__(self, d, fixed, mu, gamma_n, gamma_s, rotation, gravity):
        self.n = d.size
        self.d = d
        self.sig = d / SIXTH_ROOT_2
        self.m = mass(d)
        self.I = inertia(d)
        self.fixed = fixed
        self.mobile = (~fixed).astype(float)
        self.mu = float(mu)
        self.gamma_n = float(gamma_n)
        self.gamma_s = float(gamma_s)
        self.rotation = bool(rotation)
        self.frictional = self.rotation and self.mu > 0 and self.gamma_s > 0
        self.g = np.asarray(gravity, dtype=float)
        self.pairs = [(i, j) for i in range(self.n) for j in range(i + 1, self.n)
                      if not (fixed[i] and fixed[j])]
        self.rc = {(i, j): 0.5 * (d[i] + d[j]) for (i, j) in self.pairs}
        self.nrhs = 0

    # state vector layout: [x(N), y(N), vx(N), vy(N), w(N)]
    def split(self, s):
        n = self.n
        return s[0:n], s[n:2 * n], s[2 * n:3 * n], s[3 * n:4 * n], s[4 * n:5 * n]

    def terms(self, pair, s):
        X, Y, VX, VY, W = self.split(s)
        return _pair_terms(pair[0], pair[1], X, Y, VX, VY, W, self.sig, self.gamma_n)

    def transverse(self, mode, fN, vs):
        kind, sv, sf = mode
        if kind == VISCOUS:
            return -self.gamma_s * vs
        if kind == COULOMB:
            return -sv * self.mu * sf * fN
        return 0.0

    def rhs_factory(self, contacts):
        n = self.n
        items = list(contacts.items())
        mob = self.mobile
        gx, gy = self.g
        m, I = self.m, self.I
        rot = self.rotation

        def rhs(t, s):
            self.nrhs += 1
            X, Y, VX, VY, W = self.split(s)
            fx = np.zeros(n)
            fy = np.zeros(n)
            tq = np.zeros(n)
            for (i, j), mode in items:
                r, rhx, rhy, fN, vs, ai, aj = _pair_terms(i, j, X, Y, VX, VY, W, self.sig,
                                                           self.gamma_n)
                F = self.transverse(mode, fN, vs)
                px = fN * rhx - F * rhy
                py = fN * rhy + F * rhx
                fx[i] += px
                fy[i] += py
                fx[j] -= px
                fy[j] -= py
                tq[i] -= ai * F
                tq[j] -= aj * F
            out = np.empty(5 * n)
            out[0:n] = VX * mob
            out[n:2 * n] = VY * mob
            out[2 * n:3 * n] = (fx / m + gx) * mob
            out[3 * n:4 * n] = (fy / m + gy) * mob
            out[4 * n:5 * n] = (tq / I) * mob if rot else 0.0
            return out

        return rhs

    def onset_mode(self, pair, s):
        if not self.frictional:
            return (NONE, 0, 0)
        r, rhx, rhy, fN, vs, ai, aj = self.terms(pair, s)
        # just after onset (approaching) f_r + f_n > 0; at the onset itself it may round to +-0
        if self.gamma_s * abs(vs) <= self.mu * max(fN, 0.0):
            return (VISCOUS, 0, 0)
        return (COULOMB, _sgn(vs) or 1, 1)

    def mode_from_state(self, pair, s):
        if not self.frictional:
            return (NONE, 0, 0)
        r, rhx, rhy, fN, vs, ai, aj = self.terms(pair, s)
        if self.gamma_s * abs(vs) <= self.mu * abs(fN):
            return (VISCOUS, 0, 0)
        return (COULOMB, _sgn(vs) or 1, _sgn(fN) or 1)

    def events_factory(self, contacts):
        """Terminal events; each carries .info = (kind, pair)."""
        evs = []

        def mk(fun, direction, info):
            fun.terminal = True
            fun.direction = direction
            fun.info = info
            evs.append(fun)

        for pair in self.pairs:
            rc = self.rc[pair]
            if pair in contacts:
                mode = contacts[pair]
                mk(lambda t, s, p=pair, rc=rc: self.terms(p, s)[0] - rc, +1.0, ("separate", pair))
                kind, sv, sf = mode
                if kind == VISCOUS:
                    def h(t, s, p=pair):
                        _, _, _, fN, vs, _, _ = self.terms(p, s)
                        return self.mu * abs(fN) - self.gamma_s * abs(vs)
                    mk(h, -1.0, ("to_coulomb", pair))
                elif kind == COULOMB:
                    def h2(t, s, p=pair, sv=sv, sf=sf):
                        _, _, _, fN, vs, _, _ = self.terms(p, s)
                        return self.gamma_s * sv * vs - self.mu * sf * fN
                    mk(h2, -1.0, ("to_viscous", pair))

                    def hf(t, s, p=pair, sf=sf):
                        return sf * self.terms(p, s)[3]
                    mk(hf, -1.0, ("flip_f", pair))

                    def hv(t, s, p=pair, sv=sv):
                        return sv * self.terms(p, s)[4]
                    mk(hv, -1.0, ("flip_v", pair))
            else:
                mk(lambda t, s, p=pair, rc=rc: self.terms(p, s)[0] - rc, -1.0, ("onset", pair))
        return evs

    def due_event(self, contacts, t, s, probe=1e-9):
        """An event whose function is already past zero at (t, s) and still moving that way."""
        events = self.events_factory(contacts)
        f0 = self.rhs_factory(contacts)(t, s)
        s1 = s + probe * f0
        for ev in events:
            g0, g1 = ev(t, s), ev(t + probe, s1)
            if ev.direction < 0 and g0 <= 0.0 and g1 < g0:
                return ev.info
            if ev.direction > 0 and g0 >= 0.0 and g1 > g0:
                return ev.info
        return None

    # ---- free flight -------------------------------------------------------------------
    def flight(self, s, tau):
        X, Y, VX, VY, W = (a.copy() for a in self.split(s))
        mob = ~self.fixed
        gx, gy = self.g
        X[mob] += VX[mob] * tau + 0.5 * gx * tau * tau
        Y[mob] += VY[mob] * tau + 0.5 * gy * tau * tau
        VX[mob] += gx * tau
        VY[mob] += gy * tau
        return np.concatenate([X, Y, VX, VY, W])

    def next_onset(self, s, horizon):
        """Earliest t in (0, horizon] at which a non-contacting pair starts touching."""
        X, Y, VX, VY, W = self.split(s)
        best = (math.inf, None)
        for (i, j) in self.pairs:
            rc = self.rc[(i, j)]
            D = np.array([X[i] - X[j], Y[i] - Y[j]])
            V = np.array([VX[i] - VX[j], VY[i] - VY[j]])
            if self.fixed[i] == self.fixed[j]:
                A = np.zeros(2)
            else:
                A = self.g.copy() if not self.fixed[i] else -self.g
            t = _first_entry(D, V, A, rc, horizon)
            if t < best[0]:
                best = (t, (i, j))
        return best


def _first_entry(D, V, A, rc, horizon):
    """First t > 0 (<= horizon) with |D + V t + A t^2/2| = rc entered from outside; inf if none."""
    f0 = D @ D - rc * rc
    if np.all(A == 0.0):
        a = V @ V
        b = 2.0 * (D @ V)
        c = f0
        if a == 0.0 or b >= 0.0:
            return math.inf
        disc = b * b - 4.0 * a * c
        if disc < 0.0:
            return math.inf
        q = 0.5 * (-b + math.sqrt(disc))  # > 0, stable
        t = c / q
        if t < 0.0:
            return 0.0 if c < 0.0 else math.inf  # overlapping and approaching: contact now
        return t if t <= horizon else math.inf

    def f(t):
        P = D + V * t + 0.5 * A * t * t
        return P @ P - rc * rc

    def df(t):
        P = D + V * t + 0.5 * A * t * t
        return 2.0 * P @ (V + A * t)

    coeffs = [0.25 * (A @ A), V @ A, V @ V + D @ A, 2.0 * (D @ V), f0]
    roots = np.roots(coeffs)
    cands = []
    scale = max(horizon, 1.0)
    for z in roots:
        if abs(z.imag) > 1e-6 * max(1.0, abs(z.real)):
            continue
        t = float(z.real)
        for _ in range(8):  # Newton polish on the exact function
            dd = df(t)
            if dd == 0.0:
                break
            t -= f(t) / dd
        if t > 1e-13 * scale and t <= horizon and df(t) < 0.0:
            cands.append(t)
    return min(cands) if cands else math.inf


def _transition(sysm, contacts, info, s):
    kind, pair = info
    if kind == "separate":
        del contacts[pair]
    elif kind == "onset":
        contacts[pair] = sysm.onset_mode(pair, s)
    elif kind == "to_coulomb":
        r, rhx, rhy, fN, vs, ai, aj = sysm.terms(pair, s)
        contacts[pair] = (COULOMB, _sgn(vs) or 1, _sgn(fN) or 1)
    elif kind == "to_viscous":
        contacts[pair] = (VISCOUS, 0, 0)
    elif kind == "flip_f":
        k0, sv, sf = contacts[pair]
        contacts[pair] = (COULOMB, sv, -sf)
    elif kind == "flip_v":
        k0, sv, sf = contacts[pair]
        contacts[pair] = (COULOMB, -sv, sf)
    else:  # pragma: no cover
        raise ValueError(kind)


def simulate(disks, t_end, *, mu=0.5, gamma_n=100.0, gamma_s=100.0, rotation=True,
             gravity=(0.0, 0.0), t_eval=None, rtol=1e-11, atol=1e-13, max_step=5e-3,
             t0=0.0, max_events=100000):
    """Integrate the disks from t0 to t_end and return a `Result`.

    disks : sequence of `Disk` (or dicts with the same keys).
    t_eval : optional sorted times in [t0, t_end] at which to record the state.
    max_step : cap on the DOP853 step while any contact is active (the contact time of a
        unit disk is ~0.1-0.3, so the default resolves it by >= 20 steps even if the error
        estimate would allow more).
    """
    disks = [d if isinstance(d, Disk) else Disk(**d) for d in disks]
    n = len(disks)
    dia = np.array([d.diameter for d in disks], float)
    fixed = np.array([d.fixed for d in disks], bool)
    sysm = _System(dia, fixed, mu, gamma_n, gamma_s, rotation, gravity)
    s = np.concatenate([
        [d.x for d in disks], [d.y for d in disks],
        [0.0 if d.fixed else d.vx for d in disks], [0.0 if d.fixed else d.vy for d in disks],
        [0.0 if (d.fixed or not rotation) else d.omega for d in disks],
    ]).astype(float)
    if not rotation:
        s[4 * n:] = [d.omega if not d.fixed else 0.0 for d in disks]  # stays constant
    log = []
    t = float(t0)
    t_eval = np.array([] if t_eval is None else t_eval, float)
    samples_t, samples_s = [], []
    k_eval = 0

    def record_until(t_hi, evaluator, inclusive=True):
        nonlocal k_eval
        while k_eval < t_eval.size and (t_eval[k_eval] < t_hi or
                                        (inclusive and t_eval[k_eval] == t_hi)):
            samples_t.append(t_eval[k_eval])
            samples_s.append(evaluator(t_eval[k_eval]))
            k_eval += 1

    # contacts present at the start
    contacts = {}
    X, Y = s[:n], s[n:2 * n]
    for p in sysm.pairs:
        if math.hypot(X[p[0]] - X[p[1]], Y[p[0]] - Y[p[1]]) < sysm.rc[p]:
            contacts[p] = sysm.mode_from_state(p, s)
            log.append((t, "initial", *p))

    stalls = 0
    n_events = 0
    while t < t_end:
        if not contacts:
            tau, pair = sysm.next_onset(s, t_end - t)
            t_next = t_end if pair is None else t + tau
            s0, ta = s, t
            record_until(t_next, lambda te: sysm.flight(s0, te - ta))
            s = sysm.flight(s, t_next - t)
            t = t_next
            if pair is not None and t < t_end:
                contacts[pair] = sysm.onset_mode(pair, s)
                log.append((t, "onset", *pair))
            continue

        # Events already due at t (two switches that coincide, e.g. f_r + f_n = 0 and r = r_c
        # when gamma_n = 0): solve_ivp reports only the first; the others sit on their far side
        # and would never fire.  Apply every event function that is past zero and still moving
        # the crossing way.
        for _ in range(4 * len(sysm.pairs) + 8):
            due = sysm.due_event(contacts, t, s)
            if due is None:
                break
            log.append((t, due[0] + "*", *due[1]))
            _transition(sysm, contacts, due, s)
        if not contacts:
            continue

        rhs = sysm.rhs_factory(contacts)
        events = sysm.events_factory(contacts)
        want_dense = k_eval < t_eval.size
        sol = solve_ivp(rhs, (t, t_end), s, method="DOP853", rtol=rtol, atol=atol,
                        max_step=max_step, events=events, dense_output=want_dense)
        if sol.status < 0:
            raise RuntimeError(f"solve_ivp failed at t={t}: {sol.message}")
        if sol.status == 0:  # reached t_end
            if want_dense:
                record_until(t_end, lambda te: sol.sol(te))
            s = sol.y[:, -1].copy()
            t = t_end
            break
        # a terminal event: find which (the earliest)
        t_ev, k_ev = math.inf, None
        for k, te in enumerate(sol.t_events):
            if te.size and te[-1] < t_ev:
                t_ev, k_ev = te[-1], k
        if want_dense:
            record_until(t_ev, lambda te: sol.sol(te))
        s_new = sol.y_events[k_ev][-1].copy()
        info = events[k_ev].info
        stalls = stalls + 1 if t_ev - t <= 1e-14 * max(1.0, abs(t)) else 0
        n_events += 1
        if stalls > 50 or n_events > max_events:
            raise ModeSwitchLoop(f"no progress at t={t_ev} (last event {info})")
        t, s = t_ev, s_new
        log.append((t, info[0], *info[1]))
        _transition(sysm, contacts, info, s)

    X, Y, VX, VY, W = sysm.split(s)
    samples = {}
    if samples_t:
        S = np.array(samples_s)
        samples = {"t": np.array(samples_t), "x": S[:, :n], "y": S[:, n:2 * n],
                   "vx": S[:, 2 * n:3 * n], "vy": S[:, 3 * n:4 * n], "omega": S[:, 4 * n:]}
    return Result(t=t, x=X.copy(), y=Y.copy(), vx=VX.copy(), vy=VY.copy(), omega=W.copy(),
                  diameter=dia, samples=samples, log=log, n_rhs=sysm.nrhs)


def two_disks(d1, d2, *, speed, b=0.0, gap=0.05, omega1=0.0, omega2=0.0, x1=10.0, y1=5.0):
    """Two disks approaching along x: disk 1 at (x1, y1) with +speed/2, disk 2 ahead with -speed/2.

    `b` is the impact parameter (disk 2 is offset by +b in y); the centres start `gap` beyond
    contact along x (the surface gap for b = 0; negative: already overlapping, in contact at
    t = 0).  Returns a list of two `Disk`.
    """
    rc = 0.5 * (d1 + d2)
    if abs(b) >= rc:
        raise ValueError("impact parameter must be below the contact distance")
    dx = math.sqrt(rc * rc - b * b) + gap
    return [Disk(x1, y1, 0.5 * speed, 0.0, omega1, d1),
            Disk(x1 + dx, y1 + b, -0.5 * speed, 0.0, omega2, d2)]
