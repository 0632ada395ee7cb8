"""Leapfrog (kick-drift-kick) pieces with the boundaries, as passes over the mobile grains.

Only the mobile grains (indices < n_mobile) are integrated; base disks never move. Between
two force evaluations a grain needs the closing half kick of step k, its contribution to
the layer profiles (full-step velocity), the opening half kick of step k+1, then the drift.
The kicks and the damping velocities (below) are vectorised loops (`both_kicks` between
profile samples; `closing_kick`, `add_to_layers` and the opening half of `both_kicks` at a
sample), the drift another (`drift_range`), kept separate because its rare branches (wall,
checks) slow a fused loop down by an order of magnitude (measured: 55 ns against 4 ns a
grain). One thread runs them over all grains, threads each over a run of whole blocks of
GRAIN_BLOCK grains (`sim.kernels.layout`), SWEEP_BLOCKS blocks at a time. The profile sums
are kept per block whoever runs it, and
the displacement ranges per run (their minima and maxima are exact in any order), so the
result does not depend on the threads. Grain indices are unsigned in these loops: the
negative-index test on every access cost 60 % of them (kick and drift, 2,020 grains: 24 ->
15 ns a grain). These passes are separately compiled helpers, not inlined: inlined into
a prange body they compiled to different arithmetic (last-bit differences from the serial
pass), so serial and threaded runs call the same machine code. The drift does not wrap x into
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

from sim.kernels import contact
from sim.kernels._jit import exact_helper, exact_inline, exact_simd, helper, inline
from sim.kernels.floatbits import bits_float, float_bits
from sim.kernels.layout import GRAIN_BLOCK
from sim.kernels.partners import pack_grain
from sim.kernels.status import BELOW_BASE, DIAG_GRAIN, NONFINITE, OK, TOO_FAST

# Columns of a block's (n_layers, 5) profile sums: sums of vx and omega, grain count,
# large-grain count, grain area, over the accumulated steps.
LAYER_VX, LAYER_OMEGA, LAYER_COUNT, LAYER_LARGE, LAYER_AREA = 0, 1, 2, 3, 4
N_LAYER_SUMS = 5


# Grain blocks a part kicks and drifts at a time (`kick_drift_part`): 4,096 grains, whose
# arrays (~0.5 MB) stay in the L2 cache from the kick to the drift. On a long chute the
# passes over the whole part each streamed every array from memory (1,010,000 grains:
# the kicks, the drift checks, the move and the band ranges are ~0.4 GB a step).
SWEEP_BLOCKS = 8


def n_grain_blocks(n_mobile: int) -> int:
    return max(-(-n_mobile // GRAIN_BLOCK), 1)


@exact_inline
def accelerations(law, fx, fy, torque, inv_mass, inv_inertia, i, half_dt, gx, gy):
    """Grain i's half-kick increments of v and omega: dt/2 (f/m + g), dt/2 tau/I."""
    ax = half_dt * (fx[i] * inv_mass[i] + gx)
    ay = half_dt * (fy[i] * inv_mass[i] + gy)
    aw = half_dt * torque[i] * inv_inertia[i] if contact.rotates(law) else 0.0
    return ax, ay, aw


# A step with a profile sample (and the first and last step of a call) kicks in three
# passes: the closing half kick, the profile sums (from the full-step velocities), the
# opening half kick (`both_kicks` without its closing half). The kicks are loops with no
# branch, which LLVM vectorises; one loop doing all three per grain (with the runtime flags
# as branches) stayed scalar (measured on the base scene: a sampled step's kicks 7.5 -> 5
# us). Each grain sees the same operations in the same order either way, so the same bits.
@exact_simd
def closing_kick(law, g, a0, a1, p):
    """v += dt/2 (f/m + g), omega += dt/2 tau/I for grains a0 <= i < a1."""
    rotates = contact.rotates(law)
    half_dt, gx, gy = 0.5 * p.dt, p.gx, p.gy
    vx, vy, omega, fx, fy, torque = g.vx, g.vy, g.omega, g.fx, g.fy, g.torque
    inv_mass, inv_inertia = g.inv_mass, g.inv_inertia
    # unsigned indices: no negative-index test on each access (worth 60 % of these loops)
    for i in range(np.uint64(a0), np.uint64(a1)):
        ax, ay, aw = accelerations(law, fx, fy, torque, inv_mass, inv_inertia, i, half_dt,
                                   gx, gy)
        vx[i] = vx[i] + ax
        vy[i] = vy[i] + ay
        if rotates:
            omega[i] = omega[i] + aw


@exact_helper
def add_to_layers(law, g, a0, a1, p, sums):
    """Add grains a0 <= i < a1 (one grain block) to its layer sums (``sums``: its layers'
    rows of N_LAYER_SUMS), from their current, full-step velocities."""
    rotates = contact.rotates(law)
    inv_layer_width, n_layers = p.inv_layer_width, p.n_layers
    vx, omega, y, is_large, area = g.vx, g.omega, g.y, g.is_large, g.area
    for i in range(np.uint64(a0), np.uint64(a1)):
        if y[i] >= 0.0:
            layer = int(y[i] * inv_layer_width)  # y >= 0: truncation is floor
            if layer < n_layers:  # one row of 5 sums a layer: one cache line to update
                sums[layer, LAYER_VX] += vx[i]
                if rotates:
                    sums[layer, LAYER_OMEGA] += omega[i]
                sums[layer, LAYER_COUNT] += 1.0
                sums[layer, LAYER_LARGE] += is_large[i]
                sums[layer, LAYER_AREA] += area[i]


# The opening half kick of the next step (the same f, so the same increment), after the
# closing one of this step where ``closing`` (the steps with no profile sample: both in one
# loop, with no branch), and f zeroed for the next evaluation (the base disks' entries are
# zeroed by the caller). `simd`: the arrays carry the noalias attribute, which LLVM needs to
# vectorise the loop; it holds here, for vd is not touched where it is v itself (no
# prediction: the engine then passes the velocity arrays as vd). ``closing`` is a select on
# the two sums, each rounded as it would be alone.
@exact_simd
def both_kicks(law, g, a0, a1, p, closing):
    rotates = contact.rotates(law)
    half_dt, gx, gy = 0.5 * p.dt, p.gx, p.gy
    vx, vy, omega, fx, fy, torque = g.vx, g.vy, g.omega, g.fx, g.fy, g.torque
    inv_mass, inv_inertia = g.inv_mass, g.inv_inertia
    for i in range(np.uint64(a0), np.uint64(a1)):
        ax, ay, aw = accelerations(law, fx, fy, torque, inv_mass, inv_inertia, i, half_dt,
                                   gx, gy)
        vx[i] = (vx[i] + ax) + ax if closing else vx[i] + ax
        vy[i] = (vy[i] + ay) + ay if closing else vy[i] + ay
        fx[i] = 0.0
        fy[i] = 0.0
        if rotates:
            omega[i] = (omega[i] + aw) + aw if closing else omega[i] + aw
            torque[i] = 0.0


@exact_simd
def both_kicks_predicted(law, g, a0, a1, p, closing):
    """`both_kicks`, and the damping velocities vd = v(t + dt/2) + dt/2 a(t) for the
    prediction (``protocol.damping_velocity = "predicted"``)."""
    rotates = contact.rotates(law)
    half_dt, gx, gy = 0.5 * p.dt, p.gx, p.gy
    vx, vy, omega, fx, fy, torque = g.vx, g.vy, g.omega, g.fx, g.fy, g.torque
    inv_mass, inv_inertia, vdx, vdy, wd = g.inv_mass, g.inv_inertia, g.vdx, g.vdy, g.wd
    for i in range(np.uint64(a0), np.uint64(a1)):
        ax, ay, aw = accelerations(law, fx, fy, torque, inv_mass, inv_inertia, i, half_dt,
                                   gx, gy)
        vx[i] = (vx[i] + ax) + ax if closing else vx[i] + ax
        vy[i] = (vy[i] + ay) + ay if closing else vy[i] + ay
        vdx[i] = vx[i] + ax
        vdy[i] = vy[i] + ay
        fx[i] = 0.0
        fy[i] = 0.0
        if rotates:
            omega[i] = (omega[i] + aw) + aw if closing else omega[i] + aw
            wd[i] = omega[i] + aw
            torque[i] = 0.0


@helper
def reset_bands(band_range):
    for b in range(band_range.shape[0]):
        band_range[b, 0] = np.inf
        band_range[b, 1] = -np.inf
        band_range[b, 2] = np.inf
        band_range[b, 3] = -np.inf


@exact_helper
def store_bands(g, inv_band_h, top_band):
    """Each mobile grain's band of the rebuild criterion (`rebuild_range`), from its height
    at the build: stored with the reference positions, so that the drift reads it instead
    of computing it each step (measured: the band scatter 4.2 -> 3.1 ns a grain). And each
    grain block's grains in band order (g.band_grain, g.band_start: (blocks, bands + 1),
    the first slot of each band of a block), with their reference positions copied in that
    order: `widen_bands` then keeps a band's ranges in registers over
    its grains instead of a read-modify-write in memory per grain."""
    m = g.n_mobile
    for i in range(m):
        g.band_ref[i] = min(max(int(g.y_ref[i] * inv_band_h), 0), top_band)
    start = g.band_start
    n_bands = start.shape[1] - 1
    slot = np.empty(n_bands, np.int64)
    for blk in range(start.shape[0]):  # a counting sort of each block by band
        a0, a1 = blk * GRAIN_BLOCK, min((blk + 1) * GRAIN_BLOCK, m)
        for b in range(n_bands + 1):
            start[blk, b] = 0
        for i in range(a0, a1):
            start[blk, g.band_ref[i] + 1] += 1
        start[blk, 0] = a0
        for b in range(n_bands):
            start[blk, b + 1] += start[blk, b]
            slot[b] = start[blk, b]
        for i in range(a0, a1):
            t = slot[g.band_ref[i]]
            slot[g.band_ref[i]] = t + 1
            g.band_grain[t] = i
            g.band_x_ref[t] = g.x_ref[i]
            g.band_y_ref[t] = g.y_ref[i]


# Non-empty rebuild bands whose displacements are taken together (`rebuild_range`); the
# engine makes the bands (rc_max + 2 skin) / (BAND_WINDOW - 1) high.
BAND_WINDOW = 4


@inline
def _band_box(band_range, b, has_fixed):
    """Band b's lowest and highest x and y displacement (band 0 holds the fixed base disks,
    whose displacement is 0); lo > hi: no grain."""
    lo_x, hi_x = band_range[b, 0], band_range[b, 1]
    lo_y, hi_y = band_range[b, 2], band_range[b, 3]
    if b == 0 and has_fixed:
        lo_x, hi_x = min(lo_x, 0.0), max(hi_x, 0.0)
        lo_y, hi_y = min(lo_y, 0.0), max(hi_y, 0.0)
    return lo_x, hi_x, lo_y, hi_y


@helper
def rebuild_range(band_range, has_fixed, disp_range):
    """The half range (x, y) of the displacements that must stay below skin / 2.

    The grains are grouped in bands by their height at the build, h = (rc_max + 2 skin) /
    (W - 1) high (W = BAND_WINDOW; the engine sizes them), and the displacements are taken
    together over each window of W consecutive non-empty bands. For two grains in one
    window, |d_i - d_j| <= 2 |(hx, hy)| of the window (its midpoint lies within the half
    range of both), so below the skin: a pair unlisted at the build (r >= R_i + R_j + skin)
    cannot have come into contact. Two grains m >= W non-empty bands apart were at least
    (m - 1) h >= rc_max + 2 skin apart at the build (whole bands lie between them); a chain
    of c = ceil(m / (W - 1)) windows links them, each window overlapping the next in a
    non-empty band, so they have moved by less than c skins relative to each other, and
    (m - 1) h - c skin >= (m - 1) rc_max / (W - 1) >= rc_max: they cannot touch either.
    The worst window therefore decides. In a sheared flow that is the shear across a window,
    rc_max + 2 skin + h high (W = 2, bands rc_max + 2 skin high, takes twice that; W = 4
    two thirds of it), not across the whole depth (the global criterion: one band).
    Fixed base disks (displacement 0) belong to band 0.
    """
    best = -1.0
    for b in range(band_range.shape[0]):
        lo_x, hi_x, lo_y, hi_y = _band_box(band_range, b, has_fixed)
        if lo_x > hi_x:  # no grain in this band
            continue
        # the window ending at band b: b and the W - 1 non-empty bands below it
        taken = 1
        for a in range(b - 1, -1, -1):
            if taken == BAND_WINDOW:
                break
            a_lo_x, a_hi_x, a_lo_y, a_hi_y = _band_box(band_range, a, has_fixed)
            if a_lo_x > a_hi_x:
                continue
            lo_x, hi_x = min(lo_x, a_lo_x), max(hi_x, a_hi_x)
            lo_y, hi_y = min(lo_y, a_lo_y), max(hi_y, a_hi_y)
            taken += 1
        hx = 0.5 * (hi_x - lo_x)
        hy = 0.5 * (hi_y - lo_y)
        if hx * hx + hy * hy > best:
            best = hx * hx + hy * hy
            disp_range[0] = hx
            disp_range[1] = hy
    if best < 0.0:  # no grain at all
        disp_range[0] = 0.0
        disp_range[1] = 0.0


# The drift of a grain block, in two loops. A first loop with no branch and no store, which
# LLVM vectorises, asks whether any grain needs the careful path (a non-finite or too long
# step, the top wall, the base) and takes the largest moves; nearly always none does, and a
# second vectorised loop moves them. Otherwise the careful loop does it grain by grain.
# Every one is compiled without contraction (as the kicks: whether LLVM fuses x + dt v
# into an FMA must not depend on which loop ran), so the paths give the same bits.
# Measured on the base scene (2,020 grains, one thread): 9.7 ns a grain as one branchy
# loop, of which the bands 4.4. The displacement ranges of the rebuild criterion are not
# taken here but only on the steps whose largest moves could have brought them to the
# limit (`drift_status`, `widen_part`).
@helper
def drift_range(g, a0, a1, p):
    """x += dt v for grains a0 <= i < a1, with the top wall and the checks: returns (status,
    first bad grain or -1, the largest squared move of a grain along x, and along y)."""
    care, move_x2, move_y2 = needs_care(g, a0, a1, p)
    if care:
        return drift_careful(g, a0, a1, p)
    move(g, a0, a1, p)
    return OK, -1, move_x2, move_y2


@exact_simd
def needs_care(g, a0, a1, p):
    """Whether the step of any grain a0 <= i < a1 is not finite, longer than
    p.max_step_fraction of its radius, above the top wall or below the base (the careful
    path's cases), computed as drift_careful does; and the largest squared step along x and
    along y (meaningful when no grain needs care: then every one is finite). The maxima are
    taken over the squares' bits (`sim.kernels.floatbits`: in order for non-negative
    doubles), which LLVM vectorises where it does not a maximum of doubles."""
    x, y, vx, vy, radius = g.x, g.y, g.vx, g.vy, g.radius
    dt, top, use_top, use_base = p.dt, p.top, p.use_top, p.use_base
    max_step_fraction = p.max_step_fraction
    care = False
    longest_x = np.int64(0)
    longest_y = np.int64(0)
    for i in range(np.uint64(a0), np.uint64(a1)):
        sx = dt * vx[i]
        sy = dt * vy[i]
        xi = x[i] + sx
        yi = y[i] + sy
        lim = max_step_fraction * radius[i]
        step2 = sx * sx + sy * sy
        # xi - xi is 0 for a finite xi, NaN for an infinite or NaN one
        plain = ((xi - xi == 0.0) & (yi - yi == 0.0) & (step2 <= lim * lim)
                 & ((not use_top) | (yi <= top - radius[i])) & ((not use_base) | (yi >= 0.0)))
        care |= not plain
        longest_x = max(longest_x, float_bits(sx * sx))
        longest_y = max(longest_y, float_bits(sy * sy))
    return care, bits_float(longest_x), bits_float(longest_y)


@exact_simd
def move(g, a0, a1, p):
    """x += dt v, y += dt v for grains a0 <= i < a1 (none needing care); with mixed
    precision also the grains' packed displacements since the build and damping velocities
    (`sim.kernels.partners`: the row pass of this step reads them)."""
    x, y, vx, vy = g.x, g.y, g.vx, g.vy
    dt = p.dt
    if g.pxy.size == 0:
        for i in range(np.uint64(a0), np.uint64(a1)):
            x[i] = x[i] + dt * vx[i]
            y[i] = y[i] + dt * vy[i]
    else:
        for i in range(np.uint64(a0), np.uint64(a1)):
            xi = x[i] + dt * vx[i]
            yi = y[i] + dt * vy[i]
            x[i] = xi
            y[i] = yi
            pack_grain(g, i, xi, yi)


@exact_helper
def widen_bands(g, a0, a1, p, band_range):
    """Widen each grain's band's displacement ranges with its displacement since the
    build (after the move), for the whole grain blocks a0 <= i < a1 (a1 may end the last,
    partial one), band by band in each block (`store_bands`): the ranges are held in
    registers over a band's grains (through memory, each grain's four minima and maxima
    waited for the stores of the grain before; measured on the base scene: 3.1 -> 1.8 us a
    step). Their minima and maxima are exact in any order."""
    x, y, image_x, grain = g.x, g.y, g.image_x, g.band_grain
    x_ref, y_ref = g.band_x_ref, g.band_y_ref
    start = g.band_start
    period = p.period
    n_bands = np.uint64(start.shape[1] - 1)
    one = np.uint64(1)
    for blk in range(np.uint64(a0 // GRAIN_BLOCK), np.uint64(-(-a1 // GRAIN_BLOCK))):
        for b in range(np.uint64(0), n_bands):
            t0, t1 = np.uint64(start[blk, b]), np.uint64(start[blk, b + one])
            if t0 == t1:
                continue
            lo_x, hi_x = band_range[b, 0], band_range[b, 1]
            lo_y, hi_y = band_range[b, 2], band_range[b, 3]
            # (unsigned indices, as in the kicks)
            for t in range(t0, t1):
                i = np.uint64(grain[t])
                dx = x[i] + image_x[i] * period - x_ref[t]
                dy = y[i] - y_ref[t]
                lo_x = min(lo_x, dx)
                hi_x = max(hi_x, dx)
                lo_y = min(lo_y, dy)
                hi_y = max(hi_y, dy)
            band_range[b, 0], band_range[b, 1] = lo_x, hi_x
            band_range[b, 2], band_range[b, 3] = lo_y, hi_y


@exact_helper
def drift_careful(g, a0, a1, p):
    """`drift_range` grain by grain, for a block where some grain needs care. The move along
    y is the grain's own, y after minus y before: the top wall's reflection can make it
    longer than dt |v_y| (a grain that starts above its ceiling)."""
    x, y, vx, vy, vdy, radius = g.x, g.y, g.vx, g.vy, g.vdy, g.radius
    dt, top, use_top, use_base = p.dt, p.top, p.use_top, p.use_base
    max_step_fraction, predict = p.max_step_fraction, p.predict
    status = OK
    bad = -1
    longest_x = 0.0
    longest_y = 0.0
    for i in range(np.uint64(a0), np.uint64(a1)):  # unsigned, as in the kicks
        sx = dt * vx[i]
        sy = dt * vy[i]
        xi = x[i] + sx
        yi = y[i] + sy
        if not (math.isfinite(xi) and math.isfinite(yi)):
            if status == OK:
                status = NONFINITE
                bad = np.int64(i)
            continue
        lim = max_step_fraction * radius[i]
        step2 = sx * sx + sy * sy
        if step2 > lim * lim and status == OK:
            status = TOO_FAST
            bad = np.int64(i)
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
            bad = np.int64(i)
        longest_x = max(longest_x, sx * sx)
        longest_y = max(longest_y, max(sy * sy, (yi - y[i]) * (yi - y[i])))
        x[i] = xi
        y[i] = yi
        if g.pxy.size > 0:  # mixed precision (`move`)
            pack_grain(g, i, xi, yi)
    return status, bad, longest_x, longest_y


@inline
def part_blocks(w, part, n_parts):
    """The grain blocks b0 <= b < b1 of part ``part`` of ``n_parts`` (a thread's run)."""
    n_blocks = w.layer_sums.shape[0]
    return part * n_blocks // n_parts, (part + 1) * n_blocks // n_parts


@helper
def kick_drift_part(law, g, p, w, part, n_parts, finish, start_next, accumulate, do_drift,
                    widen):
    """Part ``part`` of ``n_parts`` (a run of whole grain blocks): the kicks (and profile
    sums), then (do_drift) the drift, with its status and first bad grain in
    w.block_status[part] and its largest squared moves in w.part_step[part], and (widen)
    its displacement ranges in w.band_parts[part]. A long part goes SWEEP_BLOCKS blocks at
    a time, each kicked then drifted (and its ranges widened) while its arrays are in the
    cache (each grain's kick and drift read only its own data, so the order is free)."""
    b0, b1 = part_blocks(w, part, n_parts)
    status, bad, longest_x, longest_y = OK, -1, 0.0, 0.0
    bands = w.band_parts[part]
    if widen:
        reset_bands(bands)
    for c0 in range(b0, b1, SWEEP_BLOCKS):
        c1 = min(c0 + SWEEP_BLOCKS, b1)
        a0, a1 = c0 * GRAIN_BLOCK, min(c1 * GRAIN_BLOCK, g.n_mobile)
        if finish and start_next and not accumulate:
            # The steps between profile samples (all but one in ``output.profile_stride``):
            # both kicks in one loop; the same arithmetic as the three passes, so the same
            # bits. (Measured on the base scene: the kicks of a step 2.2 -> 1.6 us without
            # the two calls a block, each of which passes the structures' every array field.)
            if p.predict:
                both_kicks_predicted(law, g, a0, a1, p, True)
            else:
                both_kicks(law, g, a0, a1, p, True)
        else:
            if finish:
                closing_kick(law, g, a0, a1, p)
            if accumulate:  # each block into its own sums, whoever runs it
                for b in range(c0, c1):
                    add_to_layers(law, g, b * GRAIN_BLOCK, min((b + 1) * GRAIN_BLOCK, a1), p,
                                  w.layer_sums[b])
            if start_next:
                if p.predict:
                    both_kicks_predicted(law, g, a0, a1, p, False)
                else:
                    both_kicks(law, g, a0, a1, p, False)
        if do_drift:
            sweep_status, sweep_bad, sweep_x2, sweep_y2 = drift_range(g, a0, a1, p)
            if status == OK and sweep_status != OK:  # the first bad grain in index order
                status, bad = sweep_status, sweep_bad
            longest_x = max(longest_x, sweep_x2)
            longest_y = max(longest_y, sweep_y2)
            if widen:
                widen_bands(g, a0, a1, p, bands)
    w.block_status[part, 0] = status
    w.block_status[part, 1] = bad
    w.part_step[part, 0] = longest_x
    w.part_step[part, 1] = longest_y


# The rebuild criterion's displacement ranges are taken only when they could have reached
# the limit. In a step, a window's half range hx along x grows by at most the largest move
# of a grain along x (a range's ends move by at most that much), hy by the largest along y,
# so |(hx, hy)| by at most the hypotenuse of the two (not by the largest move alone: the
# fastest grains along x and along y may be two grains). w.disp_bound[0], the last evaluated
# half range plus those hypotenuses since (and the rounding of x + dt v, `ROUNDING`), bounds
# it from above; while the bound stays within skin / 2 the list is valid, as an evaluation
# would have said. The evaluation itself is the one every step made before (the same
# ranges, minima and maxima exact in any order), on the steps where the bound reaches the
# limit: the rebuilds fall on the same steps, bit for bit. Measured on the developed base
# flows (3000 steps): the ranges taken on about a fifth of the steps with rotation, a third
# without, two fifths at beta = 28, dt = 1.5e-3. Where the last step's largest
# move (w.disp_bound[1]) says this step will likely need them (`will_widen`), the drift
# widens them as it moves each sweep, while its arrays are in the cache; otherwise, if the
# bound does reach the limit, a pass of its own takes them (`widen_part`).
@inline
def will_widen(p, w, do_drift):
    """Whether this step's drift widens the ranges as it goes: the bound would reach the
    limit if this step's largest move were twice the last one's."""
    return do_drift and w.disp_bound[0] + 2.0 * w.disp_bound[1] > 0.5 * p.skin


# A move x + dt v - x differs from dt v by up to half an ulp of x, and a bound made of the
# steps must allow for it (positions stay within the period and the height, plus a skin).
ROUNDING = 2.0 ** -52


@helper
def drift_status(g, p, w, n_parts, do_drift):
    """After all parts: the first bad grain (lowest index, as one loop over all grains
    would find it) into w.diag, and the bound on the displacements' half range grown by the
    step's largest moves; returns (the drift status, whether the ranges must be taken)."""
    if not do_drift:
        return OK, False
    status = OK
    longest_x = 0.0
    longest_y = 0.0
    for b in range(n_parts):
        if status == OK and w.block_status[b, 0] != OK:
            status = w.block_status[b, 0]
            w.diag[DIAG_GRAIN] = w.block_status[b, 1]
        longest_x = max(longest_x, w.part_step[b, 0])
        longest_y = max(longest_y, w.part_step[b, 1])
    w.disp_bound[1] = math.sqrt(longest_x + longest_y)
    w.disp_bound[0] += w.disp_bound[1] + ROUNDING * (p.period + p.top + 2.0 * p.skin)
    if w.travel.size > 0:  # mixed precision: no grain has moved further since the build
        w.travel[0] += w.disp_bound[1]
    # (a hair below the limit: the bound's own rounding never hides a rebuild)
    return status, w.disp_bound[0] > 0.5 * p.skin * (1.0 - 1e-9)


@helper
def widen_part(g, p, w, part, n_parts):
    """The displacement ranges of part ``part``'s grains into w.band_parts[part]."""
    b0, b1 = part_blocks(w, part, n_parts)
    bands = w.band_parts[part]
    reset_bands(bands)
    if b1 > b0:
        widen_bands(g, b0 * GRAIN_BLOCK, min(b1 * GRAIN_BLOCK, g.n_mobile), p, bands)


@helper
def take_ranges(g, w, n_parts):
    """The parts' displacement ranges into w.disp_range (the rebuild criterion), which
    becomes the new bound."""
    band_range = w.band_range
    reset_bands(band_range)
    for b in range(n_parts):
        parts = w.band_parts[b]
        for k in range(band_range.shape[0]):
            band_range[k, 0] = min(band_range[k, 0], parts[k, 0])
            band_range[k, 1] = max(band_range[k, 1], parts[k, 1])
            band_range[k, 2] = min(band_range[k, 2], parts[k, 2])
            band_range[k, 3] = max(band_range[k, 3], parts[k, 3])
    rebuild_range(band_range, g.x.size > g.n_mobile, w.disp_range)
    w.disp_bound[0] = math.sqrt(w.disp_range[0] ** 2 + w.disp_range[1] ** 2)


@helper
def kick_drift(law, g, p, w, finish, start_next, accumulate, do_drift):
    """`kick_drift_part` over all grains at once, on this thread."""
    widen = will_widen(p, w, do_drift)
    kick_drift_part(law, g, p, w, 0, 1, finish, start_next, accumulate, do_drift, widen)
    status, take = drift_status(g, p, w, 1, do_drift)
    if take and not widen:
        widen_part(g, p, w, 0, 1)
    if take or widen:
        take_ranges(g, w, 1)
    return status
