"""The engine: owns the state and the buffers, picks the kernel variant, explains failures.

``Engine(scene)`` builds the initial configuration (seeded by ``scene.seed``), selects
``advance_frictional`` or ``advance_frictionless`` once, and advances any number of steps
with `advance`. It knows nothing about files: `sim.simulation` drives it and samples it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from sim.build import InitialGrains, base_positions, initial_grains
from sim.config import Scene, stability_dt_limit
from sim.kernels import status as st
from sim.kernels.advance import advance_frictional, advance_frictionless
from sim.kernels.integrate import (LAYER_AREA, LAYER_COUNT, LAYER_LARGE, LAYER_OMEGA, LAYER_VX,
                                   N_LAYER_SUMS)
from sim.kernels.forces import contact_forces_frictional, contact_forces_frictionless
from sim.kernels.neighbors import build_pairs, cell_width
from sim.kernels.observe import max_overlap, surface_height
from sim.kernels.parallel import advance_parallel, build_pairs_parallel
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
        cell_w = cell_width(ch.length, scene.neighbor.skin, self.small_radius)
        n_cols = int(round(ch.length / cell_w))
        rows = max(64, 2 * n // n_cols + 8)
        if ch.top_wall:
            rows = max(rows, int(ch.height / cell_w) + 8)
        self._cell_of = np.zeros(n, INDEX)
        self._cell_items = np.zeros(n, INDEX)
        self._cell_start = np.zeros(rows * n_cols + 1, np.int64)
        self._cell_fill = np.zeros(rows * n_cols + 1, np.int64)
        self._grow_pairs(4 * n)
        self._n_pairs = np.zeros(1, np.int64)
        self._x_ref = np.zeros(self.state.n_mobile)
        self._y_ref = np.zeros(self.state.n_mobile)
        self._disp_range = np.zeros(2)  # half range of displacements since the build
        # height bands of the rebuild criterion (sim.kernels.integrate.rebuild_range): at
        # least the largest contact distance + 2 skins high; "global" is a single band
        band_h = 2.0 * float(self.state.radius.max()) + 2.0 * scene.neighbor.skin
        local = scene.neighbor.rebuild_criterion == "local"
        self._inv_band_h = 1.0 / band_h if local else 0.0
        n_bands = int(math.ceil(ch.height / band_h)) + 1 if local else 1
        self._band_range = np.zeros((n_bands, 4))
        self._grain_area = np.pi * self.state.radius ** 2  # for the area-fraction profile
        # velocities the damping forces see (sim.kernels.integrate); 0 for base disks
        self._predict = scene.protocol.damping_velocity == "predicted"
        if self._predict:
            self._vdx = self.state.vx.copy()
            self._vdy = self.state.vy.copy()
            self._wd = self.state.omega.copy() if self.rotating else None
        else:  # half_step damps with v itself: the same arrays, no copy to keep up to date
            self._vdx, self._vdy, self._wd = self.state.vx, self.state.vy, self.state.omega
        # layer profile accumulators
        self.n_layers = max(int(math.ceil(ch.height / scene.output.layer_width)), 1)
        # one row of sums a layer (sim.kernels.integrate.LAYER_*); the named columns are views
        self._layer_sums = np.zeros((self.n_layers, N_LAYER_SUMS))
        self._sum_vx = self._layer_sums[:, LAYER_VX]
        self._sum_omega = self._layer_sums[:, LAYER_OMEGA] if self.rotating else None
        self._count = self._layer_sums[:, LAYER_COUNT]
        self._count_large = self._layer_sums[:, LAYER_LARGE]
        self._area = self._layer_sums[:, LAYER_AREA]
        self._profile_steps = np.zeros(1, np.int64)
        self.accumulate_profiles = True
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
        """More than one thread: the work arrays of sim.kernels.parallel, with n_slabs the
        largest multiple of 3 up to 3 x threads whose slabs are as wide as the pair stencil
        reaches (else the serial kernels)."""
        ch, skin = self.scene.chute, self.scene.neighbor.skin
        cell_w = cell_width(ch.length, skin, self.small_radius)
        n_cols = int(round(ch.length / cell_w))
        reach = (int(math.ceil((2 * self.max_radius + skin) / cell_w))
                 if self.max_radius > self.small_radius else 1)
        k = threads if threads > 1 else 0
        while k and n_cols // (3 * k) < max(reach, 1):
            k -= 1
        self.n_threads = threads
        self.parallel = k > 0
        if not self.parallel:
            return
        self._slab_start = np.zeros(3 * k + 1, np.int64)
        self._deep_out = np.zeros(3 * k, np.int64)
        self._block_status = np.zeros((threads, 2), np.int64)  # one block of grains a thread
        self._band_parts = np.zeros((threads,) + self._band_range.shape)
        self._layer_parts = np.zeros((threads, self.n_layers, N_LAYER_SUMS))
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
        s = self.state
        while True:
            args = (s.x, s.y, s.image_x, s.radius, s.n_mobile, self.scene.chute.length,
                    self.scene.neighbor.skin, self.small_radius, self.max_radius, self._cell_of,
                    self._cell_start, self._cell_fill, self._cell_items, *self._pair_arrays)
            # the parallel kernels need the pair list in slabs, which their build records
            n = (build_pairs_parallel(*args, self._slab_start) if self.parallel
                 else build_pairs(*args))
            if n <= self._pair_i.size:
                break
            self._grow_pairs(n)
        self._n_pairs[0] = n
        m = s.n_mobile
        self._x_ref[:] = s.x[:m] + s.image_x[:m] * self.scene.chute.length
        self._y_ref[:] = s.y[:m]
        self._disp_range[:] = 0.0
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
    _ENGINE_PER_GRAIN = ("_grain_area", "_vdx", "_vdy", "_wd", "_x_ref", "_y_ref")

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
        # per-pair constants of the force loop (see sim.kernels.forces)
        self._pair_shift, self._pair_rc2, self._pair_sig2, self._pair_frac = (
            np.zeros(cap) for _ in range(4))

    @property
    def _pair_arrays(self):
        return (self._pair_i, self._pair_j, self._pair_shift, self._pair_rc2, self._pair_sig2,
                self._pair_frac)

    def _evaluate_forces(self) -> int:
        s, c = self.state, self.scene.contact
        args = (s.x, s.y, s.vx, s.vy)
        p = self._pair_arrays
        n = self._n_pairs[0]
        if self.rotating:
            return contact_forces_frictional(*args, s.omega, p[0], p[1], n, *p[2:], c.gamma_n,
                                             c.gamma_s, c.mu, s.fx, s.fy, s.torque, self._deep2)
        return contact_forces_frictionless(*args, p[0], p[1], n, *p[2:5], c.gamma_n, s.fx, s.fy,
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
                self._grow_pairs(int(self._diag[st.DIAG_PAIRS_NEEDED]))
                resume = True  # the interrupted step continues from its rebuild
                continue
            self._raise_unstable(status)

    def _call_kernel(self, n_steps: int, resume: bool):
        s, sc = self.state, self.scene
        c, ch, o = sc.contact, sc.chute, sc.output
        self._diag[st.DIAG_REBUILDS] = 0
        n_layers = self.n_layers if self.accumulate_profiles else 0
        common_tail = (o.layer_width, n_layers, o.profile_stride, self.step)
        if self.parallel:
            none = np.zeros(0)
            numba.set_num_threads(min(self.n_threads, numba.config.NUMBA_NUM_THREADS))
            status, done = advance_parallel(
                s.x, s.y, s.vx, s.vy, s.omega if self.rotating else none, self._vdx, self._vdy,
                self._wd if self.rotating else none, s.fx, s.fy,
                s.torque if self.rotating else none, s.image_x, self._x_ref, self._y_ref,
                s.radius, s.inv_mass, s.inv_inertia if self.rotating else none, s.is_large,
                self._grain_area, s.n_mobile, self._predict, self.rotating, *self._pair_arrays,
                self._n_pairs, self._cell_of, self._cell_start, self._cell_fill, self._cell_items,
                self._disp_range, self._band_range, self._inv_band_h, ch.length, ch.height,
                ch.top_wall, ch.base, c.gamma_n, c.gamma_s, c.mu, self.gx, self.gy,
                sc.protocol.dt, sc.neighbor.skin, self.small_radius, self.max_radius,
                MAX_STEP_FRACTION, self._deep2, *common_tail, self._layer_sums,
                self._layer_parts, self._block_status, self._band_parts, self._slab_start, self._deep_out, self._profile_steps, n_steps, resume,
                self._diag)
        elif self.rotating:
            status, done = advance_frictional(
                s.x, s.y, s.vx, s.vy, s.omega, self._vdx, self._vdy, self._wd, s.fx, s.fy,
                s.torque, s.image_x, self._x_ref, self._y_ref, s.radius, s.inv_mass,
                s.inv_inertia, s.is_large, self._grain_area, s.n_mobile, self._predict, *self._pair_arrays,
                self._n_pairs, self._cell_of,
                self._cell_start, self._cell_fill, self._cell_items, self._disp_range,
                self._band_range, self._inv_band_h, ch.length, ch.height, ch.top_wall, ch.base, c.gamma_n, c.gamma_s, c.mu,
                self.gx, self.gy, sc.protocol.dt, sc.neighbor.skin, self.small_radius,
                self.max_radius,
                MAX_STEP_FRACTION, self._deep2, *common_tail, self._layer_sums,
                self._profile_steps, n_steps, resume, self._diag)
        else:
            status, done = advance_frictionless(
                s.x, s.y, s.vx, s.vy, self._vdx, self._vdy, s.fx, s.fy, s.image_x, self._x_ref,
                self._y_ref, s.radius, s.inv_mass, s.is_large, self._grain_area, s.n_mobile, self._predict,
                *self._pair_arrays, self._n_pairs, self._cell_of, self._cell_start, self._cell_fill,
                self._cell_items, self._disp_range, self._band_range, self._inv_band_h,
                ch.length, ch.height, ch.top_wall, ch.base, c.gamma_n,
                self.gx, self.gy, sc.protocol.dt, sc.neighbor.skin, self.small_radius,
                self.max_radius,
                MAX_STEP_FRACTION, self._deep2, *common_tail, self._layer_sums,
                self._profile_steps, n_steps, resume, self._diag)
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
        with np.errstate(invalid="ignore", divide="ignore"):
            out = {
                "profile_steps": n,
                "vx_layer": self._sum_vx / self._count,
                "count_layer": self._count / n if n else np.full(self.n_layers, np.nan),
                "count_large_layer": self._count_large / n if n else np.full(self.n_layers, np.nan),
                "area_fraction_layer": (self._area / (n * self.scene.output.layer_width
                                                      * self.scene.chute.length)
                                        if n else np.full(self.n_layers, np.nan)),
            }
            if self.rotating:
                out["omega_layer"] = self._sum_omega / self._count
        self._layer_sums[:] = 0.0
        self._profile_steps[0] = 0
        return out

    def unwrapped_x(self) -> np.ndarray:
        """Unwrapped x of the mobile grains, in grain-id order."""
        s = self.state
        m = s.n_mobile
        return self.in_grain_order(s.x[:m] + s.image_x[:m] * self.scene.chute.length)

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
    _CHECKPOINT_SKIP = frozenset({"scene", "rng", "state"})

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

    def restore_state(self, arrays: dict[str, np.ndarray], scalars: dict) -> None:
        """Put back a `checkpoint_state`; ValueError if it does not fit this engine (another
        scene or another software version)."""
        have_arrays, have_scalars = self.checkpoint_state()
        problems = []
        for kind, have, got in (("array", have_arrays, arrays), ("value", have_scalars, scalars)):
            missing = sorted(set(have) - set(got))
            extra = sorted(set(got) - set(have))
            if missing:
                problems.append(f"lacks the {kind}s {missing}")
            if extra:
                problems.append(f"has unknown {kind}s {extra}")
        for key, value in arrays.items():
            if key in have_arrays and value.dtype != have_arrays[key].dtype:
                problems.append(f"{key} has dtype {value.dtype}, expected {have_arrays[key].dtype}")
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
