"""The time-step check against the stability map, on a fine dt scan.

    python scripts/dt_check_map.py [--cases NAME ...]      # ~2 minutes

For each scene (the stability map's 204-grain chute of `scripts/stress_stability.py`,
2 time units of settling and 2 of flow at beta = 20, and a few variants), dt runs up a
geometric scan of 25 values from 1e-4 to 2e-2 (ratio 1.25) until the first failure; the
table gives the largest dt that stayed physical, the smallest that failed, the limit the
check (`sim.stability.dt_limit`) gives and what sets it, and whether the check refuses
every failing dt ("ok"), is more cautious than needed (the ratio of the largest dt that ran
to the limit), or accepts a failing one ("ACCEPTS A FAILING DT"). Exit status 1 if any does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import stress_stability as ss  # noqa: E402

from sim.config import merge, scene_from_dict  # noqa: E402
from sim.stability import dt_limit  # noqa: E402


def cases() -> dict[str, dict]:
    out = {}
    for gam in (0.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0):
        out[f"gamma = {gam:g}"] = ss.small(contact={"gamma_n": gam, "gamma_s": gam})
    for g in (1.0, 30.0, 100.0, 200.0, 300.0, 500.0, 1000.0):
        out[f"g = {g:g}"] = ss.small(protocol={"g": g})
    out["predicted"] = ss.small(protocol={"damping_velocity": "predicted"})
    out["predicted, g = 100"] = ss.small(protocol={"damping_velocity": "predicted", "g": 100.0})
    out["d in [0.5, 1]"] = ss.small(grains={"d_small_min": 0.5})
    out["fill 0.15 (higher band)"] = ss.small(grains={"fill_fraction": 0.15},
                                             chute={"height": 80.0})
    out["gamma = 0, g = 100"] = ss.small(contact={"gamma_n": 0.0, "gamma_s": 0.0},
                                         protocol={"g": 100.0})
    out["2020 grains, L = 75"] = merge(ss.small(), {"grains": {"n_small": 2000, "n_large": 20},
                                                    "chute": {"length": 75.0, "height": 100.0}})
    out["1004 grains, L = 20"] = ss.small(grains={"n_small": 1000}, chute={"height": 150.0})
    return out


def scan(data: dict, dts) -> tuple[float | None, float | None, str]:
    last_ok = None
    for dt in dts:
        r = ss.run_case(merge(data, {"protocol": {"dt": float(dt)}}), 2.0, 2.0)
        if r["outcome"] != "ok":
            return last_ok, float(dt), r["outcome"]
        last_ok = float(dt)
    return last_ok, None, ""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="*", help="only these (names as printed)")
    args = p.parse_args(argv)
    dts = np.geomspace(1e-4, 2e-2, 25)
    bad = 0
    print(f"{'scene':26s} {'ran up to':>10s} {'failed at':>10s} {'check':>10s}  verdict  set by")
    for name, data in cases().items():
        if args.cases and name not in args.cases:
            continue
        ok, fail, how = scan(data, dts)
        limit, why, infeasible = dt_limit(scene_from_dict(data, validate=False))
        if infeasible:
            verdict = "ok" if ok is None else "REFUSES A DT THAT RAN"
            limit_s, why = "none", infeasible
        else:
            limit_s = f"{limit:.3g}"
            verdict = "ACCEPTS A FAILING DT" if fail is not None and limit >= fail else (
                f"x{ok / limit:.2f}" if ok is not None and ok > limit else "ok")
        bad += verdict.isupper()
        print(f"{name:26s} {ok or float('nan'):10.3g} {fail or float('nan'):10.3g} {limit_s:>10s}"
              f"  {verdict:7s}  {why[:90]}" + (f" [{how}]" if how else ""), flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
