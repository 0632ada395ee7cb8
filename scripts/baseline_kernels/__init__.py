"""The kernels as they were before the speed work of commit cf1cc78, frozen, so that
`scripts/bench_step.py` can time "before" and "after" side by side in one process.

Only the imports differ from the original files (``sim.kernels`` -> ``baseline_kernels``).
`attach(engine)` makes an `sim.engine.Engine` step with these kernels instead of its own
(same state and buffers; the baseline has no deep-overlap check).
"""

from __future__ import annotations

import types


def _layer_columns(engine, rotating):
    """The profile sums as the first kernels kept them (one array a column): views of the
    engine's first block of sums (the baseline accumulates all grains there)."""
    sums = engine._layer_sums[0]
    cols = (sums[:, 0], sums[:, 1], sums[:, 2], sums[:, 3], sums[:, 4])
    return cols if rotating else (cols[0],) + cols[2:]


def attach(engine) -> None:
    from baseline_kernels.advance import advance_frictional, advance_frictionless

    def _call_kernel(self, n_steps, resume):
        s, sc = self.state, self.scene
        c, ch, o = sc.contact, sc.chute, sc.output
        self._diag[4] = 0
        n_layers = self.n_layers if self.accumulate_profiles else 0
        tail = (o.layer_width, n_layers, o.profile_stride, self.step)
        pairs = (self._pair_i, self._pair_j, self._pair_shift, self._pair_rc2, self._pair_law[0],
                 self._pair_frac)
        if self.rotating:
            status, done = advance_frictional(
                s.x, s.y, s.vx, s.vy, s.omega, self._vdx, self._vdy, self._wd, s.fx, s.fy,
                s.torque, s.image_x, self._x_ref, self._y_ref, s.radius, s.inv_mass,
                s.inv_inertia, s.is_large, s.n_mobile, self._predict, *pairs,
                self._n_pairs, self._cell_of, self._cell_start, self._cell_fill,
                self._cell_items, self._disp_range, ch.length, ch.height, ch.top_wall, ch.base,
                c.gamma_n, c.gamma_s, c.mu, self.gx, self.gy, sc.protocol.dt, sc.neighbor.skin,
                self.small_radius, self.max_radius, 0.2, *tail, *_layer_columns(self, True),
                self._profile_steps, n_steps, resume, self._diag)
        else:
            status, done = advance_frictionless(
                s.x, s.y, s.vx, s.vy, self._vdx, self._vdy, s.fx, s.fy, s.image_x, self._x_ref,
                self._y_ref, s.radius, s.inv_mass, s.is_large, s.n_mobile, self._predict,
                *pairs, self._n_pairs, self._cell_of, self._cell_start, self._cell_fill,
                self._cell_items, self._disp_range, ch.length, ch.height, ch.top_wall, ch.base,
                c.gamma_n, self.gx, self.gy, sc.protocol.dt, sc.neighbor.skin,
                self.small_radius, self.max_radius, 0.2, *tail, *_layer_columns(self, False),
                self._profile_steps, n_steps, resume, self._diag)
        self.rebuilds += int(self._diag[4])
        return status, done

    engine._call_kernel = types.MethodType(_call_kernel, engine)
