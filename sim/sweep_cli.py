"""``sim-sweep``: run sweep specs (TOML) on dask.distributed, resuming finished work.

    sim-sweep sweeps/fig10_polydisperse.toml --out runs/       # local: one worker per core
    sim-sweep sweeps/*.toml --out runs/ --quick                # the quick variants
    sim-sweep SPEC.toml --out /shared/runs --scheduler tcp://10.0.0.5:8786
    sim-sweep SPEC.toml --out runs/ --list                     # show the runs and their state

Exit status: 0 when every run is complete, 1 when some failed (the others still ran),
2 for a bad spec or bad arguments, 130 when interrupted (finished runs are kept and skipped
next time).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim.sweep import MODES, PILE, SweepError, default_workers, file_states, load_sweep, run_sweeps


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-sweep", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("specs", nargs="+", help="sweep spec TOML file(s)")
    p.add_argument("--out", "-o", default="runs", help="output root; a sweep writes "
                   "OUT/<sweep name>/<run>.nc (default: runs)")
    p.add_argument("--scheduler", help="address of a running dask scheduler "
                   "(tcp://host:port); default: a LocalCluster on this machine")
    p.add_argument("--workers", type=int, default=None,
                   help=f"LocalCluster worker processes, one thread each (default: one per "
                        f"core, here {default_workers()})")
    p.add_argument("--mode", choices=MODES, default="full", help="full (default) or quick: "
                   "the spec's [quick] table merged over it")
    p.add_argument("--quick", action="store_const", const="quick", dest="mode",
                   help="same as --mode quick")
    p.add_argument("--no-reuse", action="store_true", help="do not hard-link completed runs "
                   "of the same scene found elsewhere under --out")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a scene value in every run, after the "
                   "spec (e.g. --set protocol.steps=5000)")
    p.add_argument("--seeds", type=int, help="seeds 1..N per point, replacing the spec's")
    p.add_argument("--no-settle-once", dest="settle_once", action="store_const", const=False,
                   default=None, help="every run settles its own pile (the specs' "
                   "settle_once = true shares one pile a seed between the slopes)")
    p.add_argument("--list", action="store_true", help="list the runs and their state; run "
                   "nothing")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress display")
    return p


def parse_overrides(texts: list[str]) -> dict:
    """["protocol.steps=5000", ...] -> {"protocol.steps": 5000} (values in TOML syntax)."""
    import tomllib

    out = {}
    for text in texts:
        if "=" not in text:
            raise SystemExit(f"sim-sweep: error: --set {text!r} must look like KEY=VALUE")
        key, raw = (t.strip() for t in text.split("=", 1))
        try:
            out[key] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = raw
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    extra = parse_overrides(args.overrides)
    if args.workers is not None and args.workers < 1:
        print("sim-sweep: error: --workers must be at least 1", file=sys.stderr)
        return 2
    sweeps, problems = [], []
    for spec in args.specs:
        try:
            sweeps.append(load_sweep(spec, args.out, mode=args.mode, extra_set=extra,
                                     seeds=args.seeds, settle_once=args.settle_once))
        except SweepError as exc:
            problems += [f"{spec}: {p}" for p in exc.problems]
    names = [s.name for s in sweeps]
    for n in set(names):
        if names.count(n) > 1:
            problems.append(f"two specs share the sweep name {n!r}")
    if problems:
        for line in problems:
            print(f"sim-sweep: error: {line}", file=sys.stderr)
        return 2
    if args.list:
        for sw in sweeps:
            items = [*sw.piles, *sw.runs]
            states = file_states([(r.path, r.key) for r in items])
            piles = f", {len(sw.piles)} settled piles" if sw.piles else ""
            print(f"# {sw.name}: {sw.description} ({len(sw.runs)} runs{piles}, {sw.out_dir})")
            for run in items:
                state, detail = states[run.path]
                label = f"{run.label} (pile)" if run.role == PILE else run.label
                print(f"{label:40s} {state:11s} {run.key} {detail}")
        return 0
    try:
        report = run_sweeps(sweeps, scheduler=args.scheduler, n_workers=args.workers,
                            progress=not args.quiet, reuse=not args.no_reuse,
                            out_root=Path(args.out))
    except KeyboardInterrupt:
        print("sim-sweep: interrupted; completed runs are kept and will be skipped next time",
              file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"sim-sweep: error: {exc}", file=sys.stderr)
        return 2
    c = report.count
    piles = c("completed", role=PILE)
    print(f"sim-sweep: {c('completed') - piles} run, {c('skipped')} already complete, "
          f"{c('linked')} reused, {len(report.failed)} failed"
          + (f", {piles} settled piles made" if piles else "") + f", in {report.wall_s:.1f} s"
          + (f" on {report.n_workers} worker threads" if report.n_workers else ""),
          file=sys.stderr)
    for o in report.failed:
        print(f"sim-sweep: FAILED {o.run.sweep}/{o.run.label} ({o.run.path}): {o.reason}",
              file=sys.stderr)
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
