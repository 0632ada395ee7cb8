"""Step cost of the base scene, with and without rotation, and where the time goes.

    python scripts/bench_step.py [--steps 4000] [--repeats 5] [--settle 20000]

For each scene: settle (vertical gravity), tilt, let the flow develop, then (compilation
excluded by a warm-up) time, as CPU time of the thread, `Engine.advance` and, separately,
its parts on the same state: the force loop (repeated inside one compiled call, so the
call's own cost is not counted), the pair-list rebuild (times the rebuilds the timed steps
needed) and the output (one record: observables, writer append and sync, per output
interval). Every figure is the median of ``--repeats`` and the variants are timed
interleaved in the same process, so the ratios hold on a shared, noisy machine even when
the absolute times drift. "first kernels" rows drive the frozen kernels of
scripts/baseline_kernels with the same engine and state. The "stress" row is the base
scene with ``output.stress = true`` (a stress sample every ``output.stress_stride`` steps).

It also prints the assembly check of the force loop's row pass (packed square roots and
divisions in the machine code) and what a call of the run loop costs with the kernels'
structured arguments against the first kernels' positional ones.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
from llvmlite.binding import get_host_cpu_name as host_cpu_name

from sim.config import merge, scene_from_dict
from sim.engine import Engine
from sim.kernels import _jit
from sim.kernels.advance import contact_forces
from sim.kernels.forces import PIECE_SLOTS, row_forces
from sim.kernels.neighbors import build_pairs
from sim.simulation import Simulation

sys.path.insert(0, str(Path(__file__).resolve().parent))
import baseline_kernels  # noqa: E402  (the first kernels, frozen)
from baseline_kernels import forces as old_forces  # noqa: E402
from baseline_kernels import neighbors as old_neighbors  # noqa: E402


@numba.njit
def _repeat_forces(law, g, rows, split, reps):
    for _ in range(reps):
        contact_forces(law, g, rows, split, 0.0)


@numba.njit
def _repeat_first_forces(rotating, x, y, vx, vy, omega, i, j, n, shift, rc2, sig2, frac, gamma_n,
                         gamma_s, mu, fx, fy, torque, reps):
    for _ in range(reps):
        if rotating:
            old_forces.contact_forces_frictional(x, y, vx, vy, omega, i, j, n, shift, rc2, sig2,
                                                 frac, gamma_n, gamma_s, mu, fx, fy, torque)
        else:
            old_forces.contact_forces_frictionless(x, y, vx, vy, i, j, n, shift, rc2, sig2,
                                                   gamma_n, fx, fy)


def simd_check(engines: dict[str, Engine]) -> bool:
    """Print and return whether the force loop's row pass compiled to packed AVX arithmetic
    (vsqrtpd / vdivpd on ymm or zmm registers), for the types of the engines (by name:
    "frictional", "frictionless", and either with " mixed" for contact.precision)."""
    print(f"\nforce loop, row pass (Numba {numba.__version__}, noalias flag "
          f"{'on' if _jit.NOALIAS else 'off: scalar fallback'}, CPU {host_cpu_name()}):")
    ok = True
    for name, e in engines.items():
        needs = ("vdivpd",) if name.startswith("frictionless") else ("vsqrtpd", "vdivpd")
        rows, split = e._rows(), e._split()
        width = e._n_terms * PIECE_SLOTS
        ops = _jit.packed_ops(row_forces, e._law(), e._grains(), rows, 0, rows.start.size - 1,
                              0.0, split.bufs[0, :width].copy(), split.bufs[0, width:].copy(),
                              split.chunk_flags, split.mask, split.defer, split.defer_grain, 0)
        vector = all(ops[op] > 0 for op in needs)
        ok &= vector
        print(f"  {name:19s} " + ", ".join(f"{op} {ops[op]}" for op in ops)
              + f"  -> {'vectorised' if vector else 'SCALAR'}")
    return ok


def call_cost(case_new: Case, case_first: Case, repeats: int = 200) -> tuple[float, float]:
    """CPU time of one run-loop call doing no step (argument passing, type dispatch and the
    engine's bookkeeping): the kernels' structures against the first kernels' argument list."""
    out = []
    for case in (case_new, case_first):
        eng = case.engine
        out.append(_timed(lambda: [eng._call_kernel(0, False) for _ in range(repeats)], 5)
                   / repeats)
    return out[0], out[1]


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
    def __init__(self, name, data, tmp: Path, settle: int, develop: int, baseline=False,
                 profiles=True):
        self.name = name
        self.baseline = baseline
        self.profiles = profiles
        self.scene = scene_from_dict(data)
        self.sim = Simulation(self.scene, tmp / f"{name.replace(' ', '_')}.nc", overwrite=True)
        self.sim.open()
        eng = self.engine = self.sim.engine
        if baseline:
            baseline_kernels.attach(eng)
        eng.accumulate_profiles = False
        eng.advance(settle)
        self.sim.tilt()
        eng.advance(develop)
        self.n = eng.state.n_mobile

    def forces(self, reps=1):
        """The whole force loop, ``reps`` times in one compiled call."""
        e, s, c = self.engine, self.engine.state, self.scene.contact
        if not self.baseline:
            _repeat_forces(e._law(), e._grains(), e._rows(), e._split(), reps)
            return
        i, j, shift, rc2, frac, sig2 = e._pair_arrays
        _repeat_first_forces(e.rotating, s.x, s.y, s.vx, s.vy, s.omega if e.rotating else s.vx,
                             i, j, e._n_pairs[0], shift, rc2, sig2, frac, c.gamma_n, c.gamma_s,
                             c.mu, s.fx, s.fy, s.torque if e.rotating else s.fx, reps)

    def record_time(self, repeats=3):
        """Median time of one record (observables, append, sync); one step between them."""
        out = []
        for _ in range(repeats):
            self.engine.advance(1)
            out.append(_timed(self.sim._record, 1))
        return statistics.median(out)

    def build(self):
        e, s = self.engine, self.engine.state
        if not self.baseline:
            build_pairs(e._law(), e._grains(), e._pairs(), e._rows(), e._cells(), e._params(),
                        e._col_pair)
            return
        i, j, shift, rc2, frac, sig2 = e._pair_arrays
        old_neighbors.build_pairs(s.x, s.y, s.image_x, s.radius, s.n_mobile,
                                  self.scene.chute.length, self.scene.neighbor.skin,
                                  e.small_radius, e.max_radius, e._cell_of, e._cell_start,
                                  e._cell_fill, e._cell_items, i, j, shift, rc2, sig2, frac)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=4000, help="timed steps per repeat")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--settle", type=int, default=20000)
    p.add_argument("--develop", type=int, default=20000, help="flow steps before timing")
    p.add_argument("--no-baseline", action="store_true",
                   help="skip the side-by-side run of the first kernels")
    p.add_argument("--threads", action="store_true",
                   help="also time 1 against 2 threads (parallel.threads) on long chutes "
                        "(wall time: run it on an idle machine)")
    p.add_argument("--scaling", action="store_true",
                   help="also time long chutes from 2,000 to 1,000,000 grains (several minutes)")
    args = p.parse_args(argv)
    base = {"protocol": {"settle_steps": args.settle}}
    norot = merge(base, {"contact": {"rotation": False}})
    glob = {"neighbor": {"rebuild_criterion": "global"}}
    first = {"neighbor": {"sort_interval": 0}}  # the first kernels: storage left as placed
    every_step = {"output": {"profile_stride": 1}}
    # the scene most of the paper's sweep steps run: a steep slope at the sweeps' dt, where
    # the pair list is rebuilt ~3x as often as in the base scene
    sweep = {"protocol": {"beta_deg": 28.0, "dt": 0.0015}}
    mixed = {"contact": {"precision": "mixed"}}
    variants = [("b20 rotation", base, False), ("b20 no rotation", norot, False),
                ("b20 rotation before", merge(base, first), True),
                ("b20 no rotation before", merge(norot, first), True),
                # the first kernels on the base scene as it was then: profiles every step
                ("b20 rotation before every-step", merge(merge(base, first), every_step), True),
                ("b20 rotation no profiles", base, False),
                ("b20 rotation every-step profiles", merge(base, every_step), False),
                ("b20 rotation global", merge(base, glob), False),
                ("b20 no rotation global", merge(norot, glob), False),
                ("b20 rotation stress", merge(base, {"output": {"stress": True}}), False),
                ("b28 dt 1.5e-3 rotation", merge(base, sweep), False),
                ("b28 dt 1.5e-3 before", merge(merge(base, sweep), first), True),
                ("b20 rotation mixed", merge(base, mixed), False),
                ("b20 no rotation mixed", merge(norot, mixed), False)]
    if args.no_baseline:
        variants = [v for v in variants if not v[2]]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = [Case(name, data, Path(tmp), args.settle, args.develop, baseline=b,
                      profiles="no profiles" not in name) for name, data, b in variants]
        for c in cases:  # warm-up: every kernel compiled (or loaded from the cache)
            c.engine.advance(10)
            c.forces()
            c.build()
            c.record_time(1)
        if not args.no_baseline:
            costs = call_cost(cases[0], cases[2])
        timings = {c.name: {"step": [], "force": [], "build": [], "record": [], "rebuilds": []}
                   for c in cases}
        for _ in range(args.repeats):
            for c in cases:
                t = timings[c.name]
                r0 = c.engine.rebuilds
                c.engine.accumulate_profiles = c.profiles
                t["step"].append(_timed(lambda: c.engine.advance(args.steps), 1) / args.steps)
                t["rebuilds"].append(c.engine.rebuilds - r0)
                t["force"].append(_timed(lambda: c.forces(20), 1) / 20)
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
    print(f"{'scene':32s} {'grains':>6s} {'us/step':>8s} {'ns/grain-step':>13s} {'vs rotation':>11s} "
          f"{'forces':>7s} {'pairs':>6s} {'output':>7s} {'steps/rebuild':>13s} {'pairs/grain':>11s}")
    for name, n, us, ns, f, b, o, per, ppg in rows:
        print(f"{name:32s} {n:6d} {us:8.1f} {ns:13.1f} {ns / ref:11.2f} {f:7.0%} {b:6.0%} {o:7.0%} "
              f"{per:13.1f} {ppg:11.2f}")
    print(f"(median of {args.repeats} x {args.steps} steps after {args.settle} settle + {args.develop} "
          f"flow steps; 'forces', 'pairs' = share of a step; 'output' = share of the run time at "
          f"output.interval = {cases[0].scene.output.interval})", file=sys.stderr)
    by = {r[0]: r for r in rows}
    pairs = [("local rebuild criterion", name + " global", name)
             for name in ("b20 rotation", "b20 no rotation")]
    pairs.append(("output.stress = true", "b20 rotation", "b20 rotation stress"))
    pairs.append(("profiles every 10th step", "b20 rotation every-step profiles", "b20 rotation"))
    pairs += [("contact.precision mixed", name, name + " mixed")
              for name in ("b20 rotation", "b20 no rotation")]
    if not args.no_baseline:
        pairs += [("against first kernels", name + " before", name)
                  for name in ("b20 rotation", "b20 no rotation")]
        pairs.append(("first kernels, old scene", "b20 rotation before every-step",
                      "b20 rotation"))
        pairs.append(("against first kernels", "b28 dt 1.5e-3 before", "b28 dt 1.5e-3 rotation"))
        pairs += [("mixed, first kernels", name + " before", name + " mixed")
                  for name in ("b20 rotation", "b20 no rotation")]
    print(f"\n{'change':24s} {'scene':22s} {'before ns':>9s} {'after ns':>9s} {'after/before':>12s}")
    for change, before, after in pairs:
        b, a = by[before][3], by[after][3]
        print(f"{change:24s} {after:22s} {b:9.1f} {a:9.1f} {a / b:12.3f}")
    named = {c.name: c.engine for c in cases}
    simd_check({"frictional": named["b20 rotation"], "frictionless": named["b20 no rotation"],
                "frictional mixed": named["b20 rotation mixed"],
                "frictionless mixed": named["b20 no rotation mixed"]})
    if not args.no_baseline:
        print(f"\none run-loop call, no step: {costs[0] * 1e6:.1f} us with the structures, "
              f"{costs[1] * 1e6:.1f} us with the first kernels' arguments (a step: "
              f"{by['b20 rotation'][2]:.1f} us)")
    if args.scaling:
        scaling(args.repeats, args.settle, args.develop)
    if args.threads:
        threads(args.repeats, args.settle, args.develop)


def engine_bytes(eng: Engine) -> int:
    """Bytes of every numpy array the engine and its state hold."""
    seen, total = set(), 0
    for obj in (eng, eng.state):
        for v in vars(obj).values():
            if isinstance(v, np.ndarray) and id(v) not in seen:
                seen.add(id(v))
                total += v.nbytes
    return total


def developed_state(settle: int, develop: int) -> Engine:
    """The base scene settled, tilted and flowing: the unit cell of the long chutes."""
    eng = Engine(scene_from_dict({"protocol": {"settle_steps": settle},
                                  "output": {"interval": 10 ** 9}}))
    eng.accumulate_profiles = False
    eng.advance(settle)
    eng.tilt()
    eng.advance(develop)
    return eng


def tiled_engine(cell: Engine, k: int, sort_interval: int, seed: int = 5, threads: int = 1) -> Engine:
    """k copies of the developed base flow side by side (L = 75 k), so every chute has the
    same local structure and the cost per grain-step is comparable across sizes. The grains
    are stored in a random order, as the random placement of a real run leaves them."""
    L = cell.scene.chute.length
    g = cell.scene.grains
    data = {"grains": {"n_small": g.n_small * k, "n_large": g.n_large * k},
            "chute": {"length": L * k}, "protocol": {"settle_steps": 0},
            "output": {"interval": 10 ** 9}, "neighbor": {"sort_interval": sort_interval},
            "parallel": {"threads": threads}}
    eng = Engine(scene_from_dict(data))
    eng.accumulate_profiles = False
    m = cell.state.n_mobile
    perm = np.random.default_rng(seed).permutation(m * k)
    for name in Engine._STATE_PER_GRAIN + ("_grain_area",):
        src = getattr(cell.state, name, None)
        src = getattr(cell, name) if src is None and hasattr(cell, name) else src
        if src is None:
            continue
        tiled = np.tile(cell.in_grain_order(src), k)
        if name == "x":  # copy c shifted by c periods of the unit cell
            tiled = np.tile(cell.unwrapped_x() % L, k) + np.repeat(np.arange(k) * L, m)
        elif name == "image_x":
            tiled = np.zeros(m * k, np.int64)
        dst = getattr(eng.state, name, None)
        dst = getattr(eng, name) if dst is None and hasattr(eng, name) else dst
        dst[: m * k] = tiled[perm]
    eng.species[:] = np.tile(cell.species, k)[perm]
    eng.gx, eng.gy = cell.gx, cell.gy
    eng._rebuild()
    eng._evaluate_forces()
    return eng


def scaling(repeats: int, settle: int, develop: int, factors=(1, 10, 100, 500)):
    """Long chutes from 2,020 to 1,010,000 grains: k copies of the developed base flow.

    Each size twice, in the same process: grains left in placement order (random in space)
    and re-sorted into cell order every 1000 steps (neighbor.sort_interval, the default).
    """
    cell = developed_state(settle, develop)
    print(f"\n{'grains':>9s} {'L':>7s} {'storage':>10s} {'ns/grain-step':>13s} {'vs 2k':>6s} "
          f"{'sorted/random':>13s} {'bytes/grain':>11s}")
    ref = {}
    for k in factors:
        steps = max(20, 100000 // k)
        row = {}
        for label, interval in (("random", 0), ("cell order", 1000)):
            eng = tiled_engine(cell, k, interval)
            eng.advance(20)  # the sorted one is sorted at step 0 (and again every 1000)
            t = _timed(lambda: eng.advance(steps), repeats) / steps / eng.state.n_mobile * 1e9
            ref.setdefault(label, t)
            row[label] = t
            print(f"{eng.state.n_mobile:9d} {75.0 * k:7g} {label:>10s} {t:13.1f} "
                  f"{t / ref[label]:6.2f} {row[label] / row['random']:13.2f} "
                  f"{engine_bytes(eng) / eng.state.n_mobile:11.0f}")
            sys.stdout.flush()
            del eng


def _wall(fn, repeats):
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def threads(repeats: int, settle: int, develop: int, factors=(1, 50, 100, 500), n=2):
    """Wall time of one step on 1 and n threads (parallel.threads), same tiled chute, same
    process, interleaved; the grains in cell order. Needs an otherwise idle machine."""
    import numba
    cell = developed_state(settle, develop)
    print(f"\n{'grains':>9s} {'threads':>7s} {'ms/step':>8s} {'ns/grain-step':>13s} "
          f"{'speedup':>7s} {'best-of speedup':>15s}   (wall time; "
          f"{numba.config.NUMBA_NUM_THREADS} cores)")
    for k in factors:
        steps = max(20, 40000 // k)
        engines = {t: tiled_engine(cell, k, 1000, threads=t) for t in (1, n)}
        for e in engines.values():
            e.advance(20)
        times = {t: [] for t in engines}
        for _ in range(repeats):
            for t, e in engines.items():
                times[t].append(_wall(lambda: e.advance(steps), 1) / steps)
        # median, and the fastest repeat of each: a 2-thread step waits for its slower
        # thread, so a busy moment on either core costs it more than the 1-thread step
        base, best = statistics.median(times[1]), min(times[1])
        for t in engines:
            tt = statistics.median(times[t])
            print(f"{engines[t].state.n_mobile:9d} {t:7d} {tt * 1e3:8.3f} "
                  f"{tt / engines[t].state.n_mobile * 1e9:13.1f} {base / tt:7.2f} "
                  f"{best / min(times[t]):15.2f}")
        sys.stdout.flush()
        del engines
    print(f"(Numba threading layer: {numba.threading_layer()})")


if __name__ == "__main__":
    main()
