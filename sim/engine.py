"""The engine: owns the state and the buffers, picks the kernel variant, explains failures.

``Engine(scene)`` builds the initial configuration (seeded by ``scene.seed``), selects
``advance_frictional`` or ``advance_frictionless`` once, and advances any number of steps
with `advance`. It knows nothing about files: `sim.simulation` drives it and samples it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from datasets import schema
from sim.build import InitialGrains, base_positions, initial_grains
from sim.config import Scene, stability_dt_limit
from sim.kernels import contact
from sim.kernels import status as st
from sim.kernels.advance import advance, contact_forces
from sim.kernels.integrate import (BAND_WINDOW, LAYER_AREA, LAYER_COUNT, LAYER_LARGE,
                                   LAYER_OMEGA, LAYER_VX, N_LAYER_SUMS, n_grain_blocks,
                                   store_bands)
from sim.kernels import rows as rows_layout
from sim.kernels.forces import buffer_size
from sim.kernels.layout import (ROW_LANES, Cells, Grains, Pairs, Params, Rows, Serial, Split, Work,
                               line_aligned_zeros)
from sim.kernels.neighbors import build_pairs, cell_width
from sim.kernels.observe import max_overlap, surface_height
from sim.kernels.parallel import build_pairs_parallel
from sim.kernels.stress import (C_XX, C_XY, C_YX, C_YY, K_M, K_MVX, K_MVXVX, K_MVXVY, K_MVY,
                                K_MVYVY, N_STRESS_SUMS, elastic_energy)
from sim.state import State, allocate_state

# A grain may move at most this fraction of its radius in one step; beyond it the contact
# forces are no longer resolved and the run is stopped (status TOO_FAST).
MAX_STEP_FRACTION = 0.2
# Two grains may overlap by at most this fraction of their contact distance R_i + R_j
# (status DEEP_OVERLAP). At r = r_c / 2 the LJ wall is ~1e3 times stiffer than at contact
# (dt = 1e-3 is then at the leapfrog's stability edge for unit grains); the paper's base case
# peaks near 0.27 (the weight of a 30-grain column), g = 1000 on a 10-grain layer near 0.45.
MAX_OVERLAP = 0.5
# Grain indices held in arrays (pair list, cell items) are unsigned: Numba then drops the
# negative-index wraparound test on every array access they index (measured: force loop
# 9.55 -> 8.0 ns a pair). 32 bits hold any chute this machine can run.
INDEX = np.uint32
# Columns for the free-surface height (see datasets.schema: surface_height).
SURFACE_COLUMN_WIDTH = 2.0
# Threads beyond this share nothing more out (a grain's slab marks are bits of a uint64).
MAX_THREADS = 64
_EMPTY = np.zeros(0)  # the angular arrays of a scene without rotation (never touched)


class UnstableRunError(RuntimeError):
    """The integration went unphysical; the message names the step, the grain and a cure."""

    def __init__(self, message: str, *, step: int, grain: int, status: int):
        super().__init__(message)
        self.step, self.grain, self.status = step, grain, status


class Engine:
    """Advance one scene. Attributes: ``state``, ``step`` (since the start), ``scene``.

    ``grains`` (positions, velocities, spins, diameters and species of every grain, e.g.
    a record of another run) replaces the scene's own placement; they are taken with the
    overlaps they have (only the engine's bound on deep overlaps applies)."""

    def __init__(self, scene: Scene, *, rng: np.random.Generator | None = None,
                 grains: InitialGrains | None = None):
        self.scene = scene
        self.rng = rng if rng is not None else np.random.default_rng(scene.seed)
        self.rotating = scene.rotating
        ch = scene.chute
        grains = grains if grains is not None else initial_grains(scene, self.rng)
        self.base_x = base_positions(scene)
        self.state: State = allocate_state(grains, self.base_x, ch.base_diameter, ch.length,
                                           self.rotating)
        self.species = grains.species
        self.step = 0
        self.tilt_step: int | None = None
        self.rebuilds = 0
        self._diag = np.zeros(st.DIAG_SIZE, dtype=np.int64)
        self._deep2 = (1.0 - MAX_OVERLAP) ** 2
        n = self.state.n
        self.max_radius = float(self.state.radius.max())
        self.small_radius = self._small_class_radius()
        n_cols, rows = self._cell_grid()
        self._cell_of = np.zeros(n, INDEX)
        self._cell_items = np.zeros(n, INDEX)
        self._cell_start = np.zeros(rows * n_cols + 1, np.int64)
        self._cell_fill = np.zeros(rows * n_cols + 1, np.int64)
        self.law_name = getattr(scene.contact, "law", "lj")
        self._mixed = scene.contact.precision == "mixed"
        variant = contact.variant(self._law())
        self._n_terms, self._n_sums = variant.n_terms, variant.n_sums
        self._defer_grain = np.zeros(0, INDEX)
        n_chunks = rows_layout.n_chunks(self.state.n_mobile)
        self._row_start = np.zeros(n_chunks + 1, np.int64)
        self._row_grain = np.zeros(n_chunks * ROW_LANES, INDEX)
        self._row_load, self._row_place = np.zeros(n, np.int64), np.zeros(n, np.int64)
        self._chunk_flags = np.zeros(n_chunks, np.uint8)  # chunks touching shared grains (threads)
        self._grow_pairs(4 * n)
        self._n_pairs = np.zeros(1, np.int64)
        self._x_ref = np.zeros(self.state.n_mobile)
        self._y_ref = np.zeros(self.state.n_mobile)
        self._band_ref = np.zeros(self.state.n_mobile, np.int32)
        self._disp_range = np.zeros(2)  # half range of displacements since the build
        # height bands of the rebuild criterion (sim.kernels.integrate.rebuild_range): the
        # largest contact distance + 2 skins in BAND_WINDOW - 1 bands; "global" is one band
        band_h = ((2.0 * float(self.state.radius.max()) + 2.0 * scene.neighbor.skin)
                  / (BAND_WINDOW - 1))
        local = scene.neighbor.rebuild_criterion == "local"
        self._inv_band_h = 1.0 / band_h if local else 0.0
        n_bands = int(math.ceil(ch.height / band_h)) + 1 if local else 1
        self._band_range = np.zeros((n_bands, 4))
        n_blocks = n_grain_blocks(self.state.n_mobile)  # sim.kernels.integrate
        # each grain block's grains in band order, with their reference positions (set with
        # the bands at each build: integrate.store_bands; not in checkpoints, which hold
        # what they are made from)
        m = self.state.n_mobile
        self._band_grain = np.zeros(m, INDEX)
        self._band_start = np.zeros((n_blocks, n_bands + 1), np.int64)
        self._band_x_ref, self._band_y_ref = np.zeros(m), np.zeros(m)
        parts = max(min(int(scene.parallel.threads), MAX_THREADS), 1)
        self._band_parts = np.zeros((parts, n_bands, 4))  # one a thread
        self._block_status = np.zeros((parts, 2), np.int64)
        self._part_step = np.zeros((parts, 2))  # each thread's largest moves in the drift
        # a bound on the half range since the build (+inf: the next drift takes the ranges)
        # and what the last drift added to it (sim.kernels.integrate.drift_status)
        self._disp_bound = np.array([np.inf, 0.0])
        self._grain_area = np.pi * self.state.radius ** 2  # for the area-fraction profile
        # contact.precision = "mixed": the positions at the build and the packed float32
        # displacements and damping velocities the row pass reads (sim.kernels.partners)
        n_all = self.state.n if self._mixed else 0
        self._x_build, self._y_build = np.zeros(n_all), np.zeros(n_all)
        self._pxy, self._pvd = np.zeros(n_all, np.uint64), np.zeros(n_all, np.uint64)
        # ... and the bound on the displacements since the build that keeps them small
        self._travel = np.zeros(1 if self._mixed else 0)
        # velocities the damping forces see (sim.kernels.integrate); 0 for base disks
        self._predict = scene.protocol.damping_velocity == "predicted"
        if self._predict:
            self._vdx = self.state.vx.copy()
            self._vdy = self.state.vy.copy()
            self._wd = self.state.omega.copy() if self.rotating else None
        else:  # half_step damps with v itself: the same arrays, no copy to keep up to date
            self._vdx, self._vdy, self._wd = self.state.vx, self.state.vy, self.state.omega
        # layer profile accumulators: one row of sums a layer (sim.kernels.integrate.LAYER_*)
        # for each block of grains, summed over the blocks when taken
        self.n_layers = max(int(math.ceil(ch.height / scene.output.layer_width)), 1)
        self._layer_sums = np.zeros((n_blocks, self.n_layers, N_LAYER_SUMS))
        self._profile_steps = np.zeros(1, np.int64)
        self.accumulate_profiles = True
        # stress samples (sim.kernels.stress), only where the scene asks for them
        self.samples_stress = bool(scene.output.stress)
        self._stress_sums = np.zeros((self.n_layers if self.samples_stress else 0,
                                      N_STRESS_SUMS))
        self._base_force = np.zeros(2)
        self._dissipation = np.zeros(3)  # power summed over the samples (sim.kernels.stress)
        self._stress_steps = np.zeros(1, np.int64)
        self._setup_parallel(scene.parallel.threads)
        # Storage order: the mobile grains are re-sorted into cell order every
        # neighbor.sort_interval steps (see _sort_grains); grain_order[k] is the grain id
        # (the index in the dataset) of storage slot k.
        self.grain_order = np.arange(self.state.n_mobile, dtype=np.int64)
        self.set_gravity(tilted=scene.protocol.settle_steps == 0)
        self._rebuild()
        deep = self._evaluate_forces()
        if deep >= 0:  # the initial positions overlap beyond the bound
            self._diag[st.DIAG_GRAIN] = self._pair_i[deep]
            self._diag[st.DIAG_PARTNER] = self._pair_j[deep]
            self._diag[st.DIAG_STEP] = 0
            self._raise_unstable(st.DEEP_OVERLAP)

    def _setup_parallel(self, threads: int) -> None:
        """The division of work among threads (sim.kernels.parallel; the result does not
        depend on it): cell-column slabs for the pair search and the forces, the grain
        blocks for the kicks and the drift. One thread: the serial passes."""
        t = max(min(int(threads), MAX_THREADS), 1)
        self.n_threads = threads
        self.parallel = t > 1
        n_cols = self._cell_grid()[0]
        self._slab_col = np.zeros(t + 1, np.int64)
        self._slab_pair = np.zeros(t + 1, np.int64)
        self._col_pair = np.zeros(n_cols + 1, np.int64)
        self._defer_base = np.zeros(t + 1, np.int64)
        self._split_part = np.zeros(t + 1, np.int64)
        self._grain_touch = np.zeros((t, self.state.n) if self.parallel else (0, 0), np.uint8)
        self._grain_mask = np.zeros(self.state.n if self.parallel else 0, np.uint8)
        # one row a thread, each on lines of its own (layout.line_aligned_zeros)
        self._bufs = line_aligned_zeros((t, buffer_size(self._n_terms, self._n_sums)))
        self._deep_out = np.zeros(t, np.int64)
        if self.parallel:
            self._grow_defer(self.state.n)
            numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))

    def _small_class_radius(self) -> float:
        """Radius bound of the neighbour list's small class (see build_pairs): the small
        species and the base disks, unless the chute is too short for the big grains'
        stencil, in which case everything is one class."""
        s, sc = self.state, self.scene
        small = np.concatenate([s.radius[: s.n_mobile][self.species == 0], s.radius[s.n_mobile:]])
        r_s = float(small.max()) if small.size else self.max_radius
        skin, L = sc.neighbor.skin, sc.chute.length
        n_cols = int(round(L / cell_width(L, skin, r_s)))
        span = int(np.ceil((2 * self.max_radius + skin) / cell_width(L, skin, r_s)))
        if r_s < self.max_radius and n_cols < 2 * span + 1:
            r_s = self.max_radius
        reach = 2 * r_s + skin
        if int(L / reach) < 3:  # validate_scene prevents it; the half stencil relies on it
            raise ValueError(f"chute.length = {L:g} must be at least 3 x {reach:g} "
                             "(largest diameter + neighbor.skin)")
        return r_s

    # --- gravity and time ---------------------------------------------------------------
    def set_gravity(self, *, tilted: bool) -> None:
        pr = self.scene.protocol
        g = pr.g if pr.gravity else 0.0
        beta = math.radians(pr.beta_deg) if tilted else 0.0
        self.gx, self.gy = g * math.sin(beta), -g * math.cos(beta)

    def tilt(self) -> None:
        """Rotate gravity to the chute angle; t = 0 and downstream distance 0 start here."""
        self.set_gravity(tilted=True)
        self.tilt_step = self.step

    @property
    def time(self) -> float:
        """Time since the tilt (negative while settling)."""
        ref = self.tilt_step if self.tilt_step is not None else self.scene.protocol.settle_steps
        return (self.step - ref) * self.scene.protocol.dt

    # --- stepping -----------------------------------------------------------------------
    def _rebuild(self) -> None:
        law, g, pairs, rows, cells, split, p = (self._law(), self._grains(), self._pairs(),
                                                self._rows(), self._cells(), self._split(),
                                                self._params())
        while True:
            # the threaded passes need the list in slabs, which their build records
            n = (build_pairs_parallel(law, g, pairs, rows, cells, split, p) if self.parallel
                 else build_pairs(law, g, pairs, rows, cells, p, split.col_pair))
            defer = int(self._defer_base[-1])
            if n <= self._pair_i.size and defer <= self._defer_grain.size:
                break
            if n > self._pair_i.size:
                self._grow_pairs(n)
            if defer > self._defer_grain.size:
                self._grow_defer(defer)
            pairs, rows, split = self._pairs(), self._rows(), self._split()
        self._n_pairs[0] = n
        s = self.state
        m = s.n_mobile
        self._x_ref[:] = s.x[:m] + s.image_x[:m] * self.scene.chute.length
        self._y_ref[:] = s.y[:m]
        store_bands(g, self._inv_band_h, self._band_range.shape[0] - 1)
        self._disp_range[:] = 0.0
        self._disp_bound[0] = 0.0
        self._travel[:] = 0.0
        self.rebuilds += 1

    def _sort_grains(self) -> None:
        """Put the mobile grains in memory in the order of their neighbour cells (column by
        column), so that a grain's partners sit close to it in every array: the force loop
        then runs from cache instead of memory on long chutes. Permutes every per-grain
        array in place (aliases such as the half-step damping velocities stay aliases) and
        rebuilds the pair list for the new indices. Deterministic: the order is that of the
        counting sort in build_pairs."""
        s = self.state
        m = s.n_mobile
        self._rebuild()  # wraps x and fills _cell_items in cell order
        items = self._cell_items
        perm = items[items < m].astype(np.int64)
        if np.array_equal(perm, np.arange(m)):
            return
        seen = set()
        for obj, names in ((s, self._STATE_PER_GRAIN), (self, self._ENGINE_PER_GRAIN)):
            for name in names:
                value = getattr(obj, name)
                if value is not None and id(value) not in seen:
                    seen.add(id(value))
                    value[:m] = value[:m][perm]
        self.grain_order[:] = self.grain_order[perm]
        self._rebuild()

    # Every per-grain array in storage order (a test checks that a sorted run follows the
    # unsorted one, which fails if an array is missing here). species stays in grain-id order.
    _STATE_PER_GRAIN = ("x", "y", "vx", "vy", "fx", "fy", "image_x", "radius", "inv_mass",
                        "is_large", "omega", "torque", "inv_inertia")
    _ENGINE_PER_GRAIN = ("_grain_area", "_vdx", "_vdy", "_wd", "_x_ref", "_y_ref",
                         "_band_ref")

    def in_grain_order(self, values: np.ndarray) -> np.ndarray:
        """A per-grain array of the storage (mobile part) in grain-id order (a new array)."""
        out = np.empty(self.state.n_mobile, dtype=values.dtype)
        out[self.grain_order] = values[: self.state.n_mobile]
        return out

    def grain_id(self, index: int) -> int:
        """The grain id (dataset index) of a storage index; base disks keep theirs."""
        return int(self.grain_order[index]) if 0 <= index < self.state.n_mobile else int(index)

    def _grow_pairs(self, needed: int) -> None:
        cap = int(needed * 1.5) + 64
        self._pair_i = np.zeros(cap, INDEX)
        self._pair_j = np.zeros(cap, INDEX)
        # per-pair constants of the force loop (sim.kernels.forces): the geometry's, then
        # the contact law's own (one row each)
        self._pair_shift, self._pair_rc2, self._pair_frac = (np.zeros(cap) for _ in range(3))
        self._pair_law = np.zeros((contact.n_constants(self.law_name), cap))
        # the same pairs as rows of grains, for the force loop (sim.kernels.rows)
        slots = rows_layout.capacity(cap, self.state.n_mobile)
        self._row_j, self._row_pair = np.zeros(slots, INDEX), np.zeros(slots, INDEX)
        self._row_shift, self._row_rc2, self._row_frac = (np.zeros(slots) for _ in range(3))
        self._row_law = np.zeros((contact.n_constants(self.law_name), slots))
        self._row_flip, self._row_rank = np.zeros(cap, np.bool_), np.zeros(cap, INDEX)
        mixed_slots = slots if self._mixed else 0
        self._row_base_dx, self._row_base_dy = np.zeros(mixed_slots), np.zeros(mixed_slots)

    def _grow_defer(self, needed: int) -> None:
        cap = int(needed * 1.5) + 64
        self._defer_grain = np.zeros(cap, INDEX)
        self._defer = np.zeros(self._n_sums * cap)

    # --- the kernels' structures (sim.kernels.layout), built from the arrays above -------
    def _law(self):
        return contact.parameters(self.law_name, self.scene.contact, self.rotating)

    def _grains(self) -> Grains:
        s, rot = self.state, self.rotating
        return Grains(s.x, s.y, s.vx, s.vy, s.omega if rot else _EMPTY, s.fx, s.fy,
                      s.torque if rot else _EMPTY, self._vdx, self._vdy,
                      self._wd if rot else _EMPTY, s.image_x, self._x_ref, self._y_ref,
                      self._band_ref, self._band_grain, self._band_start, self._band_x_ref,
                      self._band_y_ref, s.radius, s.inv_mass, s.inv_inertia if rot else _EMPTY,
                      s.is_large, self._grain_area, self._x_build, self._y_build, self._pxy,
                      self._pvd, s.n_mobile)

    def _pairs(self) -> Pairs:
        return Pairs(self._pair_i, self._pair_j, self._pair_shift, self._pair_rc2,
                     self._pair_frac, self._pair_law, self._n_pairs)

    def _rows(self) -> Rows:
        return Rows(self._row_start, self._row_grain, self._row_j, self._row_shift, self._row_rc2,
                    self._row_frac, self._row_law, self._row_pair, self._row_flip, self._row_rank,
                    self._row_load, self._row_place, self._row_base_dx, self._row_base_dy)

    def _cells(self) -> Cells:
        return Cells(self._cell_of, self._cell_start, self._cell_fill, self._cell_items)

    def _split(self) -> Split | Serial:
        return (Split if self.parallel else Serial)(
                     self._slab_col.size - 1, self._slab_col, self._slab_pair, self._col_pair,
                     self._split_part, self._grain_touch, self._grain_mask, self._chunk_flags,
                     self._defer if self.parallel else _EMPTY, self._defer_base,
                     self._defer_grain, self._bufs,
                     self._deep_out)

    def _params(self) -> Params:
        sc = self.scene
        ch, o, pr = sc.chute, sc.output, sc.protocol
        return Params(float(ch.length), float(ch.height), bool(ch.top_wall), bool(ch.base),
                      float(self.gx), float(self.gy), float(pr.dt), float(sc.neighbor.skin),
                      self.small_radius, self.max_radius, MAX_STEP_FRACTION, self._deep2,
                      self._predict, float(self._inv_band_h), 1.0 / o.layer_width,
                      self.n_layers if self.accumulate_profiles else 0, int(o.profile_stride),
                      int(o.stress_stride) if self.samples_stress and self.accumulate_profiles
                      else 0)

    def _work(self) -> Work:
        return Work(self._layer_sums, self._band_parts, self._band_range, self._disp_range,
                    self._block_status, self._profile_steps, self._diag, self._stress_sums,
                    self._base_force, self._dissipation, self._stress_steps, self._part_step,
                    self._disp_bound, self._travel)

    @property
    def _pair_arrays(self):
        return (self._pair_i, self._pair_j, self._pair_shift, self._pair_rc2, self._pair_frac,
                *self._pair_law)

    def _evaluate_forces(self) -> int:
        return contact_forces(self._law(), self._grains(), self._rows(), self._split(),
                              self._deep2)

    def advance(self, n_steps: int) -> None:
        """Advance ``n_steps`` steps; raises UnstableRunError at the first bad step.

        Every ``neighbor.sort_interval`` steps (counted from step 0, so a resumed run sorts
        where the uninterrupted one did) the grains are first re-sorted into cell order.
        """
        every = self.scene.neighbor.sort_interval
        left = int(n_steps)
        while left > 0:
            chunk = left
            if every:
                if self.step % every == 0:
                    self._sort_grains()
                chunk = min(left, every - self.step % every)
            self._advance_unsorted(chunk)
            left -= chunk

    def _advance_unsorted(self, n_steps: int) -> None:
        resume = False
        left = int(n_steps)
        while left > 0 or resume:
            status, done = self._call_kernel(left, resume)
            self.step += done
            left -= done
            resume = False
            if status == st.OK:
                continue
            if status == st.PAIR_OVERFLOW:
                if self._diag[st.DIAG_PAIRS_NEEDED] > self._pair_i.size:
                    self._grow_pairs(int(self._diag[st.DIAG_PAIRS_NEEDED]))
                if self._diag[st.DIAG_DEFER_NEEDED] > self._defer_grain.size:
                    self._grow_defer(int(self._diag[st.DIAG_DEFER_NEEDED]))
                resume = True  # the interrupted step continues from its rebuild
                continue
            self._raise_unstable(status)

    def _call_kernel(self, n_steps: int, resume: bool):
        self._diag[st.DIAG_REBUILDS] = 0
        if self.parallel:
            numba.set_num_threads(min(self.n_threads, numba.config.NUMBA_NUM_THREADS))
        status, done = advance(self._law(), self._grains(), self._pairs(), self._rows(),
                               self._cells(), self._split(), self._params(), self._work(),
                               self.step, int(n_steps), bool(resume))
        self.rebuilds += int(self._diag[st.DIAG_REBUILDS])
        return status, done

    def _raise_unstable(self, status: int) -> None:
        s, pr = self.state, self.scene.protocol
        grain = int(self._diag[st.DIAG_GRAIN])  # storage index here; messages name grain ids
        gid = self.grain_id(grain)
        step = int(self._diag[st.DIAG_STEP])
        t = (step - (self.tilt_step if self.tilt_step is not None else pr.settle_steps)) * pr.dt
        where = f"at t = {t:.6g} (step {step})"
        d = 2 * s.radius[grain] if 0 <= grain < s.n else float("nan")
        dt_max, why = stability_dt_limit(self.scene)
        over = pr.dt > dt_max
        dt_cure = (f"protocol.dt = {pr.dt:g} is {pr.dt / dt_max:.3g} x the estimated stability "
                   f"limit {dt_max:.3g} (set by {why}): use dt <= {dt_max:.3g}" if over else
                   f"reduce protocol.dt (now {pr.dt:g}, estimated limit {dt_max:.3g})")
        soften = (f"lower protocol.g (now {pr.g:g}) or protocol.beta_deg (now {pr.beta_deg:g})")
        if status & st.NONFINITE:
            what = f"grain {gid} (d = {d:g}) got a non-finite position or velocity {where}"
            cure = f"{dt_cure}; check the initial overlaps"
        elif status & st.TOO_FAST:
            speed = math.hypot(s.vx[grain], s.vy[grain])
            need = MAX_STEP_FRACTION * 0.5 * d / speed if speed > 0 else float("nan")
            what = (f"grain {gid} (d = {d:g}) moved {speed * pr.dt / d:.3g} d in one step "
                    f"(speed {speed:.4g}) {where}; the limit is {MAX_STEP_FRACTION / 2:g} d")
            cure = (f"{dt_cure}; at this speed a step must be below {need:.3g}; if the flow "
                    f"runs away (a steep slope or strong gravity), {soften}")
        elif status & st.BELOW_BASE:
            what = (f"grain {gid} (d = {d:g}) passed through the base (y = {s.y[grain]:.4g}) "
                    f"{where}")
            cure = (f"{dt_cure}; or {soften}, or start the grains above the base disks "
                    f"(y >= {0.5 * (d + self.scene.chute.base_diameter):.3g} clears them)")
        elif status & st.DEEP_OVERLAP:
            other = int(self._diag[st.DIAG_PARTNER])
            ov = self._pair_overlap(grain, other)
            kind = "base disk" if other >= s.n_mobile else "grain"
            d_o = 2 * s.radius[other]
            what = (f"grain {gid} (d = {d:g}) and {kind} {self.grain_id(other)} (d = {d_o:g}) overlap by "
                    f"{ov:.3g} of their contact distance {where}; the bound is {MAX_OVERLAP:g}")
            cure = (f"if it is in the initial positions, separate them; else {dt_cure}, or "
                    f"{soften} (the weight of a deep layer presses grains together)")
        else:
            what = f"kernel status {status} {where}"
            cure = dt_cure
        raise UnstableRunError(f"unstable run: {what}. Cure: {cure}.", step=step, grain=gid,
                               status=status)

    def _pair_overlap(self, i: int, j: int) -> float:
        s, L = self.state, self.scene.chute.length
        dx = s.x[i] - s.x[j]
        dx -= L * math.floor(dx / L + 0.5)
        rc = s.radius[i] + s.radius[j]
        return (rc - math.hypot(dx, s.y[i] - s.y[j])) / rc

    # --- observers ----------------------------------------------------------------------
    def take_profiles(self) -> dict[str, np.ndarray]:
        """Layer means accumulated since the last call (NaN where empty); resets the sums."""
        n = int(self._profile_steps[0])
        sums = self._layer_sums.sum(axis=0)  # over the grain blocks, in block order
        count = sums[:, LAYER_COUNT]
        with np.errstate(invalid="ignore", divide="ignore"):
            out = {
                "profile_steps": n,
                "vx_layer": sums[:, LAYER_VX] / count,
                "count_layer": count / n if n else np.full(self.n_layers, np.nan),
                "count_large_layer": sums[:, LAYER_LARGE] / n if n else np.full(self.n_layers, np.nan),
                "area_fraction_layer": (sums[:, LAYER_AREA] / (n * self.scene.output.layer_width
                                                               * self.scene.chute.length)
                                        if n else np.full(self.n_layers, np.nan)),
            }
            if self.rotating:
                out["omega_layer"] = sums[:, LAYER_OMEGA] / count
        self._layer_sums[:] = 0.0
        self._profile_steps[0] = 0
        return out

    def take_stress(self) -> dict[str, np.ndarray | float | int]:
        """Layer stresses and the base traction from the samples since the last call (NaN
        where there are none; a layer without grains has zero kinetic stress); resets the
        sums. Cauchy stress, tension positive, sigma_ab the force along b per unit length
        on a plane whose normal is a (so sigma_yx is the shear stress on a horizontal plane,
        and -sigma_yy the normal pressure on it); reduced units, force per unit length."""
        n = int(self._stress_steps[0])
        energies = self.energies()
        if not n:
            nan = np.full(self.n_layers, np.nan)
            out = {name: nan for name in schema.STRESS_LAYER_VARIABLES}
            out.update({name: math.nan for name in schema.DISSIPATION_VARIABLES})
            out.update(stress_steps=0, base_traction_x=math.nan, base_traction_y=math.nan,
                       **energies)
            return out
        s = self._stress_sums / n
        area = self.scene.output.layer_width * self.scene.chute.length
        m = s[:, K_M]
        with np.errstate(invalid="ignore", divide="ignore"):
            # fluctuations about the interval's mass-weighted layer mean velocity
            mean_vx = np.where(m > 0, s[:, K_MVX] / m, 0.0)
            mean_vy = np.where(m > 0, s[:, K_MVY] / m, 0.0)
        kxx = -(s[:, K_MVXVX] - m * mean_vx * mean_vx) / area
        kyy = -(s[:, K_MVYVY] - m * mean_vy * mean_vy) / area
        kxy = -(s[:, K_MVXVY] - m * mean_vx * mean_vy) / area
        out = {
            "stress_steps": n,
            "stress_xx_layer": kxx - s[:, C_XX] / area,
            "stress_xy_layer": kxy - s[:, C_XY] / area,
            "stress_yx_layer": kxy - s[:, C_YX] / area,
            "stress_yy_layer": kyy - s[:, C_YY] / area,
            "kinetic_stress_xx_layer": kxx,
            "kinetic_stress_xy_layer": kxy,
            "kinetic_stress_yy_layer": kyy,
            # force of the grains on the base, per unit length of chute
            "base_traction_x": float(self._base_force[0] / n / self.scene.chute.length),
            "base_traction_y": float(self._base_force[1] / n / self.scene.chute.length),
            **energies,
        }
        # energy dissipated over the interval: each sample's power stands for stride steps
        per_sample = self.scene.output.stress_stride * self.scene.protocol.dt
        for k, name in enumerate(schema.DISSIPATION_VARIABLES):
            out[name] = float(self._dissipation[k] * per_sample)
        self._stress_sums[:] = 0.0
        self._base_force[:] = 0.0
        self._dissipation[:] = 0.0
        self._stress_steps[0] = 0
        return out

    def energies(self) -> dict[str, float]:
        """The contacts' elastic energy and the grains' potential energy in the current
        gravity, -sum m g . r with r unwrapped, at the current positions."""
        s = self.state
        m = s.n_mobile
        x = self._unwrapped_x_stored()
        potential = -float((s.mass[:m] * (self.gx * x + self.gy * s.y[:m])).sum())
        return {"elastic_energy": float(elastic_energy(self._law(), self._grains(),
                                                       self._pairs())),
                "gravity_potential_energy": potential}

    def _unwrapped_x_stored(self) -> np.ndarray:
        """Unwrapped x of the mobile grains, in storage order."""
        s = self.state
        m = s.n_mobile
        return s.x[:m] + s.image_x[:m] * self.scene.chute.length

    def unwrapped_x(self) -> np.ndarray:
        """Unwrapped x of the mobile grains, in grain-id order."""
        return self.in_grain_order(self._unwrapped_x_stored())

    def max_overlap(self) -> float:
        s = self.state
        return float(max_overlap(s.x, s.y, s.radius, self._pair_i, self._pair_j,
                                 self._n_pairs[0], self.scene.chute.length))

    def surface_height(self) -> float:
        s = self.state
        return float(surface_height(s.x, s.y, s.radius, s.n_mobile, self.scene.chute.length,
                                    SURFACE_COLUMN_WIDTH))

    # --- checkpoints (sim.checkpoint writes them to disk) -------------------------------
    # Everything of plain data is captured generically (every array and scalar attribute
    # of the engine and of its state), so a buffer added later is checkpointed too. The
    # pair list is restored as it was, order and capacity included: forces are summed in
    # list order, and a different capacity would change when a rebuild overflows.
    # the arrays _grow_pairs and _grow_defer replace by larger ones as a run needs
    _GROWN_BUFFERS = frozenset({
        "_pair_i", "_pair_j", "_pair_shift", "_pair_rc2", "_pair_frac", "_pair_law", "_row_j",
        "_row_pair", "_row_shift", "_row_rc2", "_row_frac", "_row_law", "_row_flip",
        "_row_rank", "_defer_grain", "_defer", "_row_base_dx", "_row_base_dy"})
    # scratch of the pair-list build: their sizes follow the grid the grains' radii give
    # (an engine made from another run's state may size them otherwise), and the build
    # adapts to any size that holds the grid's columns; a restore makes sure they do
    _BUILD_SCRATCH = frozenset({"_cell_start", "_cell_fill", "_col_pair"})
    # (the bound of the displacements' half range is not kept either: a restore sets it to
    # +inf, so the next drift takes the ranges, and the run goes on as it would have)
    # (nor the packed partner data of mixed precision: the drift that opens the next call
    # writes them from the restored state, sim.kernels.partners)
    # (nor whether the scene is in mixed precision: the scene says it, and the shapes of
    # mixed precision's arrays refuse a checkpoint of the other kind; older checkpoints have
    # no such value)
    _CHECKPOINT_SKIP = frozenset({"scene", "rng", "state", "_band_grain", "_band_start",
                                  "_band_x_ref", "_band_y_ref", "_part_step", "_disp_bound",
                                  "_pxy", "_pvd", "_mixed"})
    # values the scene alone fixes when the engine is made (never changed after): a
    # checkpoint with others is of another scene, whose arrays this engine would read by its
    # own rules (e.g. another skin's bands, or damping velocities of another kind, in arrays
    # of the same sizes); restoring it would put its values in place of the scene's. (The
    # radius bounds are not among them: they follow the grains, which the checkpoint brings.)
    _SCENE_SCALARS = frozenset({
        "engine.rotating", "engine._deep2", "engine.law_name", "engine._n_terms",
        "engine._n_sums", "engine._inv_band_h", "engine._predict", "engine.n_layers",
        "engine.samples_stress", "engine.n_threads", "engine.parallel"})

    def _cell_grid(self) -> tuple[int, int]:
        """(cell columns, cell rows to allocate) of the pair search's grid: the columns
        follow the skin and the small grains' radius (`sim.kernels.neighbors.cell_width`);
        the rows hold twice the grains' mean column height (the build clamps into the rows
        it has, which keeps the list exact) and the height up to the top wall."""
        ch = self.scene.chute
        cell_w = cell_width(ch.length, self.scene.neighbor.skin, self.small_radius)
        n_cols = int(round(ch.length / cell_w))
        rows = max(64, 2 * self.state.n // n_cols + 8)
        if ch.top_wall:
            rows = max(rows, int(ch.height / cell_w) + 8)
        return n_cols, rows

    def _fit_build_scratch(self) -> None:
        """Cell and column scratch at least as large as this engine's grid needs (restored
        arrays of a coarser grid would let the pair search write past them)."""
        n_cols, rows = self._cell_grid()
        if self._col_pair.size < n_cols + 1:
            self._col_pair = np.zeros(n_cols + 1, np.int64)
        cells = rows * n_cols + 1
        if self._cell_start.size < cells:
            self._cell_start = np.zeros(cells, np.int64)
            self._cell_fill = np.zeros(cells, np.int64)

    def _checkpoint_parts(self):
        yield "engine.", self
        yield "state.", self.state

    def checkpoint_state(self) -> tuple[dict[str, np.ndarray], dict]:
        """The complete dynamic state: ``(arrays, scalars)``, both keyed ``"engine.<attr>"``
        or ``"state.<attr>"``; ``scalars`` (JSON-able) also holds the generator's state under
        ``"rng"``. Arrays are copies. `restore_state` of the result into an engine of the
        same scene continues bit for bit as this one would."""
        arrays: dict[str, np.ndarray] = {}
        scalars: dict = {}
        for prefix, obj in self._checkpoint_parts():
            for name, value in vars(obj).items():
                if prefix == "engine." and name in self._CHECKPOINT_SKIP:
                    continue
                if isinstance(value, np.ndarray):
                    arrays[prefix + name] = value.copy()
                elif value is None or isinstance(value, (bool, int, float, str, np.generic)):
                    scalars[prefix + name] = value.item() if isinstance(value, np.generic) else value
        scalars["rng"] = self.rng.bit_generator.state
        return arrays, scalars

    # what the rebuild criterion's bands are made of: the band height, and the displacement
    # ranges, which the drift of every step computes afresh from the displacements since
    # the build (each grain's band follows from its reference height: store_bands)
    _BAND_LAYOUT = frozenset({"engine._inv_band_h", "engine._band_range", "engine._band_parts"})

    def restore_state(self, arrays: dict[str, np.ndarray], scalars: dict, *,
                      same_scene: bool = False) -> None:
        """Put back a `checkpoint_state`; ValueError if it does not fit this engine (another
        scene or another software version).

        ``same_scene``: the caller knows the checkpoint is of this engine's scene (a resumed
        run, whose scene comes from the checkpoint). Then bands of another height (software
        that cut the flow into other bands) are not refused: this engine's bands are taken,
        each grain's band recomputed from its reference height, and the displacement
        ranges left to the next drift, which computes them from the restored positions."""
        have_arrays, have_scalars = self.checkpoint_state()
        if same_scene:  # this engine's own bands (for this software, the checkpoint's)
            arrays, scalars = dict(arrays), dict(scalars)
            for k in self._BAND_LAYOUT:
                if k in have_arrays:
                    arrays[k] = have_arrays[k]
                else:
                    scalars[k] = have_scalars[k]
        problems = []
        for kind, have, got in (("array", have_arrays, arrays), ("value", have_scalars, scalars)):
            # (an array this engine has empty holds nothing to restore: a scene's unused
            # buffers, e.g. those of mixed precision in double, which older checkpoints lack)
            missing = sorted(k for k in set(have) - set(got)
                             if kind == "value" or have[k].size > 0)
            extra = sorted(set(got) - set(have))
            if missing:
                problems.append(f"lacks the {kind}s {missing}")
            if extra:
                problems.append(f"has unknown {kind}s {extra}")
        for key, value in arrays.items():
            if key in have_arrays and value.dtype != have_arrays[key].dtype:
                problems.append(f"{key} has dtype {value.dtype}, expected {have_arrays[key].dtype}")
            # only the buffers the engine grows may come in another size: any other array
            # is sized by the scene (cells by the skin, per-grain arrays by the grains), and
            # one of another size would let the kernels write past it
            elif (key in have_arrays and value.shape != have_arrays[key].shape
                  and key.split(".", 1)[1] not in self._GROWN_BUFFERS | self._BUILD_SCRATCH):
                problems.append(f"{key} has shape {value.shape}, expected "
                                f"{have_arrays[key].shape}")
        for key in sorted(self._SCENE_SCALARS & set(scalars) & set(have_scalars)):
            if scalars[key] != have_scalars[key]:
                problems.append(f"{key} is {scalars[key]!r}, this scene's is "
                                f"{have_scalars[key]!r}")
        if problems:
            raise ValueError("the checkpoint does not fit this engine (another scene or "
                             "software version?): it " + "; ".join(problems))
        objs = dict(self._checkpoint_parts())
        for key, value in arrays.items():
            prefix, name = key.split(".", 1)
            obj = objs[prefix + "."]
            current = getattr(obj, name)
            if current.shape == value.shape:
                current[...] = value  # in place: whatever holds a reference sees it
            else:
                setattr(obj, name, np.array(value, copy=True))
        for key, value in scalars.items():
            if key == "rng":
                continue
            prefix, name = key.split(".", 1)
            setattr(objs[prefix + "."], name, value)
        self.rng.bit_generator.state = scalars["rng"]
        self._fit_build_scratch()
        self._disp_bound[0] = np.inf
        # the band order, from the restored reference positions and bands (as at the build)
        store_bands(self._grains(), self._inv_band_h, self._band_range.shape[0] - 1)
