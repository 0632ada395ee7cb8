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
          use_base, max_step_fraction, has_fixed, disp_range, diag, predict, vdy, band_range,
          inv_band_h):
    """x += dt v with the top wall and the checks; returns a status bit (OK when all is well).

    Also stores in disp_range the half range (x, y) of the displacements since the last
    neighbour build that decides the next rebuild (`rebuild_range`); band_range is its work
    array.
    """
    reset_bands(band_range)
    status, bad = drift_block(x, y, vx, vy, image_x, x_ref, y_ref, radius, 0, n_mobile, period,
                              dt, top, use_top, use_base, max_step_fraction, predict, vdy,
                              band_range, inv_band_h)
    if status != OK:
        diag[1] = bad
    rebuild_range(band_range, has_fixed, disp_range)
    return status


@helper
def reset_bands(band_range):
    for b in range(band_range.shape[0]):
        band_range[b, 0] = np.inf
        band_range[b, 1] = -np.inf
        band_range[b, 2] = np.inf
        band_range[b, 3] = -np.inf


@helper
def rebuild_range(band_range, has_fixed, disp_range):
    """The half range (x, y) of the displacements that must stay below skin / 2.

    The grains are grouped in bands by their height at the build, each band at least
    rc_max + 2 skin high (the engine sizes them). For two grains in the same or adjacent
    non-empty bands, |d_i - d_j| <= 2 |(hx, hy)| of the union of the two bands (its
    midpoint lies within the half range of both); two grains k non-empty bands apart were
    at least (k - 1) band heights apart at the build and have moved by less than k skins
    relative to each other, so they cannot have come into contact unlisted. The worst union
    of neighbouring bands therefore decides. In a sheared flow that is the shear across two
    bands, not across the whole depth: rebuilds are rarer. One band is the classic global
    criterion. Fixed base disks (displacement 0) belong to band 0.
    """
    best = -1.0
    prev = -1
    for b in range(band_range.shape[0]):
        lo_x, hi_x = band_range[b, 0], band_range[b, 1]
        lo_y, hi_y = band_range[b, 2], band_range[b, 3]
        if b == 0 and has_fixed:
            lo_x, hi_x = min(lo_x, 0.0), max(hi_x, 0.0)
            lo_y, hi_y = min(lo_y, 0.0), max(hi_y, 0.0)
        if lo_x > hi_x:  # no grain in this band
            continue
        if prev >= 0:
            p_lo_x, p_hi_x = band_range[prev, 0], band_range[prev, 1]
            p_lo_y, p_hi_y = band_range[prev, 2], band_range[prev, 3]
            if prev == 0 and has_fixed:
                p_lo_x, p_hi_x = min(p_lo_x, 0.0), max(p_hi_x, 0.0)
                p_lo_y, p_hi_y = min(p_lo_y, 0.0), max(p_hi_y, 0.0)
            lo_x, hi_x = min(lo_x, p_lo_x), max(hi_x, p_hi_x)
            lo_y, hi_y = min(lo_y, p_lo_y), max(hi_y, p_hi_y)
        hx = 0.5 * (hi_x - lo_x)
        hy = 0.5 * (hi_y - lo_y)
        if hx * hx + hy * hy > best:
            best = hx * hx + hy * hy
            disp_range[0] = hx
            disp_range[1] = hy
        prev = b
    if best < 0.0:  # no grain at all
        disp_range[0] = 0.0
        disp_range[1] = 0.0


@helper
def drift_block(x, y, vx, vy, image_x, x_ref, y_ref, radius, g0, g1, period, dt, top, use_top,
                use_base, max_step_fraction, predict, vdy, band_range, inv_band_h):
    """The drift of grains g0 <= i < g1: returns (status, first bad grain or -1), and widens
    band_range[band] (lowest and highest x and y displacement since the last build) with
    each grain's, its band being its height at the build times inv_band_h."""
    status = OK
    bad = -1
    top_band = band_range.shape[0] - 1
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
        band = min(max(int(y_ref[i] * inv_band_h), 0), top_band)
        band_range[band, 0] = min(band_range[band, 0], dx)
        band_range[band, 1] = max(band_range[band, 1], dx)
        band_range[band, 2] = min(band_range[band, 2], dy)
        band_range[band, 3] = max(band_range[band, 3], dy)
    return status, bad
