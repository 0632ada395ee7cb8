"""Leapfrog (kick-drift-kick) pieces with the boundaries, as passes over the mobile grains.

Only the mobile grains (indices < n_mobile) are integrated; base disks never move. Between
two force evaluations a grain needs the closing half kick of step k, its contribution to
the layer profiles (full-step velocity), the opening half kick of step k+1, then the drift.
The kicks, the profile sums and the damping velocities (below) are fused into one pass
(`kick_*`); the drift is a second
pass, kept separate because its rare branches (wall, checks) slow a fused loop down by an
order of magnitude (measured: 55 ns against 4 ns a grain). The drift does not wrap x into
the periodic box: the pair list stores each pair's periodic shift, so x stays continuous
until the next neighbour build wraps it (x + image_x * period is the unwrapped position
at all times).

Damping velocity. The damping forces of step k+1 are evaluated at x(t+dt) but the leapfrog
only knows v(t+dt/2) there. Using it as is (``protocol.damping_velocity = "half_step"``,
the default: the two-part leapfrog as Rapaport's book codes it) lags by dt/2, which makes
an isolated damped contact first order in dt but keeps the damping stable up to
gamma dt / m < 2. ``"predicted"`` damps with v(t+dt/2) + dt/2 a(t): second order in an
isolated contact, stable only up to gamma dt / m < 1, which the dense flow at dt = 1e-3
comes close to (README, "The model").
"""

import math

import numpy as np

from sim.kernels._jit import helper
from sim.kernels.status import BELOW_BASE, NONFINITE, OK, TOO_FAST

# Columns of the (n_layers, 5) profile accumulator: sums of vx and omega, grain count,
# large-grain count, grain area, over the accumulated steps.
LAYER_VX, LAYER_OMEGA, LAYER_COUNT, LAYER_LARGE, LAYER_AREA = 0, 1, 2, 3, 4
N_LAYER_SUMS = 5


@helper
def kick_frictionless(vx, vy, fx, fy, inv_mass, g0, g1, gx, gy, half_dt, finish, start_next,
                      accumulate, y, grain_area, is_large, inv_layer_width, n_layers,
                      layer_sums, predict, vdx, vdy):
    """finish: closing half kick; accumulate: add full-step values to the layer sums;
    start_next: opening half kick of the next step (same f, so the same increment), the
    velocity the next force evaluation damps with, vd (with ``predict`` the estimate
    v(t + dt) = v(t + dt/2) + dt/2 a(t); without, vd is v itself: the caller passes the
    velocity arrays as vd), and f zeroed for that evaluation (the base disks' entries are
    zeroed by the caller). Grains g0 <= i < g1 (all mobile grains, or one thread's block)."""
    for i in range(g0, g1):
        ax = half_dt * (fx[i] * inv_mass[i] + gx)
        ay = half_dt * (fy[i] * inv_mass[i] + gy)
        if finish:
            vx[i] += ax
            vy[i] += ay
        if accumulate and y[i] >= 0.0:
            layer = int(y[i] * inv_layer_width)  # y >= 0: truncation is floor
            if layer < n_layers:  # one row of 5 sums a layer: one cache line to update
                layer_sums[layer, LAYER_VX] += vx[i]
                layer_sums[layer, LAYER_COUNT] += 1.0
                layer_sums[layer, LAYER_LARGE] += is_large[i]
                layer_sums[layer, LAYER_AREA] += grain_area[i]
        if start_next:
            vx[i] += ax
            vy[i] += ay
            if predict:  # otherwise vdx, vdy ARE vx, vy (the engine passes the same arrays)
                vdx[i] = vx[i] + ax
                vdy[i] = vy[i] + ay
            fx[i] = 0.0  # f is spent: zero it for the next evaluation (saves a pass)
            fy[i] = 0.0


@helper
def kick_frictional(vx, vy, omega, fx, fy, torque, inv_mass, inv_inertia, g0, g1, gx, gy,
                    half_dt, finish, start_next, accumulate, y, grain_area, is_large, inv_layer_width,
                    n_layers, layer_sums, predict, vdx, vdy, wd):
    """As `kick_frictionless`, with the spin kicked alongside the velocity."""
    for i in range(g0, g1):
        ax = half_dt * (fx[i] * inv_mass[i] + gx)
        ay = half_dt * (fy[i] * inv_mass[i] + gy)
        aw = half_dt * torque[i] * inv_inertia[i]
        if finish:
            vx[i] += ax
            vy[i] += ay
            omega[i] += aw
        if accumulate and y[i] >= 0.0:
            layer = int(y[i] * inv_layer_width)  # y >= 0: truncation is floor
            if layer < n_layers:
                layer_sums[layer, LAYER_VX] += vx[i]
                layer_sums[layer, LAYER_OMEGA] += omega[i]
                layer_sums[layer, LAYER_COUNT] += 1.0
                layer_sums[layer, LAYER_LARGE] += is_large[i]
                layer_sums[layer, LAYER_AREA] += grain_area[i]
        if start_next:
            vx[i] += ax
            vy[i] += ay
            omega[i] += aw
            if predict:  # otherwise vdx, vdy, wd ARE vx, vy, omega
                vdx[i] = vx[i] + ax
                vdy[i] = vy[i] + ay
                wd[i] = omega[i] + aw
            fx[i] = 0.0
            fy[i] = 0.0
            torque[i] = 0.0


@helper
def drift(x, y, vx, vy, image_x, x_ref, y_ref, radius, n_mobile, period, dt, top, use_top,
          use_base, max_step_fraction, has_fixed, disp_range, diag, predict, vdy):
    """x += dt v with the top wall and the checks; returns a status bit (OK when all is well).

    Also stores in disp_range the half range (x, y) of the displacements since the last
    neighbour build, fixed base disks (displacement 0) included when has_fixed.
    """
    status, bad, lo_x, hi_x, lo_y, hi_y = drift_block(
        x, y, vx, vy, image_x, x_ref, y_ref, radius, 0, n_mobile, period, dt, top, use_top,
        use_base, max_step_fraction, predict, vdy)
    if status != OK:
        diag[1] = bad
    store_range(disp_range, has_fixed, lo_x, hi_x, lo_y, hi_y)
    return status


@helper
def store_range(disp_range, has_fixed, lo_x, hi_x, lo_y, hi_y):
    """disp_range = half range of the displacements (fixed disks count as 0 when present)."""
    if has_fixed:
        lo_x, hi_x = min(lo_x, 0.0), max(hi_x, 0.0)
        lo_y, hi_y = min(lo_y, 0.0), max(hi_y, 0.0)
    disp_range[0] = 0.5 * (hi_x - lo_x)
    disp_range[1] = 0.5 * (hi_y - lo_y)


@helper
def drift_block(x, y, vx, vy, image_x, x_ref, y_ref, radius, g0, g1, period, dt, top, use_top,
                use_base, max_step_fraction, predict, vdy):
    """The drift of grains g0 <= i < g1: returns (status, first bad grain or -1, and the
    lowest and highest x and y displacement since the last build)."""
    status = OK
    bad = -1
    lo_x = np.inf
    hi_x = -np.inf
    lo_y = np.inf
    hi_y = -np.inf
    for i in range(g0, g1):
        sx = dt * vx[i]
        sy = dt * vy[i]
        xi = x[i] + sx
        yi = y[i] + sy
        if not (math.isfinite(xi) and math.isfinite(yi)):
            if status == OK:
                status = NONFINITE
                bad = i
            continue
        lim = max_step_fraction * radius[i]
        if sx * sx + sy * sy > lim * lim and status == OK:
            status = TOO_FAST
            bad = i
        if use_top:
            ceiling = top - radius[i]
            if yi > ceiling:
                yi = 2.0 * ceiling - yi
                if vy[i] > 0.0:
                    vy[i] = -vy[i]
                    if predict:  # the damping velocity bounces too (else it IS vy)
                        vdy[i] = -vdy[i]
        if use_base and yi < 0.0 and status == OK:
            status = BELOW_BASE
            bad = i
        x[i] = xi
        y[i] = yi
        dx = xi + image_x[i] * period - x_ref[i]
        dy = yi - y_ref[i]
        lo_x = min(lo_x, dx)
        hi_x = max(hi_x, dx)
        lo_y = min(lo_y, dy)
        hi_y = max(hi_y, dy)
    return status, bad, lo_x, hi_x, lo_y, hi_y
