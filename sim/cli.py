"""``sim-run``: run one scene into one CF NetCDF dataset.

    sim-run --out runs/b20.nc                       # base case, beta = 20
    sim-run --preset fig5 --out runs/fig5.nc
    sim-run --scene my.toml --set beta_deg=17 --set contact.mu=0.3 --steps 50000 --seed 7
    sim-run --list-presets

Every problem of the scene is reported (one line each, naming the key and the allowed
range) before any work starts; exit status 2 for bad input, 1 for a run that went unstable
(its records are kept), 130 for an interrupted run (kept, marked "interrupted").
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import signal
import sys
import time
from pathlib import Path

from sim.config import ConfigError, Scene, load_scene_data, merge, parse_assignment, scene_from_dict
from sim.presets import list_presets, preset_data

DEFAULT_PRESET = "base"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sim-run", description="Run a 2D granular chute-flow scene and write a CF NetCDF dataset.")
    p.add_argument("--out", "-o", help="output dataset (default: runs/<scene>_b<beta>_s<seed>.nc)")
    p.add_argument("--scene", help="scene TOML file (applied on top of the preset)")
    p.add_argument("--preset", help=f"built-in scene (default: {DEFAULT_PRESET}); see --list-presets")
    p.add_argument("--list-presets", action="store_true", help="list the built-in scenes and exit")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene value, e.g. --set beta_deg=17 or --set contact.mu=0.3")
    p.add_argument("--steps", type=str, help="measured steps after the tilt (protocol.steps)")
    p.add_argument("--seed", type=str, help="random seed (part of the scene)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.add_argument("--show-scene", action="store_true", help="print the resolved scene as JSON and exit")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    return p


def resolve_scene(args) -> Scene:
    """Preset, then scene file, then --set / --steps / --seed; validated as a whole."""
    data = preset_data(args.preset or DEFAULT_PRESET)
    if args.scene:
        data = merge(data, load_scene_data(args.scene))
    problems = []
    for text in args.overrides:
        try:
            data = merge(data, parse_assignment(text))
        except ConfigError as exc:
            problems += exc.problems
    if problems:
        raise ConfigError(problems)
    if args.steps is not None:
        data = merge(data, parse_assignment(f"protocol.steps={args.steps}"))
    if args.seed is not None:
        data = merge(data, parse_assignment(f"seed={args.seed}"))
    return scene_from_dict(data)


def default_out(scene: Scene) -> Path:
    return Path("runs") / f"{scene.name}_b{scene.protocol.beta_deg:g}_s{scene.seed}.nc"


def _check_output(out: Path, force: bool) -> bool:
    """Refuse to clobber, and find an unwritable place before any work starts.

    Returns whether the run may overwrite (--force, or the user said yes at the prompt)."""
    part = Path(str(out) + ".part")
    if not force:
        for path in (out, part):
            if path.exists():
                if sys.stdin.isatty() and sys.stderr.isatty():
                    answer = input(f"sim-run: {path} exists. Overwrite? [y/N] ").strip().lower()
                    if answer in ("y", "yes"):
                        force = True
                        continue
                raise FileExistsError(f"{path} exists; pass --force to overwrite it, or choose another --out")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PermissionError(f"cannot create the output folder {parent}: {exc.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise PermissionError(f"the output folder {parent} is not writable")
    return force


class _Progress:
    """tqdm bar on a terminal; otherwise a plain line every 10% (for batch logs)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar = None
        self.start = time.perf_counter()
        self.last_report = -1
        self.interactive = sys.stderr.isatty()

    def __call__(self, step: int, total: int) -> None:
        if self.quiet or total <= 0:
            return
        if self.interactive:
            if self.bar is None:
                from tqdm import tqdm

                self.bar = tqdm(total=total, unit="step", unit_scale=True, file=sys.stderr,
                                dynamic_ncols=True, smoothing=0.1)
            self.bar.update(step - self.bar.n)
            return
        decile = int(10 * step / total)
        if decile > self.last_report:
            self.last_report = decile
            elapsed = time.perf_counter() - self.start
            rate = step / elapsed if elapsed > 0 else math.nan
            eta = (total - step) / rate if rate > 0 else math.nan
            print(f"sim-run: step {step}/{total} ({100 * step / total:.0f}%), {rate:.0f} steps/s, "
                  f"ETA {eta:.0f} s", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _terminate(signum, frame):  # SIGTERM stops like Ctrl-C: cleanly, marked interrupted
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.list_presets:
        for name, text in list_presets().items():
            print(f"{name:14s} {text}")
        return 0
    try:
        scene = resolve_scene(args)
    except ConfigError as exc:
        for line in exc.problems:
            print(f"sim-run: error: {line}", file=sys.stderr)
        return 2
    if args.show_scene:
        print(scene.to_json())
        return 0
    out = Path(args.out) if args.out else default_out(scene)
    try:
        overwrite = _check_output(out, args.force)
    except (FileExistsError, PermissionError) as exc:
        print(f"sim-run: error: {exc}", file=sys.stderr)
        return 2

    # Imported here so that --help, --list-presets and input errors stay instant.
    from sim.engine import UnstableRunError
    from sim.simulation import Simulation

    progress = _Progress(args.quiet)
    command = "sim-run " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    sim = Simulation(scene, out, overwrite=overwrite, command_line=command, progress=progress)
    previous = signal.signal(signal.SIGTERM, _terminate)
    start = time.perf_counter()
    try:
        path = sim.run()
    except ValueError as exc:  # placement impossible, and similar setup problems
        progress.close()
        print(f"sim-run: error: {exc}", file=sys.stderr)
        return 2
    except UnstableRunError as exc:
        progress.close()
        kept = sim.writer.n_records if sim.writer else 0
        print(f"sim-run: {exc}\nsim-run: {kept} records were kept in {out} (run_status = failed)",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        progress.close()
        kept = sim.writer.n_records if sim.writer else 0
        print(f"\nsim-run: interrupted; {kept} records were kept in {out} (run_status = interrupted)",
              file=sys.stderr)
        return 130
    except OSError as exc:
        progress.close()
        kept = sim.writer.n_records if sim.writer else 0
        print(f"sim-run: error writing {out}: {exc}; {kept} records were synced before it",
              file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
    progress.close()
    if not args.quiet:
        wall = time.perf_counter() - start
        steps = scene.protocol.settle_steps + scene.protocol.steps
        n = sim.engine.state.n_mobile
        print(f"sim-run: wrote {path} ({sim.writer.n_records} records, {steps} steps in {wall:.1f} s, "
              f"{wall / max(steps, 1) / n * 1e9:.0f} ns per grain-step incl. setup)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
