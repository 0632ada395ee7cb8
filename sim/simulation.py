"""The protocol (settle, tilt, measure) and the samplers, writing one run dataset.

Order of one run (MODEL.md, Protocol):
  1. place the grains (chute horizontal) and create ``OUT.part`` with the static variables;
  2. settle for ``protocol.settle_steps`` steps with vertical gravity (no records);
  3. tilt: gravity rotated by beta; t = 0 and the downstream distance start here;
  4. write a record at t = 0, then one every ``output.interval`` steps until
     ``protocol.steps`` measured steps are done; the layer profiles of a record average
     every ``profile_stride``-th step of the interval that ends at it;
  5. close: ``run_status`` = completed / interrupted / "failed: ...", rename to ``OUT``.
Python wakes only at records: between them one kernel call advances the whole interval.
Each record is synced to disk, so a crash loses at most the interval in progress.

Checkpoints and restarts (`sim.checkpoint`): before the dataset is created (the scene and
the initial state), after the t = 0 record and every ``checkpoint_every`` intervals
(settling ones included) the complete state is saved to ``OUT.ckpt``, right after the
dataset is synced. `Simulation.resume` continues a killed, interrupted or failed run from
it: the dataset is cut back to the records and events it held at the checkpoint, a
"restart" event is logged, and the run goes on making exactly the kernel calls it would
have made, so the finished dataset is bit for bit the one of an uninterrupted run (its
event log has the restart entries in addition).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import signal
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from datasets import cf, schema
from datasets.writer import OutputLock, RunLayout, RunWriter, part_path_for
from sim import __version__
from sim.checkpoint import (DEFAULT_CHECKPOINT_EVERY, FOREIGN, LOCKED, PHASE_INIT,
                            PHASE_MEASURE, PHASE_SETTLE, PHASE_START, UNREADABLE,
                            CheckpointError, RunFileInfo, RunFileProblem, checkpoint_path,
                            read_checkpoint, remove_checkpoint, run_file_info, write_checkpoint)
from sim.config import ConfigError, Scene, scene_from_dict
from sim.engine import Engine, UnstableRunError
from sim.provenance import differences, provenance_attributes
from sim.runfile_probe import ProbeError, prepare_resume

# Records between 'flush' entries in the event log (every record is synced; logging each
# one would bury the other events).
FLUSH_EVENT_EVERY = 100


def run_id(scene: Scene) -> str:
    """Stable id of a scene + seed: the same run always gets the same id."""
    return hashlib.sha256(scene.to_json().encode()).hexdigest()[:16]


def dataset_attributes(scene: Scene, command_line: str) -> dict:
    ch = scene.chute
    attrs = {
        "title": f"Granular chute flow, scene '{scene.name}', beta = {scene.protocol.beta_deg:g} deg",
        "seed": scene.seed,
        "scene_json": scene.to_json(),
        "run_id": run_id(scene),
        "command_line": command_line,
        "software_version": __version__,
        "rotation": scene.rotating,
        "dt": scene.protocol.dt,
        "layer_width": scene.output.layer_width,
        "chute_length": ch.length,
        "base_diameter": ch.base_diameter,
        "base_spacing": ch.base_pitch,
        **provenance_attributes(),
    }
    for key, value in scene.flat_params().items():
        if key != "seed":
            attrs[schema.PARAM_PREFIX + key] = value
    return attrs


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


def estimated_output_bytes(scene: Scene) -> int:
    """Rough size of the dataset plus two checkpoints (for the free-space check)."""
    g, pr, o = scene.grains, scene.protocol, scene.output
    n = len(g.explicit) if g.explicit else g.n_small + g.n_large
    n_base = scene.chute.n_base
    n_layers = max(int(math.ceil(scene.chute.height / o.layer_width)), 1)
    n_records = pr.steps // o.interval + 1 + (1 if pr.steps % o.interval else 0)
    per_record = 8 * (n * len(scene.grain_fields) + n_layers * (5 if scene.rotating else 4) + 16)
    checkpoint = 8 * (40 * (n + n_base) + 5 * n_layers) + 64 * 1024
    return int(1.05 * n_records * per_record + 2 * checkpoint + 256 * 1024)


class OutputError(OSError):
    """Writing the dataset or the checkpoint failed (full disk, file size limit, I/O
    error). ``records_synced`` were safely on disk before it; ``checkpoint_records`` is the
    record count of the last checkpoint (None if none was written)."""

    def __init__(self, message: str, *, records_synced: int, checkpoint_records: int | None):
        super().__init__(message)
        self.records_synced = records_synced
        self.checkpoint_records = checkpoint_records

    def __str__(self) -> str:
        return self.args[0]


class ResumeError(RuntimeError):
    """A run that cannot be resumed; the message says why and what to do."""


class AlreadyCompleteError(ResumeError):
    """`resume` of a run that has completed: nothing to do."""


class Simulation:
    """One run of a scene into one dataset. ``run()`` returns the final path.

    `Simulation.resume(out)` instead continues the unfinished run whose dataset is ``out``.
    ``checkpoint_every``: intervals (records, or settling intervals) between checkpoints;
    with 0 only the initial one and the one after the t = 0 record are written. While
    `run` works, the output is locked (`datasets.writer.OutputLock`): a second process
    writing the same ``out`` is refused. `request_stop` (from a signal handler) ends the run
    at the next record boundary with a fresh checkpoint, ``run_status = "interrupted"``,
    and a KeyboardInterrupt; a KeyboardInterrupt raised directly does the same without the
    fresh checkpoint.
    """

    def __init__(self, scene: Scene, out: str | Path, *, overwrite: bool = False,
                 command_line: str = "", progress: Callable[[int, int], None] | None = None,
                 log: Callable[[str], None] | None = None,
                 checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY):
        if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) \
                or checkpoint_every < 0:
            raise ValueError(f"checkpoint_every = {checkpoint_every!r} must be an integer >= 0")
        self.scene = scene
        self.out = Path(out)
        self.overwrite = overwrite
        self.command_line = command_line or " ".join(sys.argv)
        self.progress = progress
        self.log = log or (lambda msg: None)
        self.checkpoint_every = checkpoint_every
        self.engine: Engine | None = None
        self.writer: RunWriter | None = None
        self.checkpoint_file = checkpoint_path(self.out)
        self.records_synced = 0          # records known to be on disk
        self.checkpoint_records: int | None = None  # records covered by the last checkpoint
        self.checkpoint_step: int | None = None
        self.resumed_from_step: int | None = None
        self._resuming = False
        self._phase = PHASE_START
        self._since_checkpoint = 0
        self._stop_signal: int | None = None
        self._critical = 0  # depth of writes in progress (see in_critical)
        self._checkpoint_size: int | None = None
        self._lock = OutputLock(self.out)

    # --- resuming -----------------------------------------------------------------------
    @classmethod
    def resume(cls, out: str | Path, **kwargs) -> Simulation:
        """A Simulation that continues the unfinished run whose dataset is ``out`` (or
        ``out.part``); the scene comes from its checkpoint or, without one, from the
        dataset (the run then starts again from step 0). Call `run` to continue.

        Raises AlreadyCompleteError if the run has completed, ResumeError if there is
        nothing to resume or the files cannot be used (the message says why).
        """
        out = Path(os.fspath(out).removesuffix(".part"))
        source = _resume_source(out)
        ckpt_file = checkpoint_path(out)
        if ckpt_file.exists():
            ckpt = _checkpoint_or_resume_error(ckpt_file, out)
            try:
                scene = scene_from_dict(json.loads(ckpt.meta["scene_json"]))
            except (ConfigError, ValueError) as exc:
                raise ResumeError(f"cannot resume {out}: the scene of the checkpoint "
                                  f"{ckpt_file} is not valid here: {exc}") from None
        elif source is None:
            raise ResumeError(f"nothing to resume: none of {out}, {part_path_for(out)} and "
                              f"{ckpt_file} exists; start the run again")
        else:
            info = _info_or_resume_error(source)
            _refuse_finished(info)
            try:
                scene = scene_of_dataset(info.attrs, source)
            except ConfigError as exc:
                raise ResumeError(f"cannot resume {out}: {exc.problems[0]}") from None
        kwargs.setdefault("command_line", " ".join(sys.argv))
        sim = cls(scene, out, overwrite=True, **kwargs)
        sim._resuming = True
        return sim

    def _reopen(self) -> None:
        """Under the lock: cut the dataset back to the checkpoint and restore the state."""
        out, part = self.out, part_path_for(self.out)
        source = _resume_source(out)
        if not self.checkpoint_file.exists():
            if source is None:
                raise ResumeError(f"nothing to resume: neither {out} nor {part} exists")
            _refuse_finished(_info_or_resume_error(source))
            self._start_over(f"resumed without a checkpoint ({self.checkpoint_file} is "
                             f"missing): the run starts again from step 0")
            return
        ckpt = _checkpoint_or_resume_error(self.checkpoint_file, out)
        if ckpt.phase == PHASE_INIT:
            # Stopped before its first record or settling interval: nothing to keep.
            self._start_over("resumed before the first checkpoint of the run: it starts "
                             "again from step 0")
            return
        if source is None:
            raise ResumeError(f"cannot resume {out}: the checkpoint {self.checkpoint_file} "
                              f"exists but neither {out} nor {part} does; start the run again "
                              f"with --force")
        try:
            with self._writing(f"the resumed dataset {part}"):
                result = prepare_resume(source, part, n_records=ckpt.n_records,
                                        n_events=ckpt.n_events, run_id=ckpt.meta["run_id"])
        except ProbeError as exc:
            Path(f"{part}.tmp").unlink(missing_ok=True)  # a copy the reader did not finish
            if exc.kind != UNREADABLE:
                hint = {LOCKED: "; is another program writing it?",
                        FOREIGN: "; it is not a dataset sim-run can continue"}.get(exc.kind, "")
                raise ResumeError(f"cannot resume from {exc.path}: {exc.reason}{hint}") from None
            # e.g. a write that failed for want of space: HDF5 left an end-of-file address
            # beyond the data. The run is deterministic, so starting again gives the same
            # dataset; the broken file is kept aside, not deleted.
            aside = Path(f"{source}.unreadable")
            os.replace(source, aside)
            self._start_over(f"resumed, but {source.name} was unreadable ({exc.reason}); it "
                             f"was moved to {aside.name} and the run starts again from step 0 "
                             f"(same scene and seed: the same result)")
            return
        info = RunFileInfo.from_probe(source, result)
        if info.status == schema.RUN_STATUS_COMPLETED:
            remove_checkpoint(self.checkpoint_file)  # stale: the run ended after writing it
        _refuse_finished(info)
        problems = []
        if info.attrs.get("run_id") != ckpt.meta["run_id"] or \
                info.attrs.get("scene_json") != ckpt.meta["scene_json"]:
            problems.append(f"the checkpoint {self.checkpoint_file} belongs to another run "
                            f"(run_id {ckpt.meta['run_id']}, the file's is "
                            f"{info.attrs.get('run_id')})")
        if ckpt.n_records > info.n_records or ckpt.n_events > info.n_events:
            problems.append(f"the checkpoint counts {ckpt.n_records} records and "
                            f"{ckpt.n_events} events, but {source} holds only "
                            f"{info.n_records} and {info.n_events}")
        if "copy_error" in result:
            problems.append(f"copying its first {ckpt.n_records} records failed: "
                            f"{result['copy_error']}")
        if result.get("copy_problems"):
            problems.append(f"its records before the checkpoint are damaged: "
                            f"{'; '.join(result['copy_problems'])}")
        expected_step = ckpt.meta.get("step") if ckpt.phase == PHASE_MEASURE else None
        if result.get("copied") and expected_step is not None and \
                result.get("copy_last_step") != expected_step:
            problems.append(f"its record {ckpt.n_records - 1} is at step "
                            f"{result.get('copy_last_step')}, the checkpoint at {expected_step}")
        if problems or not result.get("copied"):
            Path(f"{part}.tmp").unlink(missing_ok=True)
            raise ResumeError(f"cannot resume {out}: {'; '.join(problems) or 'copy not made'}; "
                              f"start the run again with --force")
        earlier = info.event_kinds[ckpt.n_events:].count(schema.EVENT_KINDS["restart"])
        with self._writing(f"the resumed dataset {part}"):
            if source == out:
                out.unlink()  # superseded by the .part: it holds all of it up to the checkpoint
            self.writer = w = RunWriter.reopen(part)
            now = cf.utc_now()
            w.set_attributes(date_modified=now,
                             history=cf.history_line(self.command_line, when=now))
        eng = self.engine = Engine(self.scene)
        try:
            eng.restore_state({k[len("engine:"):]: v for k, v in ckpt.arrays.items()
                               if k.startswith("engine:")}, ckpt.meta["engine"])
        except ValueError as exc:
            self._close_quietly(f"{schema.RUN_STATUS_FAILED_PREFIX}: cannot resume: {exc}")
            raise ResumeError(f"cannot resume {out}: {exc}") from None
        sim_state = ckpt.meta.get("simulation", {})
        if "sim:x_tilt" in ckpt.arrays:
            self._x_tilt = ckpt.arrays["sim:x_tilt"].copy()
        if "rebuilds_seen" in sim_state:
            self._rebuilds_seen = int(sim_state["rebuilds_seen"])
        self._phase = ckpt.phase
        self.records_synced = self.checkpoint_records = ckpt.n_records
        self.resumed_from_step = self.checkpoint_step = eng.step
        dropped = (info.n_records - ckpt.n_records, info.n_events - ckpt.n_events)
        changed = differences(ckpt.meta.get("provenance", {}))
        how = {"running": "was killed or crashed", "interrupted": "was interrupted"}.get(
            info.status, f"ended with run_status '{info.status}'")
        message = (f"resumed from the checkpoint at step {eng.step} "
                   f"({_n(ckpt.n_records, 'record')}, {_n(ckpt.n_events, 'event')}); the "
                   f"previous process {how}; the {_n(dropped[0], 'record')} and "
                   f"{_n(dropped[1], 'event')} written after the checkpoint were dropped (the "
                   f"records are written again, the same)")
        if earlier:
            message += (f"; {earlier} later restart{'s' if earlier > 1 else ''} from this "
                        f"checkpoint, stopped before their next checkpoint, went with them")
        if changed:
            message += "; software differs from the checkpoint's: " + ", ".join(changed)
        self._event("restart", message)

    def _start_over(self, reason: str) -> None:
        self.resumed_from_step = 0
        self.open()
        self._event("restart", reason)

    # --- protocol -----------------------------------------------------------------------
    def open(self) -> None:
        """Place the grains and create the dataset with its static part (steps 1 of run).

        A first checkpoint (phase "init", the scene and the initial state) is written before
        the dataset is created, replacing any stale one: a run killed from then on can be
        resumed, if only by starting again."""
        sc = self.scene
        eng = self.engine = Engine(sc)
        n_mobile = eng.state.n_mobile
        layout = RunLayout(n_grain=n_mobile, n_layer=eng.n_layers, n_base=eng.base_x.size,
                           rotation=sc.rotating, grain_fields=sc.grain_fields)
        self._phase = PHASE_INIT
        self._checkpoint()
        with self._writing("the dataset header"):
            self.writer = RunWriter.create(self.out, layout,
                                           dataset_attributes(sc, self.command_line),
                                           overwrite=self.overwrite)
        self._phase = PHASE_START
        try:
            self._write_static()
            self._event("run_start", f"scene '{sc.name}', seed {sc.seed}, {n_mobile} grains, "
                                     f"{eng.base_x.size} base disks")
        except BaseException as exc:
            self._close_quietly(f"{schema.RUN_STATUS_FAILED_PREFIX}: {type(exc).__name__}: {exc}")
            raise

    def run(self) -> Path:
        """Run (or, after `resume`, continue) the protocol; returns the final path."""
        self._lock.acquire()
        try:
            return self._drive()
        finally:
            self._lock.release()

    def _drive(self) -> Path:
        sc = self.scene
        pr, o = sc.protocol, sc.output
        total = pr.settle_steps + pr.steps
        try:
            if self._resuming:
                self._reopen()
            else:
                self.open()
            eng = self.engine
            self._honour_stop()
            if self._phase == PHASE_START:
                if pr.settle_steps:
                    self._event("settle_start", f"{pr.settle_steps} steps with vertical gravity")
                    eng.accumulate_profiles = False
                self._phase = PHASE_SETTLE
            if self._phase == PHASE_SETTLE:
                while eng.step < pr.settle_steps:
                    eng.advance(min(o.interval, pr.settle_steps - eng.step))
                    self._report(eng.step, total)
                    self._boundary(finished=False)
                if pr.settle_steps:
                    self._event("settle_end", f"settled; surface height {eng.surface_height():.4g}")
                self.tilt()
                self._phase = PHASE_MEASURE
                self._record()
                self._checkpoint()
                self._honour_stop()
            while (done := eng.step - eng.tilt_step) < pr.steps:
                eng.advance(min(o.interval, pr.steps - done))
                self._record()
                self._report(eng.step, total)
                self._boundary(finished=eng.step - eng.tilt_step >= pr.steps)
            self._event("run_end", "completed")
            path = self._close(schema.RUN_STATUS_COMPLETED)
            remove_checkpoint(self.checkpoint_file)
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
            stored = {f"engine:{k}": v for k, v in arrays.items()}
            sim_state = {}
            if eng.tilt_step is not None:
                stored["sim:x_tilt"] = self._x_tilt
                sim_state["rebuilds_seen"] = int(self._rebuilds_seen)
            meta = {
                "phase": self._phase,
                "n_records": 0 if initial else w.n_records,
                "n_events": 0 if initial else w.n_events,
                "step": eng.step,
                "time": eng.time,
                "run_id": run_id(self.scene),
                "scene_json": self.scene.to_json(),
                "engine": scalars,
                "simulation": sim_state,
                "software_version": __version__,
                "provenance": {"software_version": __version__, **provenance_attributes()},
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

    # --- room on the disk ----------------------------------------------------------------
    def _check_room(self, what: str) -> None:
        """Stop before a write that would not fit: a write that fails for want of space can
        leave the whole dataset unreadable (HDF5 records an end of file beyond the data),
        so the run ends while the dataset and its checkpoint are still sound."""
        w = self.writer
        lo = w.layout
        n_profiles = 5 if lo.rotation else 4
        # a new chunk of every per-record variable, the 1-D series' chunks, metadata
        chunk = 8 * lo.chunk_records * (lo.n_grain * len(lo.grain_fields) + lo.n_layer * n_profiles)
        growth = chunk + 8 * 1024 * 16 + 256 * 1024
        ckpt = self._checkpoint_size or 0
        parent = self.out.parent if str(self.out.parent) else Path(".")
        try:
            free = shutil.disk_usage(parent).free
        except OSError:
            free = None
        need = growth + 2 * ckpt + 1024 * 1024
        if free is not None and free < need:
            raise OutputError(
                f"stopped before {what}: only {free} bytes are free on {parent} and the next "
                f"records and checkpoint need about {need} (a write that fails for want of "
                f"space can leave the dataset unreadable)",
                records_synced=self.records_synced, checkpoint_records=self.checkpoint_records)
        limit = _file_size_limit()
        if limit is not None:
            size = _largest_output(self.out)
            if max(size + growth, int(1.2 * ckpt)) > limit:
                raise OutputError(
                    f"stopped before {what}: {w.part_path.name} would outgrow the file size "
                    f"limit (ulimit -f) of {limit} bytes",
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
            raise OutputError(self._failure_message(what, exc),
                              records_synced=self.records_synced,
                              checkpoint_records=self.checkpoint_records) from exc
        finally:
            self._critical -= 1

    def _failure_message(self, what: str, exc: BaseException) -> str:
        text = str(exc) or type(exc).__name__
        try:
            free = shutil.disk_usage(self.out.parent if str(self.out.parent) else ".").free
        except OSError:
            free = None
        errno_ = getattr(exc, "errno", None)
        limit = _file_size_limit()
        if errno_ in (28, 122) or (free is not None and free < 1024 * 1024):  # ENOSPC, EDQUOT
            text += f" (the disk is full: {free or 0} bytes free)"
        elif errno_ == 27 or (limit is not None and _largest_output(self.out) >= 0.9 * limit):
            text += f" (the file size limit, ulimit -f, of {limit} bytes is reached)"
        return f"writing {what} failed: {text}"

    def _report(self, step: int, total: int) -> None:
        if self.progress is not None:
            self.progress(step, total)

    def _event(self, kind: str, message: str) -> None:
        eng = self.engine
        with self._writing(f"the '{kind}' event"):
            self.writer.log_event(kind, message, time=eng.time, step=eng.step)
            self.writer.sync()
        self.records_synced = self.writer.n_records
        self.log(f"[{kind}] t = {eng.time:.4g}: {message}")

    def _write_static(self) -> None:
        eng, o = self.engine, self.scene.output
        d = 2 * eng.in_grain_order(eng.state.radius)
        edges = np.arange(eng.n_layers + 1) * o.layer_width
        with self._writing("the static variables"):
            self.writer.write_static(diameter=d, mass=d * d, species=eng.species,
                                     base_x=eng.base_x,
                                     layer_bounds=np.stack([edges[:-1], edges[1:]], axis=1))

    def _record(self) -> None:
        eng, w = self.engine, self.writer
        s = eng.state
        x = eng.unwrapped_x()  # grain-id order, as every per-grain value written
        y, vx, vy = (eng.in_grain_order(a) for a in (s.y, s.vx, s.vy))
        large = eng.species == schema.LARGE
        mass = eng.in_grain_order(s.mass)
        values = {
            "mean_vx": float(vx.mean()),
            "mean_height_large": float(y[large].mean()) if large.any() else math.nan,
            "min_height_large": float(y[large].min()) if large.any() else math.nan,
            "mean_height_small": float(y[~large].mean()) if (~large).any() else math.nan,
            "mean_downstream_distance": float((x - self._x_tilt).mean()),
            "surface_height": eng.surface_height(),
            "kinetic_energy": float(0.5 * (mass * (vx * vx + vy * vy)).sum()),
            "max_overlap": eng.max_overlap(),
            "neighbor_rebuilds": eng.rebuilds - self._rebuilds_seen,
        }
        self._rebuilds_seen = eng.rebuilds
        fields = {"x": x, "y": y, "vx": vx, "vy": vy}
        if eng.rotating:
            omega = eng.in_grain_order(s.omega)
            fields["omega"] = omega
            inertia = 1.0 / eng.in_grain_order(s.inv_inertia)
            values["rotational_energy"] = float(0.5 * (omega * omega * inertia).sum())
        for name in self.scene.grain_fields:
            values[name] = fields[name]
        values.update(eng.take_profiles())
        with self._writing(f"record {w.n_records}"):
            self._check_room(f"record {w.n_records}")
            k = w.append(time=eng.time, step=eng.step, **values)
            w.sync()
            self.records_synced = k + 1
            if (k + 1) % FLUSH_EVENT_EVERY == 0:
                w.log_event("flush", f"{k + 1} records on disk", time=eng.time, step=eng.step)
        self.log(f"[record] {k} synced: t = {eng.time:.4g}, step {eng.step}")


def _file_size_limit() -> int | None:
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return None if soft == resource.RLIM_INFINITY else int(soft)


def _largest_output(out: Path) -> int:
    sizes = []
    for p in (part_path_for(out), checkpoint_path(out), Path(f"{checkpoint_path(out)}.tmp"),
              Path(f"{part_path_for(out)}.tmp")):
        try:
            sizes.append(p.stat().st_size)
        except OSError:
            pass
    return max(sizes, default=0)


def _n(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"


def _resume_source(out: Path) -> Path | None:
    """The file a resume continues: the .part if there is one (newer), else the final file."""
    part = part_path_for(out)
    if part.exists():
        return part
    if out.exists():
        return out
    return None


def _checkpoint_or_resume_error(path: Path, out: Path):
    try:
        return read_checkpoint(path)
    except CheckpointError as exc:
        raise ResumeError(f"cannot resume {out}: {exc}; remove it and start the run again "
                          f"with --force") from None


def _info_or_resume_error(path: Path) -> RunFileInfo:
    try:
        return run_file_info(path)
    except RunFileProblem as exc:
        hint = {LOCKED: "; is another program writing it?",
                FOREIGN: "; it is not a dataset sim-run can continue"}.get(exc.kind, "")
        raise ResumeError(f"cannot resume from {exc.path}: {exc.reason}{hint}") from None


def _refuse_finished(info) -> None:
    status = info.status
    if status == schema.RUN_STATUS_COMPLETED:
        raise AlreadyCompleteError(f"{info.path} is complete (run_status = completed); "
                                   f"nothing to resume")
    if status.startswith(f"{schema.RUN_STATUS_FAILED_PREFIX}: unstable"):
        raise ResumeError(f"{info.path} failed as an unstable run; resuming would fail the "
                          f"same way: change the scene (see its run_end event) and run it again")
