"""The compiled run loop: n leapfrog steps per call, Python woken only at output steps.

Two variants built from the same inline pieces, chosen once at setup by `sim.engine`:
``advance_frictional`` (spin, torques, transverse force) and ``advance_frictionless`` (none
of those arrays or arithmetic).

One step (kick-drift-kick, the two-part leapfrog of Rapaport's book):
  1. v += dt/2 (f/m + g), omega += dt/2 tau/I        (f, tau from the previous step)
  2. x += dt v; reflect at the top wall, check the grain is physical
  3. rebuild the pair list (and wrap x) if the displacements since the last build require it
  4. f, tau = contact forces at the new positions, with the half-step velocities of 1.
  5. v += dt/2 (f/m + g), omega += dt/2 tau/I
  6. every ``profile_stride`` steps: add the grains to the layer sums
The damping forces see the velocity vd set in phase 1: v(t + dt/2) itself, or the second
order estimate v(t + dt/2) + dt/2 a(t) of v(t + dt) (``predict``; see sim.kernels.integrate).
Phases 5-6 of one step and phase 1 of the next run in one fused pass over the grains
(`sim.kernels.integrate`); the arithmetic is the same, operation for operation.

Returns (status, steps completed) and writes diagnostics into ``diag``. A pair closer than
sqrt(deep2) r_c stops the run in phase 4 (DEEP_OVERLAP, both grains in ``diag``). On PAIR_OVERFLOW
the step is left after phase 2; call again with ``resume = True`` once the buffers are
grown: the first step then starts at phase 3 with a rebuild.
"""

from sim.kernels._jit import kernel
from sim.kernels.forces import frictional_forces, frictionless_forces
from sim.kernels.integrate import drift, kick_frictional, kick_frictionless
from sim.kernels.neighbors import build_pairs, store_reference
from sim.kernels.status import (DEEP_OVERLAP, DIAG_GRAIN, DIAG_PAIRS_NEEDED, DIAG_PARTNER,
                                DIAG_REBUILDS, DIAG_STATUS, DIAG_STEP, OK, PAIR_OVERFLOW)


@kernel
def deep_overlap(diag, pair_i, pair_j, k, step, n_pairs_io, n_pairs):
    """Record a pair overlapping beyond the bound (the step's forces are computed, its
    closing kick is not applied) and return the status."""
    diag[DIAG_STATUS] = DEEP_OVERLAP
    diag[DIAG_GRAIN] = pair_i[k]
    diag[DIAG_PARTNER] = pair_j[k]
    diag[DIAG_STEP] = step
    n_pairs_io[0] = n_pairs
    return DEEP_OVERLAP


@kernel
def finish_rebuild(n_pairs, pair_i, x, y, image_x, x_ref, y_ref, n_mobile, period, disp_range,
                   diag, step, n_pairs_io):
    """After a pair-list build: count it, and either record a buffer overflow (return
    True; the caller grows the buffers and resumes) or take the new reference positions."""
    diag[DIAG_REBUILDS] += 1
    if n_pairs > pair_i.size:
        diag[DIAG_STATUS] = PAIR_OVERFLOW
        diag[DIAG_PAIRS_NEEDED] = n_pairs
        diag[DIAG_STEP] = step
        n_pairs_io[0] = 0
        return True
    store_reference(x, y, image_x, x_ref, y_ref, n_mobile, period)
    disp_range[0] = 0.0
    disp_range[1] = 0.0
    return False


@kernel
def zero_base_forces(fx, fy, torque, n_mobile, rotating):
    """The base disks' force sums (the mobile ones were zeroed by the kick)."""
    for b in range(n_mobile, fx.size):
        fx[b] = 0.0
        fy[b] = 0.0
        if rotating:
            torque[b] = 0.0


@kernel
def stopped(diag, status, step, n_pairs_io, n_pairs):
    """Record a drift that found a grain outside the physical range; return the status."""
    diag[DIAG_STATUS] = status
    diag[DIAG_STEP] = step
    n_pairs_io[0] = n_pairs
    return status


@kernel
def advance_frictionless(
        x, y, vx, vy, vdx, vdy, fx, fy, image_x, x_ref, y_ref, radius, inv_mass, is_large, grain_area,
        n_mobile, predict, pair_i, pair_j, pair_shift, pair_rc2, pair_sig2, pair_frac, n_pairs_io,
        cell_of, cell_start, cell_fill, cell_items, disp_range, band_range, inv_band_h,
        period, top, use_top, use_base, gamma_n, gx, gy, dt, skin, small_radius, max_radius, max_step_fraction, deep2,
        layer_width, n_layers, profile_stride, step0, layer_sums,
        n_profile_steps, n_steps, resume, diag):
    if n_steps <= 0:
        return OK, 0
    half_dt = 0.5 * dt
    inv_layer_width = 1.0 / layer_width
    limit2 = 0.25 * skin * skin
    has_fixed = x.size > n_mobile
    n_pairs = n_pairs_io[0]
    diag[DIAG_GRAIN] = -1
    if not resume:  # open the first step
        kick_frictionless(vx, vy, fx, fy, inv_mass, 0, n_mobile, gx, gy, half_dt, False, True,
                          False, y, grain_area, is_large, inv_layer_width, n_layers,
                          layer_sums, predict, vdx, vdy)
        st = drift(x, y, vx, vy, image_x, x_ref, y_ref, radius, n_mobile, period, dt, top,
                   use_top, use_base, max_step_fraction, has_fixed, disp_range, diag,
                   predict, vdy, band_range, inv_band_h)
        if st != OK:  # n_pairs_io keeps its value
            return stopped(diag, st, step0, n_pairs_io, n_pairs), 0
    for s in range(n_steps):
        if resume and s == 0 or disp_range[0] ** 2 + disp_range[1] ** 2 > limit2:
            n_pairs = build_pairs(x, y, image_x, radius, n_mobile, period, skin, small_radius, max_radius,
                                  cell_of, cell_start, cell_fill, cell_items, pair_i, pair_j,
                                  pair_shift, pair_rc2, pair_sig2, pair_frac)
            if finish_rebuild(n_pairs, pair_i, x, y, image_x, x_ref, y_ref, n_mobile, period,
                              disp_range, diag, step0 + s, n_pairs_io):
                return PAIR_OVERFLOW, s
        zero_base_forces(fx, fy, fx, n_mobile, False)  # no torque: fx stands in, unwritten
        deep = frictionless_forces(x, y, vdx, vdy, pair_i, pair_j, 0, n_pairs, pair_shift,
                                   pair_rc2, pair_sig2, gamma_n, deep2, fx, fy)
        if deep >= 0:
            return deep_overlap(diag, pair_i, pair_j, deep, step0 + s, n_pairs_io, n_pairs), s
        accumulate = n_layers > 0 and (step0 + s + 1) % profile_stride == 0
        more = s + 1 < n_steps
        kick_frictionless(vx, vy, fx, fy, inv_mass, 0, n_mobile, gx, gy, half_dt, True, more,
                          accumulate, y, grain_area, is_large, inv_layer_width, n_layers,
                          layer_sums, predict, vdx, vdy)
        if accumulate:
            n_profile_steps[0] += 1
        if not more:
            break
        st = drift(x, y, vx, vy, image_x, x_ref, y_ref, radius, n_mobile, period, dt, top,
                   use_top, use_base, max_step_fraction, has_fixed, disp_range, diag,
                   predict, vdy, band_range, inv_band_h)
        if st != OK:
            return stopped(diag, st, step0 + s + 1, n_pairs_io, n_pairs), s + 1
    n_pairs_io[0] = n_pairs
    diag[DIAG_STATUS] = OK
    return OK, n_steps


@kernel
def advance_frictional(
        x, y, vx, vy, omega, vdx, vdy, wd, fx, fy, torque, image_x, x_ref, y_ref, radius,
        inv_mass, inv_inertia, is_large, grain_area, n_mobile, predict, pair_i, pair_j, pair_shift, pair_rc2,
        pair_sig2, pair_frac, n_pairs_io, cell_of, cell_start, cell_fill, cell_items, disp_range,
        band_range, inv_band_h, period, top, use_top, use_base, gamma_n, gamma_s, mu, gx, gy, dt, skin, small_radius, max_radius,
        max_step_fraction, deep2, layer_width, n_layers, profile_stride, step0,
        layer_sums, n_profile_steps, n_steps, resume, diag):
    if n_steps <= 0:
        return OK, 0
    half_dt = 0.5 * dt
    inv_layer_width = 1.0 / layer_width
    limit2 = 0.25 * skin * skin
    has_fixed = x.size > n_mobile
    n_pairs = n_pairs_io[0]
    diag[DIAG_GRAIN] = -1
    if not resume:
        kick_frictional(vx, vy, omega, fx, fy, torque, inv_mass, inv_inertia, 0, n_mobile, gx,
                        gy, half_dt, False, True, False, y, grain_area, is_large, inv_layer_width,
                        n_layers, layer_sums, predict,
                        vdx, vdy, wd)
        st = drift(x, y, vx, vy, image_x, x_ref, y_ref, radius, n_mobile, period, dt, top,
                   use_top, use_base, max_step_fraction, has_fixed, disp_range, diag,
                   predict, vdy, band_range, inv_band_h)
        if st != OK:  # n_pairs_io keeps its value
            return stopped(diag, st, step0, n_pairs_io, n_pairs), 0
    for s in range(n_steps):
        if resume and s == 0 or disp_range[0] ** 2 + disp_range[1] ** 2 > limit2:
            n_pairs = build_pairs(x, y, image_x, radius, n_mobile, period, skin, small_radius, max_radius,
                                  cell_of, cell_start, cell_fill, cell_items, pair_i, pair_j,
                                  pair_shift, pair_rc2, pair_sig2, pair_frac)
            if finish_rebuild(n_pairs, pair_i, x, y, image_x, x_ref, y_ref, n_mobile, period,
                              disp_range, diag, step0 + s, n_pairs_io):
                return PAIR_OVERFLOW, s
        zero_base_forces(fx, fy, torque, n_mobile, True)
        deep = frictional_forces(x, y, vdx, vdy, wd, pair_i, pair_j, 0, n_pairs, pair_shift,
                                 pair_rc2, pair_sig2, pair_frac, gamma_n, gamma_s, mu, deep2,
                                 fx, fy, torque)
        if deep >= 0:
            return deep_overlap(diag, pair_i, pair_j, deep, step0 + s, n_pairs_io, n_pairs), s
        accumulate = n_layers > 0 and (step0 + s + 1) % profile_stride == 0
        more = s + 1 < n_steps
        kick_frictional(vx, vy, omega, fx, fy, torque, inv_mass, inv_inertia, 0, n_mobile, gx,
                        gy, half_dt, True, more, accumulate, y, grain_area, is_large, inv_layer_width,
                        n_layers, layer_sums, predict,
                        vdx, vdy, wd)
        if accumulate:
            n_profile_steps[0] += 1
        if not more:
            break
        st = drift(x, y, vx, vy, image_x, x_ref, y_ref, radius, n_mobile, period, dt, top,
                   use_top, use_base, max_step_fraction, has_fixed, disp_range, diag,
                   predict, vdy, band_range, inv_band_h)
        if st != OK:
            return stopped(diag, st, step0 + s + 1, n_pairs_io, n_pairs), s + 1
    n_pairs_io[0] = n_pairs
    diag[DIAG_STATUS] = OK
    return OK, n_steps
