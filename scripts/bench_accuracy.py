"""Run time against error: time step, damping-velocity variant, neighbour skin and precision.

    python scripts/bench_accuracy.py [--quick] [--seeds 4] [--t-flow 20] [--out results/accuracy]
    python scripts/bench_accuracy.py --set beta=28 --variants half_step --dts 1e-3 1.5e-3
                                     # the base scene changed (any sim-run --set), two steps

Three accuracy references, one cost axis.

1. Two-disk collisions against the independent scipy DOP853 solution of the same contact
   law (tests/reference/two_disk_ode.py, rtol 1e-11): the normal restitution of a head-on
   collision (gamma_n = 3, restitution ~0.4), and for an oblique collision of a small onto
   a large disk with the paper's parameters the tangential outcome (relative sliding
   velocity at the contact after t = 1) and the spin of both disks.
2. The elastic energy drift: 204 frictionless grains with gamma_n = 0 falling and bouncing
   on the base (gravity on, no top wall) for ``--t-energy`` time units; the error is
   max_t |E(t) - E(0)| / <E_kin> (E = kinetic + m g y + the LJ energy, shifted to 0 at
   contact).
3. The full base scene (2000 small + 20 large, L = 75, beta = 20): ``--seeds`` placements
   are settled once (2e4 steps at dt = 1e-3) and every variant continues from the same
   settled states (paired runs) for ``--t-flow`` time units after the tilt. Observables: the
   flow speed at the end (mean vx over the last fifth), the layer profiles of vx and omega
   (second half of the run; RMS difference over the layers holding grains, relative to the
   RMS of the reference profile), and the large-grain rise rate (slope of the mean
   large-grain height). The reference is the same ensemble at dt = 1e-4 ("predicted").
   Errors are |ensemble mean - reference ensemble mean|; "spread" is the standard error of
   that paired difference over the seeds (chaos: beyond a few time units the runs of one
   seed at two time steps are different realisations). An error within ~2 spreads is not
   distinguishable from zero with this ensemble.

Integrator axis. The kick-drift-kick leapfrog and velocity Verlet are the same map (the
positions and the full-step velocities coincide operation for operation), so what can
differ is which velocity the damping forces see at x(t + dt): "half_step" v(t + dt/2) as
it is (the default, as in the paper's two-part leapfrog; first order in damped contacts,
stable to gamma dt / m < 2) or "predicted" v(t + dt/2) + dt/2 a(t) (second order in
isolated collisions, but biased in the dense flow at dt = 1e-3 and unstable sooner). The
skin only changes the cost (the pair list is exact either way), which the table shows.
Precision axis (``--precisions``): "mixed" (``contact.precision``, the force loop reading
the partners' displacements since the pair list's build and damping velocities as float32)
at dt = 1e-3 and 2e-3 (or the --dts given) for each variant, beside the same runs in
double precision: every reference, the two-disk ODE included, measures what it costs.

Cost: CPU seconds of the thread per unit of simulated time for the base scene at that
(dt, variant, skin), median over the seeds; the two-disk and energy rows are plotted
against the base-scene cost of the same (dt, variant). Writes ``accuracy.csv``,
``error_vs_cost.png`` and prints the tables, the Pareto front per quantity, the observed
orders of convergence and a recommendation.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from reference.two_disk_ode import simulate, two_disks  # noqa: E402
from sim.config import merge, scene_from_dict  # noqa: E402
from sim.engine import Engine, UnstableRunError  # noqa: E402

REF_DT = 1e-4
VARIANTS = ("predicted", "half_step")


# ------------------------------------------------------------------------------------------
# 1. two-disk collisions
# ------------------------------------------------------------------------------------------
def _two_disk_scene(disks, dt, variant, **contact):
    grains = [dict(x=d.x, y=d.y, vx=d.vx, vy=d.vy, omega=d.omega, diameter=d.diameter)
              for d in disks]
    return scene_from_dict({
        "grains": {"explicit": grains},
        "chute": {"length": 50.0, "height": 20.0, "base": False, "top_wall": False},
        "protocol": {"gravity": False, "settle_steps": 0, "dt": dt, "steps": 1,
                     "damping_velocity": variant},
        "contact": contact}, validate=False)


def _run_two(disks, t_end, dt, variant, **contact):
    eng = Engine(_two_disk_scene(disks, dt, variant, **contact))
    eng.advance(int(round(t_end / dt)))
    s, by_id = eng.state, eng.in_grain_order
    return by_id(s.vx), by_id(s.vy), by_id(s.omega), eng.unwrapped_x(), by_id(s.y)


def two_disk_errors(dts, precisions=("double",)):
    """{(variant, dt, precision): {quantity: error}} against the ODE reference."""
    head = two_disks(1.0, 1.0, speed=1.0, gap=0.0123)
    p_head = dict(gamma_n=3.0, mu=0.5, gamma_s=100.0)
    ref_h = simulate(head, 1.0, **p_head)
    e_ref = (ref_h.vx[1] - ref_h.vx[0]) / 1.0
    obl = two_disks(1.0, 2.0, speed=2.0, b=0.5, gap=0.0123)
    p_obl = dict(gamma_n=100.0, mu=0.5, gamma_s=100.0)
    ref_o = simulate(obl, 1.0, **p_obl)

    def sliding(vx, vy, w, x, y):
        dx, dy = x[0] - x[1], y[0] - y[1]
        r = math.hypot(dx, dy)
        nx, ny = dx / r, dy / r
        a0 = r * 0.5 / 1.5  # a_i = r sigma_i / (sigma_i + sigma_j), d = 1 and 2
        return -(vx[0] - vx[1]) * ny + (vy[0] - vy[1]) * nx - (a0 * w[0] + (r - a0) * w[1])

    vs_ref = sliding(ref_o.vx, ref_o.vy, ref_o.omega, ref_o.x, ref_o.y)
    vt_ref = -(ref_o.vx[0] - ref_o.vx[1]) * 0 + (ref_o.vy[0] - ref_o.vy[1])
    out = {}
    for variant, dt, prec in ((v, dt, pr) for v in VARIANTS for dt in dts for pr in precisions):
        row = {}
        try:
            vx, *_ = _run_two(head, 1.0, dt, variant, precision=prec, **p_head)
            row["restitution"] = abs((vx[1] - vx[0]) - e_ref)
            vx, vy, w, x, y = _run_two(obl, 1.0, dt, variant, precision=prec, **p_obl)
            row["sliding velocity"] = abs(sliding(vx, vy, w, x, y) - vs_ref)
            row["tangential velocity"] = abs((vy[0] - vy[1]) - vt_ref)
            row["spin"] = float(np.max(np.abs(w - ref_o.omega)))
        except UnstableRunError:
            row = {k: math.inf for k in ("restitution", "sliding velocity",
                                         "tangential velocity", "spin")}
        out[(variant, dt, prec)] = row
    refs = {"restitution": e_ref, "sliding velocity": vs_ref, "tangential velocity": vt_ref,
            "spin": float(np.max(np.abs(ref_o.omega)))}
    return out, refs


# ------------------------------------------------------------------------------------------
# 2. elastic energy drift
# ------------------------------------------------------------------------------------------
def total_energy(eng: Engine) -> tuple[float, float]:
    s = eng.state
    m = s.n_mobile
    mass = s.mass
    ke = 0.5 * float((mass * (s.vx[:m] ** 2 + s.vy[:m] ** 2)).sum())
    pg = float((mass * (-eng.gx * (s.x[:m] + s.image_x[:m] * eng.scene.chute.length)
                        - eng.gy * s.y[:m])).sum()) if eng.gx else float((mass * -eng.gy * s.y[:m]).sum())
    n = int(eng._n_pairs[0])
    i, j = eng._pair_i[:n], eng._pair_j[:n]
    dx = s.x[i] - s.x[j] + eng._pair_shift[:n]
    dy = s.y[i] - s.y[j]
    r2 = dx * dx + dy * dy
    on = r2 < eng._pair_rc2[:n]
    sr6 = (eng._pair_law[0, :n][on] / r2[on]) ** 3  # sigma_ij**2 (contact_lj)
    lj = float((4.0 * (sr6 * sr6 - sr6) + 1.0).sum())
    return ke + pg + lj, ke


def energy_drift(dt, variant, t_end, precision="double"):
    data = {"name": "elastic", "seed": 5, "grains": {"n_small": 200, "n_large": 4},
            "chute": {"length": 20.0, "height": 60.0, "top_wall": False},
            "contact": {"gamma_n": 0.0, "rotation": False, "precision": precision},
            "protocol": {"settle_steps": 0, "dt": dt, "damping_velocity": variant,
                         "beta_deg": 0.0}}
    eng = Engine(scene_from_dict(data, validate=False))
    e0, _ = total_energy(eng)
    n_out = 50
    per = int(round(t_end / dt / n_out))
    worst, kes = 0.0, []
    try:
        for _ in range(n_out):
            eng.advance(per)
            e, ke = total_energy(eng)
            worst = max(worst, abs(e - e0))
            kes.append(ke)
    except UnstableRunError:
        return math.inf
    return worst / statistics.mean(kes)


# ------------------------------------------------------------------------------------------
# 3. the base scene
# ------------------------------------------------------------------------------------------
SETTLE = 20_000
STATE_KEYS = ("x", "y", "vx", "vy", "omega", "image_x")
#: Changes to the base scene (--set), applied to the settling and to every flow run.
SCENE_SET: dict = {}


def _scene(data: dict, **kw):
    return scene_from_dict(merge(data, SCENE_SET), **kw)


def settled_state(seed: int) -> dict:
    # unsorted storage: the copied arrays are then in grain-id order, as flow_run expects
    sc = _scene({"seed": seed, "protocol": {"settle_steps": SETTLE},
                 "neighbor": {"sort_interval": 0}})
    eng = Engine(sc)
    eng.accumulate_profiles = False
    eng.advance(SETTLE)
    return {k: getattr(eng.state, k).copy() for k in STATE_KEYS
            if getattr(eng.state, k, None) is not None}


def flow_run(state: dict, seed: int, dt: float, variant: str, skin: float, t_flow: float,
             profile_stride: int = 1, precision: str = "double"):
    sc = _scene({"seed": seed, "protocol": {"settle_steps": SETTLE, "dt": dt,
                                            "damping_velocity": variant},
                 "contact": {"precision": precision},
                 "neighbor": {"skin": skin}, "output": {"profile_stride": profile_stride}},
                validate=False)
    eng = Engine(sc)
    s = eng.state
    for k in state:
        getattr(s, k)[:] = state[k]
    eng._rebuild()
    eng._evaluate_forces()
    eng.tilt()
    eng.take_profiles()
    n_total = int(round(t_flow / dt))
    n_rec = 20
    per = n_total // n_rec
    large = eng.species == 1
    t, vx_mean, h_large = [], [], []
    cpu = 0.0
    prof = None
    for k in range(n_rec):
        c0 = time.thread_time()
        eng.advance(per)
        cpu += time.thread_time() - c0
        m = s.n_mobile
        t.append(eng.time)
        vx_mean.append(float(s.vx[:m].mean()))
        h_large.append(float(eng.in_grain_order(s.y)[large].mean()))
        if k == n_rec // 2 - 1:
            eng.take_profiles()  # profiles over the second half only
        if k == n_rec - 2:
            early = eng.take_profiles()  # the second half but its last chunk
    last_chunk = eng.take_profiles()  # one chunk: as many steps as a record of a real run
    prof = _combined(early, last_chunk)
    t, vx_mean, h_large = map(np.asarray, (t, vx_mean, h_large))
    last = t >= 0.8 * t[-1]
    return {
        "flow speed": float(vx_mean[last].mean()),
        "rise rate": float(np.polyfit(t, h_large, 1)[0]),
        "vx_layer": prof["vx_layer"],
        "omega_layer": prof.get("omega_layer", np.full_like(prof["vx_layer"], np.nan)),
        "count_layer": prof["count_layer"],
        "vx_layer_chunk": last_chunk["vx_layer"],
        "omega_layer_chunk": last_chunk.get("omega_layer",
                                            np.full_like(prof["vx_layer"], np.nan)),
        "cost": cpu / (per * n_rec * dt),
        "steps per chunk": per,
    }


def _combined(a: dict, b: dict) -> dict:
    """Layer means over the steps of two consecutive `Engine.take_profiles` results, each
    weighted by its grain count (count_layer x profile_steps)."""
    wa = np.nan_to_num(a["count_layer"]) * a["profile_steps"]
    wb = np.nan_to_num(b["count_layer"]) * b["profile_steps"]
    n = a["profile_steps"] + b["profile_steps"]
    out = {"profile_steps": n, "count_layer": (wa + wb) / n}
    with np.errstate(invalid="ignore", divide="ignore"):
        for key in ("vx_layer", "omega_layer"):
            if key in a:
                out[key] = (np.nan_to_num(a[key]) * wa + np.nan_to_num(b[key]) * wb) / (wa + wb)
    return out


def profile_error(runs, ref_runs, key):
    """Per seed the RMS of the profile difference over the layers holding >= 1 grain on
    average, relative to the reference's RMS; returns (error of the means, spread)."""
    warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
    cnt = np.nanmean([r["count_layer"] for r in ref_runs], axis=0)
    use = cnt >= 1.0
    a = np.nanmean([r[key] for r in runs], axis=0)[use]
    b = np.nanmean([r[key] for r in ref_runs], axis=0)[use]
    scale = math.sqrt(float(np.nanmean(b ** 2)))
    err = math.sqrt(float(np.nanmean((a - b) ** 2))) / scale
    # spread: the same statistic between the two halves of the reference ensemble, scaled to
    # the full ensemble (the run-to-run noise floor of the comparison)
    if len(ref_runs) >= 2:
        d = np.array([r[key][use] - q[key][use] for r, q in zip(runs, ref_runs)])
        se = np.nanstd(d, axis=0, ddof=1) / math.sqrt(len(runs))
        spread = math.sqrt(float(np.nanmean(se ** 2))) / scale
    else:
        spread = math.nan
    return err, spread


def scalar_error(runs, ref_runs, key):
    d = np.array([r[key] - q[key] for r, q in zip(runs, ref_runs)])
    err = abs(float(d.mean()))
    spread = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan
    return err, spread


# ------------------------------------------------------------------------------------------
# the report
# ------------------------------------------------------------------------------------------
def pareto(points):
    """Indices of the non-dominated (cost, error) points (both smaller is better)."""
    idx = sorted((k for k in range(len(points)) if all(map(math.isfinite, points[k]))),
                 key=lambda k: (points[k][0], points[k][1]))
    front, best = [], math.inf
    for k in idx:
        if points[k][1] < best:
            front.append(k)
            best = points[k][1]
    return front


def order(dts, errs):
    dts, errs = np.asarray(dts), np.asarray(errs)
    ok = np.isfinite(errs) & (errs > 0)
    if ok.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(dts[ok]), np.log(errs[ok]), 1)[0])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="about 2 minutes: 2 seeds, t = 4")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--t-flow", type=float, default=20.0)
    p.add_argument("--t-energy", type=float, default=20.0)
    p.add_argument("--out", default="results/accuracy")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="change the base scene as sim-run --set does "
                   "(e.g. beta=28, grains.d_small_min=0.75, contact.rotation=false)")
    p.add_argument("--dts", type=float, nargs="+", help="time steps to compare (default: "
                   "2.5e-4 to 2e-3)")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS),
                   help="damping-velocity variants (default both)")
    p.add_argument("--precisions", nargs="+", choices=("double", "mixed"),
                   default=["double", "mixed"],
                   help="contact.precision values (mixed: at dt = 1e-3 and 2e-3, or --dts)")
    p.add_argument("--profile-strides", type=int, nargs="+", metavar="K",
                   help="output.profile_stride values to compare at the scene's own dt and "
                        "variant, on the same trajectories (default 1 2 5 10 20; 1 10 quick; "
                        "none when --dts is given)")
    args = p.parse_args(argv)
    if args.quick:
        args.seeds, args.t_flow, args.t_energy = 2, 4.0, 5.0
    if args.profile_strides is None:
        args.profile_strides = [] if args.dts else ([1, 10] if args.quick else [1, 2, 5, 10, 20])
    from sim.sweep_cli import parse_overrides
    from sim.sweep.spec import _nested

    for key, value in parse_overrides(args.overrides).items():
        SCENE_SET.update(merge(SCENE_SET, _nested(key, value)))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dts = args.dts or ([2.5e-4, 5e-4, 7.5e-4, 1e-3, 1.5e-3, 2e-3] if not args.quick
                       else [2.5e-4, 5e-4, 1e-3, 2e-3])
    skins = ([0.1, 0.6] if not args.quick else [0.6]) if args.dts is None else []
    configs = [(v, dt, 0.3, "double") for v in args.variants for dt in dts] + [
        ("predicted", 1e-3, s, "double") for s in skins if "predicted" in args.variants]
    if "mixed" in args.precisions:
        mixed_dts = args.dts or ([1e-3] if args.quick else [1e-3, 2e-3])
        configs += [(v, dt, 0.3, "mixed") for v in args.variants for dt in mixed_dts]
    wall0 = time.time()

    # 1 + 2
    td, td_ref = two_disk_errors(sorted({c[1] for c in configs}), sorted({c[3] for c in configs}))
    en = {(v, dt, pr): energy_drift(dt, v, args.t_energy, pr)
          for v, dt, pr in sorted({(c[0], c[1], c[3]) for c in configs})}
    print(f"[two-disk and energy references: {time.time() - wall0:.0f} s]", file=sys.stderr)

    # 3
    seeds = list(range(1, args.seeds + 1))
    states = {sd: settled_state(sd) for sd in seeds}
    print(f"[settled {len(seeds)} seeds: {time.time() - wall0:.0f} s]", file=sys.stderr)
    ref_runs = [flow_run(states[sd], sd, REF_DT, "predicted", 0.3, args.t_flow) for sd in seeds]
    runs = {}
    for cfg in configs:
        v, dt, skin, prec = cfg
        try:
            runs[cfg] = [flow_run(states[sd], sd, dt, v, skin, args.t_flow, precision=prec)
                         for sd in seeds]
        except UnstableRunError as exc:
            runs[cfg] = exc
        print(f"[{v} dt={dt:g} skin={skin:g} {prec}: {time.time() - wall0:.0f} s]",
              file=sys.stderr)

    quantities = ["restitution", "sliding velocity", "spin", "energy drift", "flow speed",
                  "vx profile", "omega profile", "rise rate"]
    rows = []
    for cfg in configs:
        v, dt, skin, prec = cfg
        r = runs[cfg]
        row = {"variant": v, "dt": dt, "skin": skin, "precision": prec}
        if isinstance(r, Exception):
            row.update(cost=math.nan, **{q: math.inf for q in quantities})
            row.update({q + " spread": math.nan for q in ("flow speed", "rise rate", "vx profile",
                                                         "omega profile")})
            rows.append(row)
            continue
        row["cost"] = statistics.median(x["cost"] for x in r)
        row.update({q: td[(v, dt, prec)][q] for q in ("restitution", "sliding velocity", "spin")})
        row["energy drift"] = en.get((v, dt, prec), math.nan)
        for q in ("flow speed", "rise rate"):
            row[q], row[q + " spread"] = scalar_error(r, ref_runs, q)
        row["vx profile"], row["vx profile spread"] = profile_error(r, ref_runs, "vx_layer")
        row["omega profile"], row["omega profile spread"] = profile_error(r, ref_runs,
                                                                         "omega_layer")
        rows.append(row)
    ref_cost = statistics.median(x["cost"] for x in ref_runs)

    # tables
    if SCENE_SET:
        print(f"\nBase scene changed by --set: {SCENE_SET}")
    print(f"\nRun time against error ({len(seeds)} seeds, t = {args.t_flow:g} after the tilt; "
          f"reference dt = {REF_DT:g}, cost {ref_cost:.3g} s per unit time)")
    print("reference values: restitution {:.4f}, sliding velocity {:.4f}, spin {:.4f}, "
          "flow speed {:.3f} +- {:.3f} (run-to-run sd), rise rate {:.4f} +- {:.4f}".format(
              td_ref["restitution"], td_ref["sliding velocity"], td_ref["spin"],
              np.mean([r["flow speed"] for r in ref_runs]),
              np.std([r["flow speed"] for r in ref_runs], ddof=1) if len(seeds) > 1 else math.nan,
              np.mean([r["rise rate"] for r in ref_runs]),
              np.std([r["rise rate"] for r in ref_runs], ddof=1) if len(seeds) > 1 else math.nan))
    hdr = (f"{'variant':10s} {'dt':>7s} {'skin':>4s} {'prec.':>6s} {'cost s/t':>8s} {'restit.':>8s} "
           f"{'v_slide':>8s} {'spin':>8s} {'E drift':>8s} {'flow speed':>17s} "
           f"{'vx prof':>15s} {'w prof':>15s} {'rise rate':>17s}")
    print(hdr)
    for r in rows:
        def pm(q):
            return f"{r[q]:7.2g}+-{r.get(q + ' spread', math.nan):<7.2g}"
        print(f"{r['variant']:10s} {r['dt']:7.2g} {r['skin']:4.2g} {r['precision']:>6s} {r['cost']:8.3g} "
              f"{r['restitution']:8.2g} {r['sliding velocity']:8.2g} {r['spin']:8.2g} "
              f"{r['energy drift']:8.2g} {pm('flow speed'):>17s} {pm('vx profile'):>15s} "
              f"{pm('omega profile'):>15s} {pm('rise rate'):>17s}")
    print("(errors: absolute for restitution, sliding velocity, spin, flow speed and rise rate; "
          "relative RMS for the profiles; E drift = max |E - E0| / <E_kin>; +- = standard error "
          "of the paired difference over the seeds)")

    print("\nObserved order of convergence (slope of log error against log dt, skin 0.3, double):")
    for v in VARIANTS:
        sub = [r for r in rows if r["variant"] == v and r["skin"] == 0.3
               and r["precision"] == "double"]
        d = [r["dt"] for r in sub]
        parts = []
        for q in quantities:
            errs = [r[q] for r in sub]
            if q in ("flow speed", "rise rate", "vx profile", "omega profile"):
                # only errors above twice their spread carry an order
                errs = [e if e > 2 * r.get(q + " spread", 0) else math.nan
                        for e, r in zip(errs, sub)]
            parts.append(f"{q} {order(d, errs):.2f}")
        print(f"  {v:10s} " + ", ".join(parts))

    print("\nPareto front (cost, error) per quantity:")
    for q in quantities:
        pts = [(r["cost"], r[q]) for r in rows]
        front = pareto(pts)
        print(f"  {q:17s} " + "; ".join(f"{rows[k]['variant']} dt={rows[k]['dt']:g} "
                                         f"skin={rows[k]['skin']:g}"
                                         + (" mixed" if rows[k]["precision"] == "mixed" else "")
                                         for k in front))

    # recommendation: the cheapest configuration whose base-scene errors are within two
    # spreads (indistinguishable from the reference) and whose two-disk errors are within
    # 2 % of the reference values
    def acceptable(r):
        ok = all(r[q] <= 2 * r[q + " spread"] + 1e-12 for q in
                 ("flow speed", "rise rate", "vx profile", "omega profile"))
        ok &= r["restitution"] <= 0.02 * abs(td_ref["restitution"])
        ok &= r["spin"] <= 0.02 * td_ref["spin"]
        return ok and math.isfinite(r["cost"])
    good = [r for r in rows if acceptable(r)]
    if good:
        best = min(good, key=lambda r: r["cost"])
        print(f"\nRecommended: {best['variant']} dt = {best['dt']:g} skin = {best['skin']:g} "
              f"precision = {best['precision']} "
              f"(cost {best['cost']:.3g} s per unit time): the cheapest configuration whose "
              f"base-scene observables are within 2 standard errors of the dt = {REF_DT:g} "
              f"ensemble and whose two-disk restitution and spin are within 2 % of the ODE.")
    else:
        print("\nNo configuration meets the acceptance rule (see the table).")

    strides = sorted(set(args.profile_strides) | ({1} if args.profile_strides else set()))
    if strides:
        profile_sampling(states, seeds, ref_runs, strides, args.t_flow, out, runs)

    with open(out / "accuracy.csv", "w", newline="") as fh:
        keys = sorted({k for r in rows for k in r})
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    draw(rows, quantities, out / "error_vs_cost.png", len(seeds), args.t_flow)
    print(f"wrote {out / 'accuracy.csv'} and {out / 'error_vs_cost.png'} "
          f"({time.time() - wall0:.0f} s)")


def profile_sampling(states, seeds, ref_runs, strides, t_flow, out: Path, done: dict):
    """Layer profiles accumulated every k-th step against every step, at the scene's own dt
    and damping variant. The profile sums do not feed back into the dynamics, so the runs
    of one seed follow the same trajectory at every k (checked: flow speed and rise rate
    equal) and their profiles differ only by which steps were sampled. Printed per k: the
    CPU cost against k = 1, that sampling difference (relative RMS over the layers holding
    grains; over the second half of the run and over its last chunk, one record's worth of
    steps), and the error against the dt = 1e-4 reference ensemble, as in the main table.
    Writes profile_stride.csv. ``done``: the main table's runs (every one samples every
    step), reused for k = 1 where they hold the scene's own configuration."""
    sc = _scene({})
    dt, variant, skin = sc.protocol.dt, sc.protocol.damping_velocity, sc.neighbor.skin
    every_step = done.get((variant, dt, skin, "double"))
    runs = {k: (every_step if k == 1 and isinstance(every_step, list) else
                [flow_run(states[sd], sd, dt, variant, skin, t_flow, profile_stride=k)
                 for sd in seeds]) for k in strides}
    base = runs[1]
    same = all(a["flow speed"] == b["flow speed"] and a["rise rate"] == b["rise rate"]
               for k in strides for a, b in zip(runs[k], base))
    cnt = np.nanmean([r["count_layer"] for r in base], axis=0)
    use = cnt >= 1.0

    def sampling(k, key):
        out_ = []
        for a, b in zip(runs[k], base):
            x, y = a[key][use], b[key][use]
            out_.append(math.sqrt(float(np.nanmean((x - y) ** 2)) / float(np.nanmean(y ** 2))))
        return max(out_)

    cost1 = statistics.median(r["cost"] for r in base)
    print(f"\nProfile sampling ({variant}, dt = {dt:g}, {len(seeds)} seeds, t = {t_flow:g}; "
          f"a chunk = {base[0]['steps per chunk']} steps, one record at output.interval = "
          f"{base[0]['steps per chunk']}); same trajectories at every stride: "
          f"{'yes' if same else 'NO'}")
    print(f"{'stride':>6s} {'cost s/t':>8s} {'vs 1':>5s} {'vx, half':>9s} {'vx, chunk':>9s} "
          f"{'w, half':>9s} {'w, chunk':>9s} {'vx prof vs dt=1e-4':>19s}")
    rows = []
    for k in strides:
        cost = statistics.median(r["cost"] for r in runs[k])
        err, spread = profile_error(runs[k], ref_runs, "vx_layer")
        row = {"profile_stride": k, "cost": cost, "cost vs 1": cost / cost1,
               "vx sampling, half": sampling(k, "vx_layer"),
               "vx sampling, chunk": sampling(k, "vx_layer_chunk"),
               "omega sampling, half": sampling(k, "omega_layer"),
               "omega sampling, chunk": sampling(k, "omega_layer_chunk"),
               "vx profile": err, "vx profile spread": spread}
        rows.append(row)
        print(f"{k:6d} {cost:8.3g} {cost / cost1:5.2f} {row['vx sampling, half']:9.2g} "
              f"{row['vx sampling, chunk']:9.2g} {row['omega sampling, half']:9.2g} "
              f"{row['omega sampling, chunk']:9.2g} {err:10.2g}+-{spread:<7.2g}")
    print("(sampling: the largest over the seeds of the relative RMS difference from stride 1 "
          "on the same trajectory; the last column as 'vx prof' in the main table)")
    with open(out / "profile_stride.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return rows


def draw(rows, quantities, path, n_seeds, t_flow):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(16, 7.5))
    marks = {("predicted", 0.3): ("o", "tab:blue"), ("half_step", 0.3): ("s", "tab:red")}
    for ax, q in zip(axes.flat, quantities):
        pts = [(r["cost"], r[q]) for r in rows]
        for r in rows:
            mk, col = (("D", "tab:purple") if r["precision"] == "mixed" else
                       marks.get((r["variant"], r["skin"]), ("^", "tab:green")))
            if not (math.isfinite(r["cost"]) and math.isfinite(r[q])):
                continue
            ax.scatter(r["cost"], max(r[q], 1e-16), marker=mk, color=col)
            ax.annotate(f"{r['dt']:g}" + (f" s{r['skin']:g}" if r["skin"] != 0.3 else ""),
                        (r["cost"], max(r[q], 1e-16)), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")
            sp = r.get(q + " spread")
            if sp is not None and math.isfinite(sp):
                ax.errorbar(r["cost"], max(r[q], 1e-16), yerr=[[0], [2 * sp]], color=col,
                            alpha=0.4, capsize=2)
        front = pareto(pts)
        fr = [pts[k] for k in front if all(map(math.isfinite, pts[k]))]
        if fr:
            ax.plot(*zip(*fr), "k--", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.tick_params(axis="x", which="minor", labelsize=6, labelrotation=45)  # no overlap
        ax.set_title(q, fontsize=10)
        ax.set_xlabel("CPU s per unit simulated time (base scene)")
    axes.flat[0].scatter([], [], marker="o", color="tab:blue", label="predicted")
    axes.flat[0].scatter([], [], marker="s", color="tab:red", label="half_step (default, as the paper)")
    axes.flat[0].scatter([], [], marker="^", color="tab:green", label="predicted, other skin")
    axes.flat[0].scatter([], [], marker="D", color="tab:purple", label="contact.precision = mixed")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"Error against cost; labels = dt; bars = 2 standard errors over {n_seeds} "
                 f"seeds (t = {t_flow:g}); dashed = Pareto front")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
