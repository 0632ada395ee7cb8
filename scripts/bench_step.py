"""Step cost of the base scene, with and without rotation, and where the time goes.

    python scripts/bench_step.py [--steps 4000] [--repeats 5] [--settle 20000]

For each scene: settle (vertical gravity), tilt, let the flow develop, then (compilation
excluded by a warm-up) time, as CPU time of the thread, `Engine.advance` and, separately, its parts on the same state:
the force loop, the pair-list rebuild (times the rebuilds the timed steps needed) and the
output (one record: observables, writer append and sync, per output interval). Every
figure is the median of ``--repeats`` and the variants are timed interleaved in the same
process, so the ratios hold on a shared, noisy machine even when the absolute times drift.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from sim.config import merge, scene_from_dict
from sim.kernels.forces import contact_forces_frictional, contact_forces_frictionless
from sim.kernels.neighbors import build_pairs
from sim.simulation import Simulation


def _timed(fn, repeats):
    """Median CPU time of this thread: on a shared machine, time spent waiting for a core
    is not the kernel's cost (wall-clock time would count it)."""
    out = []
    for _ in range(repeats):
        t = time.thread_time()
        fn()
        out.append(time.thread_time() - t)
    return statistics.median(out)


class Case:
    def __init__(self, name, data, tmp: Path, settle: int, develop: int):
        self.name = name
        self.scene = scene_from_dict(data)
        self.sim = Simulation(self.scene, tmp / f"{name}.nc", overwrite=True)
        self.sim.open()
        eng = self.engine = self.sim.engine
        eng.accumulate_profiles = False
        eng.advance(settle)
        self.sim.tilt()
        eng.advance(develop)
        self.n = eng.state.n_mobile

    def forces(self):
        e, s, c = self.engine, self.engine.state, self.scene.contact
        p, n = e._pair_arrays, e._n_pairs[0]
        if e.rotating:
            contact_forces_frictional(s.x, s.y, s.vx, s.vy, s.omega, p[0], p[1], n, *p[2:],
                                      c.gamma_n, c.gamma_s, c.mu, s.fx, s.fy, s.torque)
        else:
            contact_forces_frictionless(s.x, s.y, s.vx, s.vy, p[0], p[1], n, *p[2:5], c.gamma_n,
                                        s.fx, s.fy)

    def record_time(self, repeats=3):
        """Median time of one record (observables, append, sync); one step between them."""
        out = []
        for _ in range(repeats):
            self.engine.advance(1)
            out.append(_timed(self.sim._record, 1))
        return statistics.median(out)

    def build(self):
        e, s = self.engine, self.engine.state
        build_pairs(s.x, s.y, s.image_x, s.radius, s.n_mobile, self.scene.chute.length,
                    self.scene.neighbor.skin, e.small_radius, e.max_radius, e._cell_of, e._cell_start,
                    e._cell_fill, e._cell_items, *e._pair_arrays)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=4000, help="timed steps per repeat")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--settle", type=int, default=20000)
    p.add_argument("--develop", type=int, default=20000, help="flow steps before timing")
    args = p.parse_args(argv)
    base = {"protocol": {"settle_steps": args.settle}}
    variants = [("b20 rotation", base), ("b20 no rotation", merge(base, {"contact": {"rotation": False}}))]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = [Case(name, data, Path(tmp), args.settle, args.develop) for name, data in variants]
        for c in cases:  # warm-up: every kernel compiled (or loaded from the cache)
            c.engine.advance(10)
            c.forces()
            c.build()
            c.record_time(1)
        timings = {c.name: {"step": [], "force": [], "build": [], "record": [], "rebuilds": []}
                   for c in cases}
        for _ in range(args.repeats):
            for c in cases:
                t = timings[c.name]
                r0 = c.engine.rebuilds
                c.engine.accumulate_profiles = True
                t["step"].append(_timed(lambda: c.engine.advance(args.steps), 1) / args.steps)
                t["rebuilds"].append(c.engine.rebuilds - r0)
                t["force"].append(_timed(c.forces, 20) )
                t["build"].append(_timed(c.build, 5))
                t["record"].append(c.record_time())
        for c in cases:
            t = {k: statistics.median(v) for k, v in timings[c.name].items()}
            interval = c.scene.output.interval
            step = t["step"]
            build_per_step = t["build"] * t["rebuilds"] / args.steps
            record_per_step = t["record"] / interval
            rows.append((c.name, c.n, step * 1e6, step / c.n * 1e9, t["force"] / step,
                         build_per_step / step, record_per_step / (step + record_per_step),
                         args.steps / max(t["rebuilds"], 1), c.engine._n_pairs[0] / c.n))
            c.sim.writer.close("completed")
    ref = rows[0][3]
    print(f"{'scene':17s} {'grains':>6s} {'us/step':>8s} {'ns/grain-step':>13s} {'vs rotation':>11s} "
          f"{'forces':>7s} {'pairs':>6s} {'output':>7s} {'steps/rebuild':>13s} {'pairs/grain':>11s}")
    for name, n, us, ns, f, b, o, per, ppg in rows:
        print(f"{name:17s} {n:6d} {us:8.1f} {ns:13.1f} {ns / ref:11.2f} {f:7.0%} {b:6.0%} {o:7.0%} "
              f"{per:13.1f} {ppg:11.2f}")
    print(f"(median of {args.repeats} x {args.steps} steps after {args.settle} settle + {args.develop} "
          f"flow steps; 'forces', 'pairs' = share of a step; 'output' = share of the run time at "
          f"output.interval = {cases[0].scene.output.interval})", file=sys.stderr)


if __name__ == "__main__":
    main()
