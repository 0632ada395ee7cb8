"""The run loop on several threads: the step of `sim.kernels.advance`, its passes split.

One step is the same kick-drift-kick with the same arithmetic per grain and per pair; what
changes is who adds what, in which order:

- grains are split into ``n_blocks`` contiguous blocks: the closing kick, the opening kick
  and the drift of a block run on one thread, sub-block by sub-block (each block keeps its
  own layer-profile sums and displacement bands, combined afterwards in block order);
- pairs are split by the cell column of their first grain into ``n_slabs`` slabs of
  columns (a multiple of 3, each slab at least as wide as the pair stencil reaches, so a
  slab's pairs only touch grains of its own and its two neighbouring slabs). The slabs are
  processed in three phases, slabs 0, 3, 6, ... then 1, 4, 7, ... then 2, 5, 8, ...: within
  a phase no two slabs write the same grain, so every thread adds straight into the one
  force array, with no per-thread copies to sum afterwards. The pair list is slab-ordered
  for free: the parallel rebuild searches slab by slab (`build_pairs_parallel`).

The result depends on the slab and block counts (the summation order of a grain's forces),
not on the machine, the thread count or the scheduling: the same scene repeats bit for bit
on any number of cores. The engine uses the serial `sim.kernels.advance` for one thread.
"""

import numpy as np
from numba import prange

from sim.kernels._jit import kernel, parallel_kernel
from sim.kernels.forces import frictional_forces, frictionless_forces
from sim.kernels.integrate import (N_LAYER_SUMS, drift_block, kick_frictional, kick_frictionless,
                                   rebuild_range, reset_bands)
from sim.kernels.advance import deep_overlap, finish_rebuild, stopped, zero_base_forces
from sim.kernels.neighbors import search_columns, sort_into_cells
from sim.kernels.status import DIAG_GRAIN, DIAG_STATUS, OK, PAIR_OVERFLOW

# Grains per sub-block: kick and drift one sub-block after the other, so that the drift
# finds the grains in cache (the two stay separate loops: the drift's rare branches slow
# a fused loop down, see sim.kernels.integrate).
SUB_BLOCK = 2048


@parallel_kernel
def build_pairs_parallel(x, y, image_x, radius, n_mobile, period, skin, small_radius, max_radius,
                         cell_of, cell_start, cell_fill, cell_items, pair_i, pair_j, pair_shift,
                         pair_rc2, pair_sig2, pair_frac, slab_start):
    """`sim.kernels.neighbors.build_pairs` with the search split into n_slabs =
    slab_start.size - 1 slabs of cell columns: slab p fills its own region of the pair
    arrays, then the regions are closed up in slab order, which gives exactly the serial
    list; slab p's pairs are then slab_start[p] <= k < slab_start[p + 1]. Returns the pair
    count, or (when a region overflowed) a capacity that fits: more than pair_i.size."""
    n_cols, n_rows, big_span = sort_into_cells(x, y, image_x, radius, n_mobile, period, skin,
                                               small_radius, max_radius, cell_of, cell_start,
                                               cell_fill, cell_items)
    n_slabs = slab_start.size - 1
    region = pair_i.size // n_slabs
    for p in prange(n_slabs):  # slab_start[p + 1] holds slab p's count for now
        slab_start[p + 1] = search_columns(p * n_cols // n_slabs, (p + 1) * n_cols // n_slabs,
                                           p * region, region, x, y, radius, n_mobile, period,
                                           skin, small_radius, n_cols, n_rows, big_span,
                                           cell_start, cell_items, pair_i, pair_j, pair_shift,
                                           pair_rc2, pair_sig2, pair_frac)
    worst = 0
    for p in range(n_slabs):
        worst = max(worst, slab_start[p + 1])
    if worst > region:
        return max(worst * n_slabs, pair_i.size + 1)
    slab_start[0] = 0
    for p in range(n_slabs):  # close up, moving down: never overwrites a later region
        src = p * region
        dst = slab_start[p]
        count = slab_start[p + 1]
        if dst != src:
            for k in range(count):
                pair_i[dst + k] = pair_i[src + k]
                pair_j[dst + k] = pair_j[src + k]
                pair_shift[dst + k] = pair_shift[src + k]
                pair_rc2[dst + k] = pair_rc2[src + k]
                pair_sig2[dst + k] = pair_sig2[src + k]
                pair_frac[dst + k] = pair_frac[src + k]
        slab_start[p + 1] = dst + count
    return slab_start[n_slabs]


@parallel_kernel
def _forces(x, y, vdx, vdy, wd, pair_i, pair_j, slab_start, pair_shift, pair_rc2, pair_sig2,
            pair_frac, gamma_n, gamma_s, mu, deep2, fx, fy, torque, rotating, deep_out):
    """Contact forces slab by slab in three phases (module docstring); returns the last
    pair overlapping beyond the bound, or -1."""
    n_slabs = slab_start.size - 1
    per_phase = n_slabs // 3
    for phase in range(3):
        for q in prange(per_phase):
            p = 3 * q + phase
            k0 = slab_start[p]
            k1 = slab_start[p + 1]
            if rotating:
                deep_out[p] = frictional_forces(x, y, vdx, vdy, wd, pair_i, pair_j, k0, k1,
                                                pair_shift, pair_rc2, pair_sig2, pair_frac,
                                                gamma_n, gamma_s, mu, deep2, fx, fy, torque)
            else:
                deep_out[p] = frictionless_forces(x, y, vdx, vdy, pair_i, pair_j, k0, k1,
                                                  pair_shift, pair_rc2, pair_sig2, gamma_n,
                                                  deep2, fx, fy)
    deep = -1
    for p in range(n_slabs):
        deep = max(deep, deep_out[p])
    return deep


@parallel_kernel
def _kick_drift(vx, vy, omega, fx, fy, torque, inv_mass, inv_inertia, n_mobile, gx, gy, half_dt,
                finish, start_next, accumulate, y, grain_area, is_large, inv_layer_width,
                n_layers, layer_parts, layer_sums, predict, vdx, vdy, wd, rotating, do_drift,
                x, image_x, x_ref, y_ref, radius, period, dt, top, use_top, use_base,
                max_step_fraction, has_fixed, disp_range, diag, block_status, band_parts,
                band_range, inv_band_h):
    """The fused kick pass of `sim.kernels.integrate` and (do_drift) the drift, one block
    of grains a thread; then the blocks' layer sums, statuses and displacement bands are
    combined in block order (the first bad grain is the lowest index, as in the serial
    drift). Returns the drift status."""
    n_blocks = block_status.shape[0]
    for b in prange(n_blocks):
        g0 = b * n_mobile // n_blocks
        g1 = (b + 1) * n_mobile // n_blocks
        status, bad = OK, -1
        if do_drift:
            reset_bands(band_parts[b])
        for a0 in range(g0, g1, SUB_BLOCK):
            a1 = min(a0 + SUB_BLOCK, g1)
            if rotating:
                kick_frictional(vx, vy, omega, fx, fy, torque, inv_mass, inv_inertia, a0, a1, gx,
                                gy, half_dt, finish, start_next, accumulate, y, grain_area,
                                is_large, inv_layer_width, n_layers, layer_parts[b], predict,
                                vdx, vdy, wd)
            else:
                kick_frictionless(vx, vy, fx, fy, inv_mass, a0, a1, gx, gy, half_dt, finish,
                                  start_next, accumulate, y, grain_area, is_large,
                                  inv_layer_width, n_layers, layer_parts[b], predict, vdx, vdy)
            if do_drift:
                st, bad_a = drift_block(x, y, vx, vy, image_x, x_ref, y_ref, radius, a0, a1,
                                        period, dt, top, use_top, use_base, max_step_fraction,
                                        predict, vdy, band_parts[b], inv_band_h)
                if status == OK and st != OK:
                    status, bad = st, bad_a
        block_status[b, 0] = status
        block_status[b, 1] = bad
    if accumulate:
        for b in range(n_blocks):
            for layer in range(n_layers):
                for q in range(N_LAYER_SUMS):
                    layer_sums[layer, q] += layer_parts[b, layer, q]
                    layer_parts[b, layer, q] = 0.0
    if not do_drift:
        return OK
    status = OK
    reset_bands(band_range)
    for b in range(n_blocks):
        if status == OK and block_status[b, 0] != OK:
            status = block_status[b, 0]
            diag[1] = block_status[b, 1]
        for k in range(band_range.shape[0]):
            band_range[k, 0] = min(band_range[k, 0], band_parts[b, k, 0])
            band_range[k, 1] = max(band_range[k, 1], band_parts[b, k, 1])
            band_range[k, 2] = min(band_range[k, 2], band_parts[b, k, 2])
            band_range[k, 3] = max(band_range[k, 3], band_parts[b, k, 3])
    rebuild_range(band_range, has_fixed, disp_range)
    return status


@kernel
def advance_parallel(
        x, y, vx, vy, omega, vdx, vdy, wd, fx, fy, torque, image_x, x_ref, y_ref, radius,
        inv_mass, inv_inertia, is_large, grain_area, n_mobile, predict, rotating, pair_i, pair_j,
        pair_shift, pair_rc2, pair_sig2, pair_frac, n_pairs_io, cell_of, cell_start, cell_fill,
        cell_items, disp_range, band_range, inv_band_h, period, top, use_top, use_base, gamma_n,
        gamma_s, mu, gx, gy, dt, skin, small_radius, max_radius, max_step_fraction, deep2,
        layer_width, n_layers, profile_stride, step0, layer_sums, layer_parts, block_status,
        band_parts, slab_start, deep_out, n_profile_steps, n_steps, resume, diag):
    """`sim.kernels.advance.advance_frictional` / `_frictionless` (``rotating``) on
    threads; the same arguments and returns plus the work arrays of the passes above.
    Without rotation omega, wd, torque and inv_inertia are unused placeholders."""
    if n_steps <= 0:
        return OK, 0
    half_dt = 0.5 * dt
    inv_layer_width = 1.0 / layer_width
    limit2 = 0.25 * skin * skin
    has_fixed = x.size > n_mobile
    n_pairs = n_pairs_io[0]
    diag[DIAG_GRAIN] = -1
    if not resume:  # open the first step
        st = _kick_drift(vx, vy, omega, fx, fy, torque, inv_mass, inv_inertia, n_mobile, gx, gy,
                         half_dt, False, True, False, y, grain_area, is_large, inv_layer_width,
                         n_layers, layer_parts, layer_sums, predict, vdx, vdy, wd, rotating,
                         True, x, image_x, x_ref, y_ref, radius, period, dt, top, use_top,
                         use_base, max_step_fraction, has_fixed, disp_range, diag, block_status,
                         band_parts, band_range, inv_band_h)
        if st != OK:  # n_pairs_io keeps its value
            return stopped(diag, st, step0, n_pairs_io, n_pairs), 0
    for s in range(n_steps):
        if resume and s == 0 or disp_range[0] ** 2 + disp_range[1] ** 2 > limit2:
            n_pairs = build_pairs_parallel(x, y, image_x, radius, n_mobile, period, skin,
                                           small_radius, max_radius, cell_of, cell_start,
                                           cell_fill, cell_items, pair_i, pair_j, pair_shift,
                                           pair_rc2, pair_sig2, pair_frac, slab_start)
            if finish_rebuild(n_pairs, pair_i, x, y, image_x, x_ref, y_ref, n_mobile, period,
                              disp_range, diag, step0 + s, n_pairs_io):
                return PAIR_OVERFLOW, s
        zero_base_forces(fx, fy, torque, n_mobile, rotating)
        deep = _forces(x, y, vdx, vdy, wd, pair_i, pair_j, slab_start, pair_shift, pair_rc2,
                       pair_sig2, pair_frac, gamma_n, gamma_s, mu, deep2, fx, fy, torque,
                       rotating, deep_out)
        if deep >= 0:
            return deep_overlap(diag, pair_i, pair_j, deep, step0 + s, n_pairs_io, n_pairs), s
        accumulate = n_layers > 0 and (step0 + s + 1) % profile_stride == 0
        more = s + 1 < n_steps
        st = _kick_drift(vx, vy, omega, fx, fy, torque, inv_mass, inv_inertia, n_mobile, gx, gy,
                         half_dt, True, more, accumulate, y, grain_area, is_large,
                         inv_layer_width, n_layers, layer_parts, layer_sums, predict, vdx, vdy,
                         wd, rotating, more, x, image_x, x_ref, y_ref, radius, period, dt, top,
                         use_top, use_base, max_step_fraction, has_fixed, disp_range, diag,
                         block_status, band_parts, band_range, inv_band_h)
        if accumulate:
            n_profile_steps[0] += 1
        if not more:
            break
        if st != OK:
            return stopped(diag, st, step0 + s + 1, n_pairs_io, n_pairs), s + 1
    n_pairs_io[0] = n_pairs
    diag[DIAG_STATUS] = OK
    return OK, n_steps
