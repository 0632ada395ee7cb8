"""The protocol (settle, tilt, measure) of one run and its checkpoints.

Order of one run (docs/model.md, Protocol):
  1. start: place the grains (chute horizontal) and create ``OUT.part`` with the static
     variables (`FreshStart`); or continue a stopped run (`sim.resume`); or take the grains
     from a saved state (`sim.initial_state`);
  2. settle for ``protocol.settle_steps`` steps with vertical gravity (no records);
  3. tilt: gravity rotated by beta; t = 0 and the downstream distance start here;
  4. write a record at t = 0, then one every ``output.interval`` steps until
     ``protocol.steps`` measured steps are done; the layer profiles of a record average
     every ``profile_stride``-th step of the interval that ends at it (`sim.samplers`);
  5. close: ``run_status`` = completed / interrupted / "failed: ...", rename to ``OUT``.
Python wakes only at records: between them one kernel call advances the whole interval.
Each record is synced to disk, so a crash loses at most the interval in progress.

Checkpoints (`sim.checkpoint`): before the dataset is created (the scene and the initial
state), after the t = 0 record, every ``checkpoint_every`` intervals (settling ones
included), and after the last record, the complete state is saved to ``OUT.ckpt``, right
after the dataset is synced. The last one stays with the completed run: its final state,
from which ``--extend`` continues it bit for bit and ``--initial-state`` starts exactly.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import time
import uuid
from pathlib import Path
from typing import Callable

import numpy as np

from datasets import cf, schema
from datasets.writer import OutputLock, RunLayout, RunWriter
from sim import __version__, faults
from sim.checkpoint import (DEFAULT_CHECKPOINT_EVERY, ENGINE_PREFIX, PHASE_INIT, PHASE_MEASURE,
                            PHASE_SETTLE, PHASE_START, SIM_PREFIX, remove_checkpoint,
                            write_checkpoint)
from sim.config import ConfigError, Scene, scene_from_dict
from sim.diskspace import OutputError, check_room, estimated_output_bytes, failure_message
from sim.engine import Engine, UnstableRunError
from sim.provenance import continuation_record, provenance_attributes
from sim.runfiles import RunFiles
from sim.samplers import record_values, static_values

__all__ = ["FreshStart", "OutputError", "Simulation", "Start", "dataset_attributes",
           "estimated_output_bytes", "new_run_id", "scene_of_dataset"]

# Records between 'flush' entries in the event log (every record is synced; logging each
# one would bury the other events).
FLUSH_EVENT_EVERY = 100
# Seconds between looks at a stop request while a run holds at a fault point.
_HOLD_POLL_S = 0.05
# Phases of the progress callback: progress(phase, done, total).
SETTLE, MEASURE = "settle", "measure"


def new_run_id() -> str:
    """A fresh run id: every run file has its own (kept by --resume and --extend)."""
    return uuid.uuid4().hex


def dataset_attributes(scene: Scene, command_line: str, run_id: str) -> dict:
    ch = scene.chute
    attrs = {
        "title": f"Granular chute flow, scene '{scene.name}', beta = {scene.protocol.beta_deg:g} deg",
        "seed": scene.seed,
        "scene_json": scene.to_json(),
        "run_id": run_id,
        "command_line": command_line,
        "software_version": __version__,
        "rotation": scene.rotating,
        "dt": scene.protocol.dt,
        "layer_width": scene.output.layer_width,
        "chute_length": ch.length,
        "base_diameter": ch.base_diameter,
        "base_pitch": ch.base_pitch,
        **provenance_attributes(),
    }
    attrs.update(scene_parameter_attributes(scene))
    return attrs


def scene_parameter_attributes(scene: Scene) -> dict:
    """The ``param_<section>_<key>`` attributes of a scene."""
    return {schema.PARAM_PREFIX + key: value for key, value in scene.flat_params().items()
            if key != "seed"}


def scene_of_dataset(attrs: dict, path: str | os.PathLike = "") -> Scene:
    """The scene a dataset was run with (its ``scene_json``), validated."""
    text = attrs.get("scene_json")
    if not isinstance(text, str):
        raise ConfigError([f"{path}: no scene_json attribute: not written by sim-run?"])
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ConfigError([f"{path}: scene_json is not valid JSON: {exc}"]) from None
    try:
        return scene_from_dict(data)
    except ConfigError as exc:
        raise ConfigError([f"{path}: its scene_json: {p}" for p in exc.problems]) from None


class Start:
    """How a run begins: `begin` gives the Simulation its engine and its writer (and the
    phase of the protocol it is in)."""

    def begin(self, sim: Simulation) -> None:
        raise NotImplementedError


class FreshStart(Start):
    """The scene's own placement, from step 0; `attrs` are added to the dataset's (a rerun
    of another dataset's scene names it: ``parent_run_id``, ``parent_path``)."""

    def __init__(self, attrs: dict | None = None):
        self.attrs = dict(attrs or {})

    def begin(self, sim: Simulation) -> None:
        sim.create(Engine(sim.scene), attrs=self.attrs)


class Simulation:
    """One run of a scene into one dataset. ``run()`` returns the final path.

    ``start`` says how it begins (default `FreshStart`; `sim.resume.resume` and
    `sim.resume.extend` continue a stopped or finished run, `sim.initial_state` starts
    from a saved state). ``checkpoint_every``: intervals (records, or settling intervals)
    between checkpoints; with 0 only the initial one, the one after the t = 0 record and
    the final one are written. While `run` works, the output is locked
    (`datasets.writer.OutputLock`): a second process writing the same ``out`` is refused.
    `request_stop` (from a signal handler) ends the run at the next record boundary with a
    fresh checkpoint, ``run_status = "interrupted"``, and a KeyboardInterrupt; a
    KeyboardInterrupt raised directly does the same without the fresh checkpoint.
    ``progress(phase, done, total)`` is called after every interval, with phase
    ``"settle"`` (steps of settling) or ``"measure"`` (measured steps).
    """

    def __init__(self, scene: Scene, out: str | Path, *, overwrite: bool = False,
                 command_line: str = "",
                 progress: Callable[[str, int, int], None] | None = None,
                 log: Callable[[str], None] | None = None,
                 checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
                 start: Start | None = None, run_id: str | None = None):
        if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) \
                or checkpoint_every < 0:
            raise ValueError(f"checkpoint_every = {checkpoint_every!r} must be an integer >= 0")
        self.scene = scene
        self.files = RunFiles(out)
        self.out = self.files.out
        self.checkpoint_file = self.files.checkpoint
        self.overwrite = overwrite
        self.command_line = command_line or " ".join(sys.argv)
        self.progress = progress
        self.log = log or (lambda msg: None)
        self.checkpoint_every = checkpoint_every
        self.start = start or FreshStart()
        self.run_id = run_id or new_run_id()
        self.engine: Engine | None = None
        self.writer: RunWriter | None = None
        self.records_synced = 0          # records known to be on disk
        self.checkpoint_records: int | None = None  # records covered by the last checkpoint
        self.checkpoint_step: int | None = None
        self.resumed_from_step: int | None = None
        # what the start decided (checkpointed, so that a resume keeps it):
        self.settle_from = 0                             # step where settling begins
        self.settle_until = scene.protocol.settle_steps  # step where it ends (the tilt)
        self.settles = scene.protocol.settle_steps > 0   # whether this run settles itself
        self.extra_attrs: dict = {}                      # parent_*, pile_*, scene_key
        self.start_note = ""                             # added to the run_start event
        self._phase = PHASE_START
        self._since_checkpoint = 0
        self._stop_signal: int | None = None
        self._critical = 0  # depth of writes in progress (see in_critical)
        self._checkpoint_size = 0
        self._x_tilt: np.ndarray | None = None
        self._rebuilds_seen = 0
        self._lock = OutputLock(self.out)

    @classmethod
    def resume(cls, out: str | Path, **kwargs) -> Simulation:
        """`sim.resume.resume`: continue the unfinished run whose dataset is ``out``."""
        from sim.resume import resume

        return resume(out, **kwargs)

    # --- creating the dataset -------------------------------------------------------------
    def open(self) -> None:
        """Place the grains and create the dataset (what `FreshStart` does), for drivers
        that step the engine themselves (scripts/bench_step.py)."""
        self.create(Engine(self.scene))

    def create(self, engine: Engine, *, attrs: dict | None = None, note: str = "") -> None:
        """Create the dataset for the run that `engine` starts (its static part and the
        run_start event). `attrs` are added to the dataset's; `note` to its run_start.

        A first checkpoint (phase "init": the scene, the initial state and the start's
        decisions) is written before the dataset is created, replacing any stale one: a
        run killed from then on can be resumed, if only by starting again from it."""
        sc = self.scene
        self.engine = eng = engine
        self.extra_attrs = dict(attrs or {})
        self.start_note = note
        layout = RunLayout(n_grain=eng.state.n_mobile, n_layer=eng.n_layers,
                           n_base=eng.base_x.size, rotation=sc.rotating,
                           grain_fields=sc.grain_fields, stress=bool(sc.output.stress))
        self._phase = PHASE_INIT
        self._checkpoint()
        with self._writing("the dataset header"):
            self.writer = RunWriter.create(
                self.out, layout,
                {**dataset_attributes(sc, self.command_line, self.run_id), **self.extra_attrs},
                overwrite=self.overwrite)
        faults.reached("dataset-created")
        self._phase = PHASE_START
        try:
            with self._writing("the static variables"):
                self.writer.write_static(**static_values(eng, sc))
            self._event("run_start", f"scene '{sc.name}', seed {sc.seed}, {eng.state.n_mobile} "
                                     f"grains, {eng.base_x.size} base disks"
                                     + (f"; {note}" if note else ""))
        except BaseException as exc:
            self._close_quietly(f"{schema.RUN_STATUS_FAILED_PREFIX}: {type(exc).__name__}: {exc}")
            raise

    # --- the protocol ----------------------------------------------------------------------
    def run(self) -> Path:
        """Run (or, after `resume`, continue) the protocol; returns the final path."""
        self._lock.acquire()
        try:
            return self._drive()
        finally:
            self._lock.release()

    def _drive(self) -> Path:
        pr, o = self.scene.protocol, self.scene.output
        try:
            self.start.begin(self)
            eng = self.engine
            self._honour_stop()
            if self._phase == PHASE_START:
                if self.settles:
                    self._event("settle_start", f"{self.settle_until - self.settle_from} steps "
                                                f"with vertical gravity")
                    eng.accumulate_profiles = False
                self._phase = PHASE_SETTLE
            if self._phase == PHASE_SETTLE:
                while eng.step < self.settle_until:
                    eng.advance(min(o.interval, self.settle_until - eng.step))
                    self._at_step()
                    self._report(SETTLE, eng.step - self.settle_from,
                                 self.settle_until - self.settle_from)
                    self._boundary(finished=False)
                if self.settles:
                    self._event("settle_end", f"settled; surface height {eng.surface_height():.4g}")
                self.tilt()
                self._phase = PHASE_MEASURE
                self._record()
                self._checkpoint()
                self._honour_stop()
            while (done := eng.step - eng.tilt_step) < pr.steps:
                eng.advance(min(o.interval, pr.steps - done))
                self._at_step()
                self._record()
                done = eng.step - eng.tilt_step
                self._report(MEASURE, done, pr.steps)
                self._boundary(finished=done >= pr.steps)
            if self.checkpoint_step != eng.step or self.checkpoint_records != self.writer.n_records:
                self._checkpoint()  # the final state, kept with the completed run
            self._event("run_end", "completed")
            path = self._close(schema.RUN_STATUS_COMPLETED)
            faults.reached("closed")
            return path
        except UnstableRunError as exc:
            self._end(f"{schema.RUN_STATUS_FAILED_PREFIX}: {exc}", str(exc))
            remove_checkpoint(self.checkpoint_file)  # resuming would fail the same way
            raise
        except KeyboardInterrupt:
            by = (signal.Signals(self._stop_signal).name if self._stop_signal else
                  "the user or a signal")
            self._end(schema.RUN_STATUS_INTERRUPTED, f"interrupted by {by}")
            raise
        except OutputError as exc:
            self._end(f"{schema.RUN_STATUS_FAILED_PREFIX}: {exc}", str(exc))
            raise
        except BaseException as exc:
            self._end(f"{schema.RUN_STATUS_FAILED_PREFIX}: {type(exc).__name__}: {exc}",
                      f"{type(exc).__name__}: {exc}")
            raise

    def tilt(self) -> None:
        """Step 3 of the protocol: rotate gravity, start the clock and the distances."""
        eng = self.engine
        eng.tilt()
        eng.accumulate_profiles = True
        eng.take_profiles()  # start the first interval empty
        self._event("tilt", f"gravity rotated to beta = {self.scene.protocol.beta_deg:g} deg")
        self._x_tilt = eng.unwrapped_x().copy()
        self._rebuilds_seen = eng.rebuilds

    def request_stop(self, signum: int = signal.SIGINT) -> None:
        """Stop at the next record boundary (with a checkpoint) and mark the run
        interrupted; safe to call from a signal handler."""
        self._stop_signal = signum

    @property
    def stop_requested(self) -> bool:
        return self._stop_signal is not None

    @property
    def in_critical(self) -> bool:
        """Whether a write to the dataset or the checkpoint is in progress: a signal
        handler should not raise then (the stop comes at the next boundary anyway)."""
        return self._critical > 0

    @property
    def phase(self) -> str:
        return self._phase

    def _at_step(self) -> None:
        """The 'step' fault point; a HOLD there waits, reporting progress, for a stop."""
        eng = self.engine
        if faults.reached("step", step=eng.step) == faults.HOLD:
            while not self.stop_requested:
                self._report(MEASURE if eng.tilt_step is not None else SETTLE, 0, 0)
                time.sleep(_HOLD_POLL_S)

    # --- checkpoints --------------------------------------------------------------------
    def _boundary(self, *, finished: bool) -> None:
        """After an interval: checkpoint when due or when a stop was asked for."""
        self._since_checkpoint += 1
        due = self.checkpoint_every and self._since_checkpoint >= self.checkpoint_every
        if not finished and (due or self.stop_requested):
            self._checkpoint()
        if not finished:
            self._honour_stop()

    def _honour_stop(self) -> None:
        if self.stop_requested:
            raise KeyboardInterrupt(f"signal {self._stop_signal}")

    def _checkpoint(self) -> None:
        eng, w = self.engine, self.writer
        initial = self._phase == PHASE_INIT
        with self._writing("the checkpoint"):
            if not initial:
                w.sync()
                self.records_synced = w.n_records
            arrays, scalars = eng.checkpoint_state()
            stored = {f"{ENGINE_PREFIX}{k}": v for k, v in arrays.items()}
            sim_state = {"settle_from": self.settle_from, "settle_until": self.settle_until,
                         "settles": self.settles, "attrs": self.extra_attrs,
                         "start_note": self.start_note}
            if self._x_tilt is not None:
                stored[f"{SIM_PREFIX}x_tilt"] = self._x_tilt
                sim_state["rebuilds_seen"] = int(self._rebuilds_seen)
            meta = {
                "phase": self._phase,
                "n_records": 0 if initial else w.n_records,
                "n_events": 0 if initial else w.n_events,
                "step": eng.step,
                "time": eng.time,
                "run_id": self.run_id,
                "scene_json": self.scene.to_json(),
                "engine": scalars,
                "simulation": sim_state,
                "software_version": __version__,
                "provenance": continuation_record(),
                "written_at": cf.utc_now(),
            }
            if not initial:
                self._check_room("the checkpoint")
            size = write_checkpoint(self.checkpoint_file, stored, meta)
            self._checkpoint_size = size
        n = meta["n_records"]
        self.checkpoint_records = None if initial else n
        self.checkpoint_step = eng.step
        self._since_checkpoint = 0
        self.log(f"[checkpoint] step {eng.step}: {n} records, {size / 1e6:.2f} MB in "
                 f"{self.checkpoint_file}")

    def restore(self, ckpt) -> None:
        """Put the engine and the simulation's own state back from a checkpoint (whose
        scene is this one's, up to its length). ValueError if it does not fit."""
        eng = self.engine
        eng.restore_state(*ckpt.engine_state(), same_scene=True)
        sim_state = ckpt.meta.get("simulation", {})
        key = f"{SIM_PREFIX}x_tilt"
        self._x_tilt = ckpt.arrays[key].copy() if key in ckpt.arrays else None
        self._rebuilds_seen = int(sim_state.get("rebuilds_seen", 0))
        self.settle_from = int(sim_state.get("settle_from", 0))
        self.settle_until = int(sim_state.get("settle_until", self.scene.protocol.settle_steps))
        self.settles = bool(sim_state.get("settles", self.settle_until > self.settle_from))
        self.extra_attrs = dict(sim_state.get("attrs", {}))
        self.start_note = str(sim_state.get("start_note", ""))
        self._phase = ckpt.phase

    def _check_room(self, what: str) -> None:
        check_room(self.files, self.writer.layout, self._checkpoint_size, what,
                   records_synced=self.records_synced,
                   checkpoint_records=self.checkpoint_records)

    # --- closing ------------------------------------------------------------------------
    def _close(self, status: str) -> Path:
        with self._writing("the end of the dataset"):
            return self.writer.close(status)

    def _end(self, status: str, message: str) -> None:
        """Log run_end and close with `status`, as far as the disk allows (errors here
        must not hide the one that ended the run)."""
        w = self.writer
        if w is None or w.closed:
            return
        try:
            self._event("run_end", message)
        except Exception:
            pass
        self._close_quietly(status)

    def _close_quietly(self, status: str) -> None:
        try:
            self.writer.close(status)
        except Exception:
            pass

    # --- helpers ------------------------------------------------------------------------
    @contextlib.contextmanager
    def _writing(self, what: str):
        """Turn a failed write into OutputError saying what was saved."""
        self._critical += 1
        try:
            yield
        except OutputError:
            raise
        except (OSError, RuntimeError) as exc:
            if isinstance(exc, FileExistsError):
                raise
            raise OutputError(failure_message(self.files, what, exc),
                              records_synced=self.records_synced,
                              checkpoint_records=self.checkpoint_records) from exc
        finally:
            self._critical -= 1

    def _report(self, phase: str, done: int, total: int) -> None:
        if self.progress is not None:
            self.progress(phase, done, total)

    def _event(self, kind: str, message: str) -> None:
        eng = self.engine
        with self._writing(f"the '{kind}' event"):
            self.writer.log_event(kind, message, time=eng.time, step=eng.step)
            self.writer.sync()
        self.records_synced = self.writer.n_records
        self.log(f"[{kind}] t = {eng.time:.4g}: {message}")

    def _record(self) -> None:
        eng, w = self.engine, self.writer
        values = record_values(eng, self.scene, self._x_tilt, self._rebuilds_seen)
        self._rebuilds_seen = eng.rebuilds
        with self._writing(f"record {w.n_records}"):
            self._check_room(f"record {w.n_records}")
            k = w.append(time=eng.time, step=eng.step, **values)
            faults.reached("record-appended")
            w.sync()
            self.records_synced = k + 1
            if (k + 1) % FLUSH_EVENT_EVERY == 0:
                w.log_event("flush", f"{k + 1} records on disk", time=eng.time, step=eng.step)
        faults.reached("record-synced")
        self.log(f"[record] {k} synced: t = {eng.time:.4g}, step {eng.step}")
