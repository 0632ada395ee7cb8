"""Stress cases (longer than the test suite's) and a stability map of dt against gamma_n and g.

    python scripts/stress_stability.py [--quick] [--out results/stability]

Every scene bypasses the validator (``scene_from_dict(..., validate=False)``) and is driven
through `sim.engine.Engine`; "ok" means it ran to the end and stayed physical (checked every
``CHECK_EVERY`` steps: finite, no grain below the base line or above the top wall, grain
count conserved, max overlap <= `sim.engine.MAX_OVERLAP`); otherwise the table shows the
first bad step and the engine's message (status, grain, cure).

The map: each cell is one small chute (200 small + 4 large grains, L = 20) run for a fixed
simulated time (fall and settle for 2 time units, then 2 at beta = 20), so a smaller dt
does more steps. Axes: dt against contact damping (gamma_n = gamma_s, as in the paper) at
g = 10, and dt against g at gamma = 100. The line is `sim.config.stability_dt_limit`, the
estimate the validator enforces. Writes ``stability_map.png`` and ``stability_map.csv``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from sim.config import merge, scene_from_dict, stability_dt_limit
from sim.engine import MAX_OVERLAP, Engine, UnstableRunError
from sim.kernels import status as st

CHECK_EVERY = 100
STATUS_NAMES = {st.TOO_FAST: "too fast", st.NONFINITE: "non-finite", st.BELOW_BASE: "below base",
                st.DEEP_OVERLAP: "deep overlap"}


def small(**sections) -> dict:
    base = {"name": "stress", "seed": 3, "grains": {"n_small": 200, "n_large": 4},
            "chute": {"length": 20.0, "height": 40.0},
            "protocol": {"settle_steps": 0, "steps": 1000}, "output": {"interval": 100}}
    return merge(base, sections)


def wide(**sections) -> dict:
    """A deeper, longer chute (1000 grains, L = 40, ~25 layers) for the long stress runs."""
    return merge(small(grains={"n_small": 1000, "n_large": 10}, chute={"length": 40.0,
                                                                       "height": 80.0}),
                 sections)


def physical_problem(eng: Engine, n0: int) -> str | None:
    s, ch = eng.state, eng.scene.chute
    m = s.n_mobile
    if m != n0:
        return f"grain count {m} != {n0}"
    arrays = (s.x, s.y, s.vx, s.vy) + ((s.omega,) if eng.rotating else ())
    if not all(np.all(np.isfinite(a[:m])) for a in arrays):
        return "non-finite state"
    if ch.base and s.y[:m].min() < 0:
        return f"grain {eng.grain_id(int(np.argmin(s.y[:m])))} below the base"
    if ch.top_wall and np.any(s.y[:m] > ch.height - s.radius[:m] + 1e-9):
        return "grain above the top wall"
    ov = eng.max_overlap()
    if ov > MAX_OVERLAP:
        return f"overlap {ov:.3g} > {MAX_OVERLAP}"
    return None


def run_case(data: dict, t_settle: float, t_flow: float, *, mutate=None) -> dict:
    """Run for a simulated time; returns outcome, step, message and the extremes seen."""
    sc = scene_from_dict(data, validate=False)
    dt = sc.protocol.dt
    n_settle, n_flow = int(round(t_settle / dt)), int(round(t_flow / dt))
    out = {"dt": dt, "limit": stability_dt_limit(sc)[0], "outcome": "ok", "step": None,
           "message": "", "max_overlap": 0.0, "min_y": np.inf, "max_speed": 0.0, "cpu_s": 0.0}
    t0 = time.thread_time()
    try:
        eng = Engine(sc)
        if mutate is not None:
            mutate(eng)
        n0 = eng.state.n_mobile
        done = 0
        while done < n_settle + n_flow:
            if done == n_settle:
                eng.tilt()
            k = min(CHECK_EVERY, (n_settle if done < n_settle else n_settle + n_flow) - done)
            eng.advance(k)
            done += k
            s = eng.state
            m = s.n_mobile
            out["max_overlap"] = max(out["max_overlap"], eng.max_overlap())
            out["min_y"] = min(out["min_y"], float(s.y[:m].min()))
            out["max_speed"] = max(out["max_speed"], float(np.hypot(s.vx[:m], s.vy[:m]).max()))
            bad = physical_problem(eng, n0)
            if bad:
                out.update(outcome="unphysical", step=eng.step, message=bad)
                break
    except UnstableRunError as exc:
        name = ", ".join(v for k, v in STATUS_NAMES.items() if exc.status & k)
        out.update(outcome=name, step=exc.step, message=str(exc))
    out["cpu_s"] = time.thread_time() - t0
    return out


def fliers(eng: Engine) -> None:
    s = eng.state
    top = np.argsort(s.y[: s.n_mobile])[-50:]
    s.vy[top] = 60.0
    s.vx[top] = 5.0


def base_row(data: dict, y: float, n: int = 30) -> dict:
    L = data["chute"]["length"]
    return merge(data, {"grains": {"explicit": [dict(x=(k + 0.37) * L / n, y=y)
                                                for k in range(n)]}})


def overlapping_pairs(data: dict, overlap: float, n: int = 15) -> dict:
    L = data["chute"]["length"]
    grains = []
    for k in range(n):
        x = (k + 0.2) * L / n
        grains += [dict(x=x, y=5.0), dict(x=x + 1.0 - overlap, y=5.0)]
    return merge(data, {"grains": {"explicit": grains}})


def stress_cases(quick: bool):
    t = 0.3 if quick else 1.0
    return [  # (name, data, settle time, flow time, mutate)
        ("default (1010 grains)", wide(), 20 * t, 20 * t, None),
        ("dt = 5e-3 (under the estimate)", wide(protocol={"dt": 5e-3}), 20 * t, 20 * t, None),
        ("dt = 2e-2", wide(protocol={"dt": 2e-2}), 20 * t, 20 * t, None),
        ("gamma = 1e4, dt = 1e-3", wide(contact={"gamma_n": 1e4, "gamma_s": 1e4}), 5 * t, 5 * t, None),
        ("gamma = 1e4, dt = 5e-5", wide(contact={"gamma_n": 1e4, "gamma_s": 1e4},
                                        protocol={"dt": 5e-5}), 2 * t, 2 * t, None),
        ("g = 100", wide(protocol={"g": 100.0}), 10 * t, 10 * t, None),
        ("g = 1000, dt = 1e-4", wide(protocol={"g": 1000.0, "dt": 1e-4}), 2 * t, 2 * t, None),
        ("beta = 60 (runaway)", wide(protocol={"beta_deg": 60.0}), 20 * t, 20 * t, None),
        ("beta = 89 (runaway)", wide(protocol={"beta_deg": 89.0}), 20 * t, 10 * t, None),
        ("d in [0.2, 1], dt = 1e-3", wide(grains={"d_small_min": 0.2}), 10 * t, 10 * t, None),
        ("d in [0.2, 1], dt = 1e-4", wide(grains={"d_small_min": 0.2}, protocol={"dt": 1e-4}),
         5 * t, 5 * t, None),
        ("intruder D = 8", wide(grains={"n_large": 1, "d_large": 8.0}), 20 * t, 20 * t, None),
        ("pressed into base (y = 0.5)", base_row(wide(), 0.5), 5 * t, 5 * t, None),
        ("pressed into base (y = 0.15)", base_row(wide(), 0.15), 5 * t, 5 * t, None),
        ("initial overlap 0.35", overlapping_pairs(wide(), 0.35), 5 * t, 5 * t, None),
        ("initial overlap 0.6", overlapping_pairs(wide(), 0.6), 5 * t, 5 * t, None),
        ("high fliers (vy = 60), wall at 50", wide(chute={"height": 50.0},
                                                   grains={"fill_fraction": 0.5}),
         10 * t, 10 * t, fliers),
    ]


def stability_map(quick: bool):
    dts = np.geomspace(1e-4, 2e-2, 6 if quick else 10)
    gammas = [0.0, 10.0, 100.0, 1e3, 1e4] if not quick else [10.0, 100.0, 1e3]
    gs = [1.0, 10.0, 100.0, 1000.0] if not quick else [10.0, 100.0, 1000.0]
    t_settle, t_flow = (1.0, 1.0) if quick else (2.0, 2.0)
    rows = []
    for gam in gammas:
        for dt in dts:
            r = run_case(small(contact={"gamma_n": gam, "gamma_s": gam}, protocol={"dt": dt}),
                         t_settle, t_flow)
            rows.append(dict(axis="gamma", value=gam, g=10.0, gamma=gam, **r))
    for g in gs:
        for dt in dts:
            r = run_case(small(protocol={"dt": dt, "g": g}), t_settle, t_flow)
            rows.append(dict(axis="g", value=g, g=g, gamma=100.0, **r))
    return rows


def draw_map(rows, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"ok": "tab:green", "too fast": "tab:red", "deep overlap": "tab:orange",
              "below base": "tab:purple", "non-finite": "black", "unphysical": "tab:brown"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, axis, label in ((axes[0], "gamma", "gamma_n = gamma_s (g = 10)"),
                            (axes[1], "g", "g (gamma_n = gamma_s = 100)")):
        sub = [r for r in rows if r["axis"] == axis]
        vals = sorted({r["value"] for r in sub})
        ypos = {v: k for k, v in enumerate(vals)}
        seen = set()
        for r in sub:
            c = colors.get(r["outcome"], "gray")
            lab = r["outcome"] if r["outcome"] not in seen else None
            seen.add(r["outcome"])
            ax.scatter(r["dt"], ypos[r["value"]], c=c, s=90, marker="s", label=lab)
        lim = {r["value"]: r["limit"] for r in sub}
        ax.plot([lim[v] for v in vals], [ypos[v] for v in vals], "k--", label="validator limit")
        ax.axvline(1e-3, color="gray", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yticks(range(len(vals)), [f"{v:g}" for v in vals])
        ax.set_xlabel("dt")
        ax.set_ylabel(label)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("Stability map: 204 grains, L = 20, 2 time units of settling + 2 of flow at "
                 "beta = 20")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="shorter runs, coarser map (~1 min)")
    p.add_argument("--out", default="results/stability")
    p.add_argument("--no-map", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    print(f"{'case':36s} {'outcome':14s} {'step':>7s} {'max ov':>7s} {'min y':>6s} "
          f"{'max |v|':>8s} {'cpu s':>6s}")
    for name, data, ts, tf, mutate in stress_cases(args.quick):
        r = run_case(data, ts, tf, mutate=mutate)
        step = "" if r["step"] is None else str(r["step"])
        print(f"{name:36s} {r['outcome']:14s} {step:>7s} {r['max_overlap']:7.3f} "
              f"{r['min_y']:6.3f} {r['max_speed']:8.2f} {r['cpu_s']:6.1f}")
        if r["outcome"] != "ok":
            print(f"    {r['message']}")
        sys.stdout.flush()
    if args.no_map:
        return
    rows = stability_map(args.quick)
    with open(out / "stability_map.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["axis", "value", "g", "gamma", "dt", "limit", "outcome",
                                           "step", "max_overlap", "min_y", "max_speed", "cpu_s"],
                           extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    draw_map(rows, out / "stability_map.png")
    print(f"\nStability map (largest stable dt; validator estimate in brackets):")
    for axis in ("gamma", "g"):
        for v in sorted({r["value"] for r in rows if r["axis"] == axis}):
            sub = [r for r in rows if r["axis"] == axis and r["value"] == v]
            ok = [r["dt"] for r in sub if r["outcome"] == "ok"]
            first_bad = min([r["dt"] for r in sub if r["outcome"] != "ok"], default=np.nan)
            print(f"  {axis:5s} = {v:8g}: largest ok dt {max(ok, default=np.nan):.3g}, first failing "
                  f"{first_bad:.3g}  [{sub[0]['limit']:.3g}]")
    print(f"wrote {out / 'stability_map.png'} and {out / 'stability_map.csv'}")


if __name__ == "__main__":
    main()
