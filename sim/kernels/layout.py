"""The values the kernels take: a few typed structures instead of long argument lists.

Each is a namedtuple (Numba types it field by field, so a kernel reads ``g.x`` at no cost and
a misplaced array is a missing or misnamed field, not a silent swap of two positional
arguments). A kernel's signature says what it touches: ``Grains`` (per-grain state),
``Pairs`` (the pair list and its per-pair constants), ``Cells`` (cell-list scratch),
``Split`` (how the pairs and grains are divided among threads), ``Params`` (the scalars
of a call) and ``Work`` (accumulators, diagnostics, scratch). The contact law is a
namedtuple of its own, defined with the law (`sim.kernels.contact`).

A scene without rotation passes zero-length arrays for the angular fields; the kernels
compiled for a frictionless law never touch them.
"""

from collections import namedtuple

import numpy as np

# Mobile grains first (indices < n_mobile), then the fixed base disks. vdx, vdy, wd: the
# velocities the damping forces see (the velocity arrays themselves for "half_step").
# x_ref, y_ref: positions at the last pair-list build (mobile grains), band_ref: the height
# band of the rebuild criterion y_ref puts the grain in (`sim.kernels.integrate`);
# band_grain: each grain block's mobile grains in band order, band_start: (blocks, bands + 1)
# the first slot of each band in a block, band_x_ref, band_y_ref: the grains' x_ref, y_ref
# in that order (all set with x_ref, y_ref: store_bands); area: pi R**2. x_build, y_build
# (every grain, x wrapped), pxy, pvd (uint64): the positions at the build and the packed
# float32 displacements since and damping velocities of a law with mixed precision
# (`sim.kernels.partners`; zero-length otherwise).
Grains = namedtuple("Grains", [
    "x", "y", "vx", "vy", "omega", "fx", "fy", "torque", "vdx", "vdy", "wd", "image_x",
    "x_ref", "y_ref", "band_ref", "band_grain", "band_start", "band_x_ref", "band_y_ref",
    "radius", "inv_mass", "inv_inertia", "is_large", "area", "x_build", "y_build", "pxy", "pvd",
    "n_mobile"])

# (i, j) with i < j; x_i - x_j + shift is the nearest-image separation; rc2 = (R_i + R_j)**2;
# frac = R_i / (R_i + R_j) (contact point); c: the contact law's own per-pair constants
# (N_CONSTANTS, capacity), one row each (`sim.kernels.contact`); count: (1,) the number of
# listed pairs. All are written by the pair-list build only.
Pairs = namedtuple("Pairs", ["i", "j", "shift", "rc2", "frac", "c", "count"])

# The pair list laid out again as rows of grains, for the force loop (`sim.kernels.rows`).
# Each pair sits in the row of one of its two grains (``flip``: of j; a fixed base disk has
# no row). The mobile grains' rows are cut into chunks of ROW_LANES rows (lanes): chunk c
# owns slots start[c] <= s < start[c + 1], and slot start[c] + q ROW_LANES + lane holds the
# q-th pair of the row in that lane, so that a vector of ROW_LANES slots has ROW_LANES
# different grains; a row shorter than its chunk's longest is padded with inert slots
# (rc2 = 0, partner = the row's own grain). grain: the grain of each lane (chunks x
# ROW_LANES; lanes past the last mobile grain repeat a grain and hold no pair); j: the
# partner; shift, rc2, frac, c: the pair's constants seen from the row's grain;
# pair: the pair's index in the list; flip, rank: per pair, whether it sits in j's row and
# its place in its row; load, place: per grain, its row's length and first slot; base_dx,
# base_dy: the separation at the build, shift included (mixed precision only,
# `sim.kernels.partners`; zero-length otherwise).
# Written by the pair-list build only, after the list. (A structure of its own, not a field of
# ``Pairs``: Numba's threaded loops take structures of arrays, not structures of structures.)
Rows = namedtuple("Rows", ["start", "grain", "j", "shift", "rc2", "frac", "c", "pair", "flip",
                           "rank", "load", "place", "base_dx", "base_dy"])

# Cell-list scratch of the build: cell of each grain, counting-sort offsets, grains by cell.
Cells = namedtuple("Cells", ["of", "start", "fill", "items"])

# The division of work among threads (`sim.kernels.parallel`). The result never depends
# on it. col: the first cell column of each slab of the pair search (threads + 1); chunk:
# the first pair of each slab's share of the list (threads + 1); col_pair: the first pair
# found in each cell column; part: the first row chunk of each thread's share of the force
# loop (threads + 1); touch: (threads, grains) scratch, which grains each share touches;
# mask: per grain, 1 where two threads' shares touch the grain (its
# forces are added after the threads, in the serial order); chunk_flags: per row chunk,
# whether it touches such a grain; defer: the terms set aside for them, one slot each in the
# serial order (n_sums rows of `defer_grain.size`); defer_base: the first slot of each
# share; defer_grain: the grain of each slot; bufs: one force buffer per thread (`sim.kernels.
# forces`); deep: each share's deep-overlap answer.
Split = namedtuple("Split", [
    "threads", "col", "chunk", "col_pair", "part", "touch", "mask", "chunk_flags", "defer",
    "defer_base", "defer_grain", "bufs", "deep"])
# The same fields on one thread (threads = 1, nothing flagged): a type of its own, so that
# the run loop compiled for it contains none of the threaded passes.
Serial = namedtuple("Serial", Split._fields)

# The scalars of one call. gx, gy: gravity (changes at the tilt); deep2: overlap bound
# (r**2 < deep2 r_c**2 stops the run); inv_band_h: 1 / height of a rebuild band (0: one
# band); predict: damping with the predicted v(t + dt) (else v(t + dt/2) itself);
# stress_stride: steps between stress samples (0: none).
Params = namedtuple("Params", [
    "period", "top", "use_top", "use_base", "gx", "gy", "dt", "skin", "small_radius",
    "max_radius", "max_step_fraction", "deep2", "predict", "inv_band_h", "inv_layer_width",
    "n_layers", "profile_stride", "stress_stride"])

# Accumulators and scratch. layer_sums: (grain blocks, layers, N_LAYER_SUMS), the profile
# sums of each block of GRAIN_BLOCK grains (summed over blocks when read, so the result does
# not depend on the threads); band_parts: (threads, bands, 4) each thread's displacement
# ranges since the build, band_range (bands, 4) all of them (both as last taken);
# disp_range: (2,) the half range that decides the next rebuild, as last taken;
# block_status: (threads, 2) each thread's drift status and first bad grain;
# n_profile_steps: (1,); diag: `sim.kernels.status`; stress_sums (layers, N_STRESS_SUMS),
# base_force (2,), dissipation (3,), n_stress_steps (1,): the stress samples
# (`sim.kernels.stress`; zero-size when the scene asks for none);
# part_step: (threads, 2) each thread's largest squared move of a grain along x and along
# y in the last drift; disp_bound: (2,) an upper bound of the displacements' half range
# since the build (the ranges are taken only when it reaches the limit:
# `sim.kernels.integrate.drift_status`) and what the last drift added to it; travel: (1,)
# with mixed precision, the sum of the steps' largest moves since the build, which bounds
# every grain's displacement since (`sim.kernels.partners.MIXED_TRAVEL`; zero-length
# otherwise).
Work = namedtuple("Work", [
    "layer_sums", "band_parts", "band_range", "disp_range", "block_status", "n_profile_steps",
    "diag", "stress_sums", "base_force", "dissipation", "n_stress_steps", "part_step",
    "disp_bound", "travel"])

# Bytes of a cache line (x86-64 and most ARM cores).
CACHE_LINE = 64


def line_aligned_zeros(shape, dtype=np.float64) -> np.ndarray:
    """Zeros in C order whose first element starts a cache line.

    For arrays with one row a thread (the force buffers, ``Split.bufs``): with rows a whole
    number of lines long, no two threads' rows then share a line. numpy's own allocations
    start 16 bytes into a line, so the end of one thread's row and the start of the next
    shared one, which both threads wrote throughout the force pass, so the line went back
    and forth between the cores (the force pass at 2,020 grains on two threads: 20.9 ->
    20.4 us, one process, interleaved)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.zeros(nbytes + CACHE_LINE, np.uint8)
    offset = -raw.ctypes.data % CACHE_LINE
    return raw[offset:offset + nbytes].view(dtype).reshape(shape)


# Grains per block of the kick and drift passes: blocks are what threads share out, and
# each keeps its own layer sums.
GRAIN_BLOCK = 512
# Rows a chunk of the row layout (`Rows`): one vector of 8 doubles on AVX-512 (two on AVX2).
ROW_LANES = 8
# A chunk's slots go through the force buffer ROW_PIECE rows' pairs at a time (a piece:
# ROW_LANES x ROW_PIECE slots, a few KB a row of terms, in the L1 cache).
ROW_PIECE = 32
