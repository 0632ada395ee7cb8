"""``sim-run``: run one scene into one CF NetCDF dataset.

    sim-run --out runs/b20.nc                       # base case, beta = 20
    sim-run --preset fig5 --out runs/fig5.nc
    sim-run --scene my.toml --set beta_deg=17 --set contact.mu=0.3 --steps 50000 --seed 7
    sim-run --list-presets
    sim-run --resume runs/b20.nc                    # continue a killed or interrupted run
    sim-run --extend runs/b20.nc --steps 200000     # run a finished run 200000 steps longer
    sim-run --from runs/b20.nc --out again.nc       # rerun a dataset's scene exactly
    sim-run --initial-state runs/b20.nc@100 --set beta=24 --out b24.nc   # from its state

Every problem of the scene is reported (one line each, naming the key and the allowed
range) before any work starts; exit status 2 for bad input, 1 for a run that went unstable
(its records are kept), 130 for an interrupted run (kept, marked "interrupted"; resumable).

The first Ctrl-C or SIGTERM stops the run at the end of the interval in progress, with a
record and a checkpoint, so `--resume` loses nothing; a second one stops at once.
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

from sim.checkpoint import DEFAULT_CHECKPOINT_EVERY
from sim.config import (ConfigError, Problems, Scene, load_scene_data, merge, parse_assignment,
                        scene_from_dict, scene_toml, validate_scene)
from sim.presets import list_presets, preset_data
from sim.runfiles import RunFiles, final_name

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
    p.add_argument("--from", dest="from_dataset", metavar="DATASET",
                   help="take the scene of an existing dataset (its scene_json) instead of a "
                        "preset; --scene and --set apply on top")
    p.add_argument("--initial-state", metavar="RUN.nc[@TIME]",
                   help="start from the state of every grain (and the base) of a run file at "
                        "its record at TIME (default: its last record), under that run's "
                        "scene with --scene and --set on top; no settling unless "
                        "protocol.settle_steps is set")
    p.add_argument("--resume", metavar="OUT",
                   help="continue the killed, interrupted or failed run whose dataset is OUT "
                        "(from its checkpoint OUT.ckpt); takes no scene options")
    p.add_argument("--extend", metavar="OUT",
                   help="continue the completed (or stopped) run OUT for --steps more measured "
                        "steps in the same file, bit for bit as one longer run")
    p.add_argument("--allow-inexact", action="store_true",
                   help="with --extend: continue a state saved by other software or on another "
                        "machine (the result then differs from one longer run; the dataset "
                        "records it)")
    p.add_argument("--checkpoint-every", type=str, default=None, metavar="N",
                   help="intervals (records) between checkpoints; 0: only at the start, "
                        "after the first record and after the last (default %d)"
                        % DEFAULT_CHECKPOINT_EVERY)
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.add_argument("--mkdir", action="store_true",
                   help="create the folder of --out if it does not exist")
    p.add_argument("--show-scene", nargs="?", const="json", choices=("json", "toml"),
                   help="print the resolved scene (JSON, or TOML that --scene reads back) and "
                        "exit")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="one line per event, record and checkpoint on stderr")
    return p


def resolve_scene(args) -> tuple[Scene, dict]:
    """Preset (or --from dataset, or --initial-state run), then scene file, then --set /
    --steps / --seed; validated as a whole, every problem reported at once. Returns the
    scene and how the run starts: ``{"attrs": ...}`` for --from, ``{"parent": ...}`` for
    --initial-state."""
    start: dict = {}
    parent = None
    if args.initial_state:
        given = [flag for name, flag in (("from_dataset", "--from"), ("preset", "--preset"))
                 if getattr(args, name)]
        if given:
            raise ConfigError([f"--initial-state gives the scene (its run's, with --scene and "
                               f"--set on top); drop {', '.join(given)}"])
        from sim.initial_state import child_scene_data, read_parent

        parent = read_parent(args.initial_state)
        data = child_scene_data(parent)
        start["parent"] = parent
    elif args.from_dataset:
        if args.preset:
            raise ConfigError(["--from and --preset both give the scene; use one"])
        data, start["attrs"] = _scene_data_of_dataset(args.from_dataset)
    else:
        data = preset_data(args.preset or DEFAULT_PRESET)
    if args.scene:
        data = merge(data, load_scene_data(args.scene))
    problems = Problems()
    assignments = list(args.overrides)
    assignments += [f"protocol.steps={args.steps}"] if args.steps is not None else []
    assignments += [f"seed={args.seed}"] if args.seed is not None else []
    for text in assignments:
        try:
            data = merge(data, parse_assignment(text))
        except ConfigError as exc:
            problems += exc.problems
            problems.keys.add("--set")
    if parent is None:
        return scene_from_dict(data, problems=problems), start
    from sim.initial_state import (check_grains, exact_reason, grains_of_record,
                                   locked_changes, start_load)

    scene = scene_from_dict(data, validate=False, problems=problems)
    for line in locked_changes(parent, scene) or check_grains(parent, scene):
        problems.add("grains", line)
    validate_scene(scene, problems, load=start_load(parent))
    if exact_reason(parent, scene) is not None:
        grains_of_record(parent, scene)  # ConfigError naming the option that stores them
    return scene, start


def _scene_data_of_dataset(path: str) -> tuple[dict, dict]:
    """The scene data of a dataset for --from (checked in a subprocess first: a corrupt
    file cannot hang or crash sim-run), and the attributes naming it as the parent."""
    import json

    from sim.runfile_probe import RunFileProblem, run_file_info

    try:
        info = run_file_info(path)
    except RunFileProblem as exc:
        raise ConfigError([f"--from {exc.path}: {exc.reason}"]) from None
    text = info.attrs.get("scene_json")
    if not isinstance(text, str):
        raise ConfigError([f"--from {path}: the file has no scene_json attribute (not written "
                           f"by sim-run?)"])
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ConfigError([f"--from {path}: scene_json is not valid JSON: {exc}"]) from None
    if not isinstance(data, dict):
        raise ConfigError([f"--from {path}: scene_json is not a table of sections"])
    from sim.provenance import differences

    changed = differences(info.attrs)
    if changed:
        print(f"sim-run: warning: {path} was written by other software ({'; '.join(changed)}); "
              "the rerun may differ from it", file=sys.stderr)
    return data, {"parent_run_id": str(info.attrs.get("run_id", "")),
                  "parent_path": os.path.abspath(path)}


def _parse_checkpoint_every(text: str | None) -> int:
    if text is None:
        return DEFAULT_CHECKPOINT_EVERY
    try:
        value = int(text)
    except ValueError:
        raise ConfigError([f"--checkpoint-every = {text!r} must be an integer >= 0"]) from None
    if value < 0:
        raise ConfigError([f"--checkpoint-every = {value} must be an integer >= 0"])
    return value


def _parse_extra_steps(text: str | None) -> int:
    if text is None:
        raise ConfigError(["--extend needs --steps N: the measured steps to add"])
    try:
        value = int(text)
    except ValueError:
        raise ConfigError([f"--steps = {text!r} must be an integer >= 1 (the measured steps "
                           f"to add)"]) from None
    if value < 1:
        raise ConfigError([f"--steps = {value} must be an integer >= 1 (the measured steps to "
                           f"add)"])
    return value


def _check_space(scene: Scene, out: Path) -> None:
    """Refuse a run whose dataset (estimated) cannot fit on its disk."""
    from sim.diskspace import estimated_output_bytes, free_bytes

    parent = out.parent if str(out.parent) else Path(".")
    free = free_bytes(parent)
    if free is None:
        return
    need = estimated_output_bytes(scene)
    if need > free:
        raise OSError(f"the run needs about {_size(need)} for {out} and its checkpoints, but "
                      f"only {_size(free)} is free on {parent}; free some space or choose "
                      f"another --out")


def _size(n: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"  # pragma: no cover


def default_out(scene: Scene) -> Path:
    return Path("runs") / f"{scene.name}_b{scene.protocol.beta_deg:g}_s{scene.seed}.nc"


def _check_output(out: Path, force: bool, mkdir: bool) -> bool:
    """Refuse to clobber, and find a missing or unwritable place before any work starts.

    Returns whether the run may overwrite (--force, or the user said yes at the prompt)."""
    part = RunFiles(out).part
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
    if not parent.is_dir():
        if not mkdir:
            raise FileNotFoundError(f"the output folder {parent} does not exist; create it or "
                                    f"pass --mkdir")
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise PermissionError(f"cannot create the output folder {parent}: "
                                  f"{exc.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise PermissionError(f"the output folder {parent} is not writable")
    return force


def _one_line(text) -> str:
    """`text` with control characters (newlines in a key or a path) escaped: every error
    stays one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def _error(message) -> None:
    print(f"sim-run: error: {_one_line(message)}", file=sys.stderr)


class _Progress:
    """Settling and measuring counted apart: a tqdm bar each on a terminal; otherwise a
    plain line every 10 % of each (for batch logs)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar = None
        self.interactive = sys.stderr.isatty()
        self.phase: str | None = None
        self.last_report = -1
        self.first: tuple[int, float] | None = None  # (done, time) of the phase's first report

    def __call__(self, phase: str, done: int, total: int) -> None:
        if self.quiet or total <= 0:
            return
        if phase != self.phase:
            self.close()
            self.phase, self.last_report, self.first = phase, -1, None
        if self.first is None:  # a resumed run starts late: rates count from here
            self.first = (done, time.perf_counter())
        what = "settling" if phase == "settle" else "measured"
        if self.interactive:
            if self.bar is None:
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=f"sim-run: {what}", unit="step",
                                unit_scale=True, file=sys.stderr, dynamic_ncols=True,
                                smoothing=0.1, initial=done)
            self.bar.update(done - self.bar.n)
            return
        decile = int(10 * done / total)
        if decile > self.last_report:
            self.last_report = decile
            first_done, first_time = self.first
            elapsed = time.perf_counter() - first_time
            rate = (done - first_done) / elapsed if elapsed > 0 and done > first_done else math.nan
            eta = (total - done) / rate if rate > 0 else math.nan
            speed = f"{rate:.0f} steps/s, ETA {eta:.0f} s" if math.isfinite(rate) else "starting"
            print(f"sim-run: {what} step {done}/{total} ({100 * done / total:.0f}%), {speed}",
                  file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _first_compilation(scene: Scene) -> Path | None:
    """The kernel cache folder when the kernels this scene runs are not in it yet (they
    are then compiled, once per version of the kernel sources and machine), else None."""
    import numba

    import sim.kernels._jit  # noqa: F401 - sets numba.config.CACHE_DIR for this version

    # one run loop (sim.kernels.advance.advance) for every variant: its index file lists
    # the compiled variants, so this says "cached" once any variant is
    cache = Path(numba.config.CACHE_DIR)
    if cache.is_dir() and any(cache.rglob("advance.advance-*.nbi")):
        return None
    return cache


class _Signals:
    """SIGINT / SIGTERM during a run: the first asks the run to stop at the end of the
    interval in progress (record, checkpoint, run_status = interrupted); a second one
    stops at once (KeyboardInterrupt)."""

    def __init__(self, sim, quiet: bool):
        self.sim, self.quiet = sim, quiet
        self.previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame):
        w = self.sim.writer
        if w is not None and w.closed:  # the run has ended: the process is about to exit
            return
        if self.sim.stop_requested:
            if self.sim.in_critical:  # never inside a write: the stop is moments away
                return
            raise KeyboardInterrupt(f"signal {signum}")
        self.sim.request_stop(signum)
        if not self.quiet:
            print(f"\nsim-run: {signal.Signals(signum).name}: stopping after the interval in "
                  "progress (again to stop at once)", file=sys.stderr, flush=True)


_SCENE_OPTIONS = {"scene": "--scene", "preset": "--preset", "overrides": "--set",
                  "steps": "--steps", "seed": "--seed", "from_dataset": "--from", "out": "--out",
                  "force": "--force", "show_scene": "--show-scene",
                  "initial_state": "--initial-state", "mkdir": "--mkdir"}


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # before the run started (or after it ended)
        print("\nsim-run: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.list_presets:
        for name, text in list_presets().items():
            print(f"{name:14s} {text}")
        return 0
    continuing = args.resume or args.extend
    try:
        checkpoint_every = _parse_checkpoint_every(args.checkpoint_every)
        if args.resume and args.extend:
            raise ConfigError(["--resume and --extend both name the run to continue; use one"])
        if args.allow_inexact and not args.extend:
            raise ConfigError(["--allow-inexact goes with --extend"])
        if continuing:
            flag = "--resume" if args.resume else "--extend"
            given = [f for name, f in _SCENE_OPTIONS.items() if getattr(args, name)
                     and not (name == "steps" and args.extend)]
            if given:
                hint = (f" (to run it longer: sim-run --extend {args.resume} --steps N)"
                        if args.resume and "--steps" in given else "")
                raise ConfigError([f"{flag} takes the scene and the output from the run "
                                   f"itself; drop {', '.join(given)}{hint}"])
            extra_steps = _parse_extra_steps(args.steps) if args.extend else 0
            scene, start_info = None, {}
        else:
            scene, start_info = resolve_scene(args)
    except ConfigError as exc:
        for line in exc.problems:
            _error(line)
        return 2
    except Exception as exc:  # a gap in the validation must not become a traceback
        _error(f"cannot resolve the scene: {type(exc).__name__}: {exc}")
        return 2
    if args.show_scene:
        print(scene_toml(scene) if args.show_scene == "toml" else scene.to_json())
        return 0

    # Imported here so that --help, --list-presets and input errors stay instant.
    from sim.resume import AlreadyCompleteError, ResumeError, extend, resume
    from sim.simulation import FreshStart, Simulation

    progress = _Progress(args.quiet)
    log = (lambda msg: print(f"sim-run: {msg}", file=sys.stderr, flush=True)) if args.verbose \
        else None
    command = "sim-run " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    common = dict(command_line=command, progress=progress, log=log,
                  checkpoint_every=checkpoint_every)
    if continuing:
        out = final_name(continuing)
        try:
            sim = (extend(out, extra_steps, allow_inexact=args.allow_inexact, **common)
                   if args.extend else resume(out, **common))
        except AlreadyCompleteError as exc:
            print(f"sim-run: {exc}", file=sys.stderr)
            return 0
        except ResumeError as exc:
            _error(exc)
            return 2
        scene = sim.scene
    else:
        out = Path(args.out) if args.out else default_out(scene)
        try:
            overwrite = _check_output(out, args.force, args.mkdir or not args.out)
            _check_space(scene, out)
        except OSError as exc:  # exists, missing folder, unwritable, too little space
            _error(exc)
            return 2
        if "parent" in start_info:
            from sim.initial_state import StateStart

            begin = StateStart(start_info["parent"])
        else:
            begin = FreshStart(start_info.get("attrs"))
        sim = Simulation(scene, out, overwrite=overwrite, start=begin, **common)
    if not args.quiet and (cache := _first_compilation(scene)) is not None:
        print(f"sim-run: compiling the kernels (once for this version and machine, about a "
              f"minute; cached in {cache})", file=sys.stderr, flush=True)
    start = time.perf_counter()
    with _Signals(sim, args.quiet):  # until main returns: a late signal must not kill it
        return _run(sim, args, scene, out, start)


def _run(sim, args, scene, out: Path, start: float) -> int:
    from datasets.writer import OutputLockedError
    from sim.diskspace import OutputError
    from sim.engine import UnstableRunError
    from sim.resume import AlreadyCompleteError, ResumeError

    progress = sim.progress
    try:
        path = sim.run()
    except OutputLockedError as exc:
        progress.close()
        _error(exc)
        return 2
    except AlreadyCompleteError as exc:
        progress.close()
        print(f"sim-run: {exc}", file=sys.stderr)
        return 0
    except ResumeError as exc:
        progress.close()
        _error(exc)
        return 2
    except ConfigError as exc:  # a state that cannot serve the scene after all
        progress.close()
        for line in exc.problems:
            _error(line)
        return 2
    except (ValueError, FileExistsError) as exc:  # placement impossible, a racing writer
        progress.close()
        _error(exc)
        return 2
    except UnstableRunError as exc:
        progress.close()
        print(f"sim-run: {exc}\nsim-run: {_kept(sim, out)} (run_status = failed)",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        progress.close()
        print(f"\nsim-run: interrupted; {_kept(sim, out)} (run_status = interrupted); "
              f"continue with: sim-run --resume {shlex.quote(str(out))}", file=sys.stderr)
        return 130
    except OutputError as exc:
        progress.close()
        _error(exc)
        print(f"sim-run: {_kept_after_failure(sim, out)}; {_checkpoint_note(sim, out)}",
              file=sys.stderr)
        return 1
    except OSError as exc:
        progress.close()
        _error(f"writing {out} failed: {exc}; {_kept(sim, out)}")
        return 1
    progress.close()
    if not args.quiet:
        wall = time.perf_counter() - start
        first = sim.resumed_from_step if sim.resumed_from_step is not None else sim.settle_from
        steps = sim.engine.step - first
        n = sim.engine.state.n_mobile
        how = "" if sim.resumed_from_step is None else (
            f"extended from step {first}, " if args.extend else f"resumed at step {first}, ")
        print(f"sim-run: wrote {path} ({sim.writer.n_records} records, {how}{steps} steps in "
              f"{wall:.1f} s, {wall / max(steps, 1) / n * 1e9:.0f} ns per grain-step incl. setup)",
              file=sys.stderr)
    return 0


def _kept(sim, out: Path) -> str:
    """Where the records of a stopped run are, and how many."""
    kept = sim.records_synced
    part = RunFiles(out).part
    where = out if out.exists() and not part.exists() else part if part.exists() else out
    return f"{kept} record{'s were' if kept != 1 else ' was'} kept in {where}"


def _kept_after_failure(sim, out: Path) -> str:
    """As _kept, after a failed write: HDF5 may have left the dataset unreadable, so look
    (in a child process)."""
    from sim.runfile_probe import RunFileProblem, run_file_info

    part = RunFiles(out).part
    where = part if part.exists() else out
    if not where.exists():
        return "no dataset is left"
    try:
        info = run_file_info(where)
    except RunFileProblem as exc:
        return (f"{where} is unreadable after the failed write ({exc.reason}); --resume sets "
                f"it aside and runs the scene again (the same result)")
    n = info.n_records
    return f"{n} record{'s are' if n != 1 else ' is'} readable in {where}"


def _checkpoint_note(sim, out: Path) -> str:
    if sim.checkpoint_records is None:
        return "no checkpoint was written: run it again with --force once the cause is fixed"
    n = sim.checkpoint_records
    return (f"the checkpoint {sim.checkpoint_file} (step {sim.checkpoint_step}) covers {n} "
            f"record{'s' if n != 1 else ''}: fix the cause (free space?) and continue with: "
            f"sim-run --resume {shlex.quote(str(out))}")


if __name__ == "__main__":
    sys.exit(main())
