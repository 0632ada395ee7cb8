"""Continuing a run: ``--resume`` (a killed, interrupted or failed run, from its checkpoint)
and ``--extend`` (a completed or stopped run, for more measured steps, in the same file).

Both cut the dataset back to the records and events the checkpoint covers (a completed
run's final state covers all its records; its events are kept), restore the engine and go
on making exactly the kernel calls an uninterrupted run of the whole length makes, so the
dataset ends bit for bit equal, in every variable, to one run made in one go (the event
log has the restart and extend entries in addition). That holds where the checkpoint was
written by the same software on the same kind of machine; `extend` refuses otherwise
unless asked (``allow_inexact``), and the dataset then says so. A run started from a saved
state (``--initial-state``) is continued the same way: its checkpoints hold all of it.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from datasets import cf, schema
from datasets.writer import OutputLock, OutputLockedError, RunWriter
from sim import __version__, faults
from sim.checkpoint import PHASE_INIT, PHASE_MEASURE, CheckpointError, read_checkpoint
from sim.config import ConfigError, Scene, merge, scene_from_dict, validate_scene
from sim.engine import Engine
from sim.provenance import continuation_differences, differences, software_commit
from sim.runfile_probe import (FOREIGN, LOCKED, UNREADABLE, ProbeError, RunFileInfo,
                               RunFileProblem, prepare_resume, run_file_info)
from sim.runfiles import UNREADABLE_SUFFIX, RunFiles
from sim.simulation import Simulation, Start, scene_of_dataset, scene_parameter_attributes
from sim.stability import Load

_HINTS = {LOCKED: "; is another program writing it?",
          FOREIGN: "; it is not a dataset sim-run can continue"}


class ResumeError(RuntimeError):
    """A run that cannot be resumed or extended; the message says why and what to do."""


class AlreadyCompleteError(ResumeError):
    """`resume` of a run that has completed: nothing to do."""


def resume(out: str | Path, **kwargs) -> Simulation:
    """A Simulation that continues the unfinished run whose dataset is ``out`` (or
    ``out.part``); the scene comes from its checkpoint or, without one, from the dataset
    (the run then starts again from step 0). Call `run` to continue.

    Raises AlreadyCompleteError if the run has completed, ResumeError if there is nothing
    to resume or the files cannot be used (the message says why).
    """
    files = RunFiles(out)
    source = files.dataset()
    if files.checkpoint.exists():
        ckpt = _checkpoint(files)
        scene = _scene_of_checkpoint(ckpt, files)
        run_id = ckpt.meta["run_id"]
        if source == files.out:  # a final file: completed runs keep their final state
            try:
                _refuse_finished(_info(source))
            except AlreadyCompleteError:
                _clear_stale_lock(files)
                raise
    elif source is None:
        raise ResumeError(f"nothing to resume: none of {files.out}, {files.part} and "
                          f"{files.checkpoint} exists; start the run again")
    else:
        info = _info(source)
        _refuse_finished(info)
        try:
            scene = scene_of_dataset(info.attrs, source)
        except ConfigError as exc:
            raise ResumeError(f"cannot resume {files.out}: {exc.problems[0]}") from None
        run_id = str(info.attrs.get("run_id", "")) or None
    kwargs.setdefault("command_line", " ".join(sys.argv))
    return Simulation(scene, files.out, overwrite=True, start=ResumeStart(), run_id=run_id,
                      **kwargs)


def extend(out: str | Path, steps: int, *, allow_inexact: bool = False,
           **kwargs) -> Simulation:
    """A Simulation that continues the run whose dataset is ``out`` for `steps` more
    measured steps (``protocol.steps`` grows by `steps`), from its final state (a completed
    run) or its checkpoint (a stopped one). Call `run` to continue.

    ResumeError when there is no state to continue from, or the state was saved by other
    software or on another machine and `allow_inexact` is false (the continuation would not
    be bit-identical to one run of the whole length)."""
    files = RunFiles(out)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps = {steps!r} must be an integer >= 1")
    if not files.checkpoint.exists():
        if files.dataset() is None:
            raise ResumeError(f"nothing to extend: none of {files.out}, {files.part} and "
                              f"{files.checkpoint} exists")
        raise ResumeError(f"cannot extend {files.out}: its saved state {files.checkpoint} is "
                          f"missing (it is written by every run and kept once the run "
                          f"completes); run the scene again for the whole length: sim-run "
                          f"--from {files.out} --steps TOTAL --out NEW.nc")
    ckpt = _checkpoint(files)
    scene = _scene_of_checkpoint(ckpt, files)
    if ckpt.phase == PHASE_INIT:
        raise ResumeError(f"cannot extend {files.out}: it stopped before its first record; "
                          f"resume it with --resume first")
    total = scene.protocol.steps + steps
    try:
        scene = scene_from_dict(merge(json.loads(scene.to_json()),
                                      {"protocol": {"steps": total}}))
    except ConfigError as exc:
        raise ResumeError(f"cannot extend {files.out}: {exc.problems[0]}") from None
    changed = continuation_differences(ckpt.saved_by)
    if changed and not allow_inexact:
        raise ResumeError(f"cannot extend {files.out} bit for bit: its state was saved by other "
                          f"software or on another machine ({'; '.join(changed)}); pass "
                          f"--allow-inexact to continue anyway (the dataset then records it)")
    kwargs.setdefault("command_line", " ".join(sys.argv))
    return Simulation(scene, files.out, overwrite=True,
                      start=ResumeStart(extend_by=steps, inexact=changed),
                      run_id=ckpt.meta["run_id"], **kwargs)


class ResumeStart(Start):
    """Cut the dataset back to the checkpoint, restore the state, log what happened."""

    def __init__(self, *, extend_by: int = 0, inexact: list[str] | None = None):
        self.extend_by = extend_by
        self.inexact = list(inexact or [])

    def begin(self, sim: Simulation) -> None:
        files = sim.files
        source = files.dataset()
        if not files.checkpoint.exists():
            if source is None:
                raise ResumeError(f"nothing to resume: neither {files.out} nor {files.part} "
                                  f"exists")
            info = _info(source)
            _refuse_finished(info)
            if "parent_time" in info.attrs:
                raise ResumeError(f"cannot resume {files.out}: its checkpoint "
                                  f"{files.checkpoint} is missing and the run started from "
                                  f"the state of {info.attrs.get('parent_path')}; start it "
                                  f"again with --initial-state")
            sim.resumed_from_step = 0
            sim.create(Engine(sim.scene), attrs={k: info.attrs[k] for k in
                                                 ("parent_run_id", "parent_path")
                                                 if k in info.attrs})
            sim._event("restart", f"resumed without a checkpoint ({files.checkpoint} is "
                                  f"missing): the run starts again from step 0")
            return
        ckpt = _checkpoint(files)
        if ckpt.phase == PHASE_INIT:
            # Stopped before its first record or settling interval: start again from the
            # state the checkpoint holds (the scene's placement, or a saved state).
            self._recreate(sim, ckpt, "resumed before the first checkpoint of the run: it "
                                      "starts again from its initial state")
            return
        if source is None:
            raise ResumeError(f"cannot resume {files.out}: the checkpoint {files.checkpoint} "
                              f"exists but neither {files.out} nor {files.part} does; start "
                              f"the run again with --force")
        try:
            info, earlier = self._cut_back(sim, ckpt, source)
        except _StartOver as exc:
            _start_over_unreadable(sim, exc)
            return
        # a .part is unfinished whatever it says (an extension killed as it began)
        finished = info.status == schema.RUN_STATUS_COMPLETED and source == files.out
        if finished and not self.extend_by:
            raise AlreadyCompleteError(f"{info.path} is complete (run_status = completed); "
                                       f"nothing to resume (to run it longer: sim-run --extend "
                                       f"{files.out} --steps N)")
        _refuse_finished(info, extending=bool(self.extend_by) or source == files.part)
        with sim._writing(f"the resumed dataset {files.part}"):
            if source == files.out:
                files.out.unlink()  # superseded by the .part: it holds all of it
            sim.writer = w = RunWriter.reopen(files.part)
            now = cf.utc_now()
            # the checkpoint's scene is the run's (an extension stopped before its first
            # checkpoint is undone with it)
            w.set_attributes(date_modified=now, scene_json=sim.scene.to_json(),
                             history=cf.history_line(sim.command_line, when=now),
                             **scene_parameter_attributes(sim.scene),
                             **({"inexact_continuation": "; ".join(self.inexact)}
                                if self.inexact else {}))
            w.sync()  # on disk at once: the .part says "running" and the run's scene
        sim.engine = Engine(sim.scene)
        try:
            sim.restore(ckpt)
        except ValueError as exc:
            sim._close_quietly(f"{schema.RUN_STATUS_FAILED_PREFIX}: cannot resume: {exc}")
            raise ResumeError(f"cannot resume {files.out}: {exc}") from None
        sim.records_synced = sim.checkpoint_records = ckpt.n_records
        sim.resumed_from_step = sim.checkpoint_step = sim.engine.step
        faults.reached("resume-copied")
        if not finished:
            sim._event("restart", _restart_message(sim, ckpt, info, earlier))
        if self.extend_by:
            self._extended(sim, ckpt)

    def _cut_back(self, sim: Simulation, ckpt, source: Path) -> tuple[RunFileInfo, int]:
        """The dataset cut back to the checkpoint, as the .part (in a child process); the
        file's info and the number of restarts the cut dropped."""
        files = sim.files
        n_events = ckpt.n_events
        completed = False
        if self.extend_by:
            info = _info(source)
            completed = info.status == schema.RUN_STATUS_COMPLETED and source == files.out
            if completed:
                if info.n_records != ckpt.n_records or ckpt.phase != PHASE_MEASURE:
                    raise ResumeError(
                        f"cannot extend {files.out}: its saved state {files.checkpoint} is at "
                        f"step {ckpt.step} ({ckpt.n_records} records), not at its end "
                        f"({info.n_records} records); run the scene again for the whole "
                        f"length: sim-run --from {files.out} --steps TOTAL --out NEW.nc")
                n_events = info.n_events  # a completed run keeps its whole event log
        try:
            with sim._writing(f"the resumed dataset {files.part}"):
                result = prepare_resume(source, files.part, n_records=ckpt.n_records,
                                        n_events=n_events, run_id=ckpt.meta["run_id"],
                                        completed=completed)
        except ProbeError as exc:
            files.part_tmp.unlink(missing_ok=True)  # a copy the reader did not finish
            if exc.kind != UNREADABLE:
                raise ResumeError(f"cannot resume from {exc.path}: {exc.reason}"
                                  f"{_HINTS.get(exc.kind, '')}") from None
            raise _StartOver(source, exc.reason) from None
        info = RunFileInfo.from_probe(source, result)
        problems = []
        if info.attrs.get("run_id") != ckpt.meta["run_id"] or \
                not _same_but_length(info.attrs.get("scene_json"), ckpt.meta["scene_json"]):
            problems.append(f"the checkpoint {files.checkpoint} belongs to another run "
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
        expected_step = ckpt.step if ckpt.phase == PHASE_MEASURE else None
        if result.get("copied") and expected_step is not None and \
                result.get("copy_last_step") != expected_step:
            problems.append(f"its record {ckpt.n_records - 1} is at step "
                            f"{result.get('copy_last_step')}, the checkpoint at {expected_step}")
        if info.status == schema.RUN_STATUS_COMPLETED and not result.get("copied") \
                and not problems:
            return info, 0  # nothing to resume (the caller says so)
        if problems or not result.get("copied"):
            files.part_tmp.unlink(missing_ok=True)
            raise ResumeError(f"cannot resume {files.out}: {'; '.join(problems) or 'copy not made'}"
                              f"; start the run again with --force")
        return info, info.event_kinds[ckpt.n_events:].count(schema.EVENT_KINDS["restart"])

    def _recreate(self, sim: Simulation, ckpt, why: str) -> None:
        sim.resumed_from_step = ckpt.step
        sim.engine = Engine(sim.scene)
        try:
            sim.restore(ckpt)
        except ValueError as exc:
            raise ResumeError(f"cannot resume {sim.files.out}: {exc}") from None
        sim.create(sim.engine, attrs=sim.extra_attrs, note=sim.start_note)
        sim._event("restart", why)

    def _extended(self, sim: Simulation, ckpt) -> None:
        pr = sim.scene.protocol
        old = pr.steps - self.extend_by
        message = (f"extended by {self.extend_by} measured steps, from {old} to {pr.steps} "
                   f"(t = {old * pr.dt:g} to {pr.steps * pr.dt:g}), by software "
                   f"{__version__} (commit {software_commit()}) at {cf.utc_now()}")
        if self.inexact:
            message += ("; NOT bit-identical to one run of the whole length: the state was "
                        "saved by other software or on another machine (" +
                        "; ".join(self.inexact) + ")")
        faults.reached("extend-reopened")
        sim._event("extend", message)
        sim._checkpoint()  # a kill from here on resumes into the extension


def _restart_message(sim: Simulation, ckpt, info: RunFileInfo, earlier: int) -> str:
    eng = sim.engine
    dropped = (info.n_records - ckpt.n_records, info.n_events - ckpt.n_events)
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
    changed = differences(ckpt.saved_by)
    if changed:
        message += "; software differs from the checkpoint's: " + ", ".join(changed)
    return message


class _StartOver(Exception):
    """The dataset is unreadable (e.g. a write that failed for want of space: HDF5 left an
    end-of-file address beyond the data)."""

    def __init__(self, source: Path, reason: str):
        super().__init__(reason)
        self.source, self.reason = source, reason


def _start_over_unreadable(sim: Simulation, exc: _StartOver) -> None:
    """The run is deterministic, so starting again from the scene's own placement gives
    the same dataset; the broken file is kept aside, not deleted. A run that began from
    another run's state cannot start again on its own."""
    files = sim.files
    aside = files.unreadable_part if exc.source == files.part else \
        Path(f"{exc.source}{UNREADABLE_SUFFIX}")
    os.replace(exc.source, aside)
    ckpt = _checkpoint(files)
    if "parent_time" in ckpt.meta.get("simulation", {}).get("attrs", {}):
        raise ResumeError(f"cannot resume {files.out}: {exc.source.name} was unreadable "
                          f"({exc.reason}; moved to {aside.name}) and the run started from "
                          f"another run's state; start it again with --initial-state")
    sim.resumed_from_step = 0
    sim.create(Engine(sim.scene))
    sim._event("restart", f"resumed, but {exc.source.name} was unreadable ({exc.reason}); it "
                          f"was moved to {aside.name} and the run starts again from step 0 "
                          f"(same scene and seed: the same result)")


# --- helpers --------------------------------------------------------------------------------


def _clear_stale_lock(files: RunFiles) -> None:
    """Remove the lock file a killed writer left (unless a live process holds it)."""
    lock = OutputLock(files.out)
    try:
        lock.acquire()
    except OutputLockedError:
        return
    lock.release()


def _same_but_length(a, b) -> bool:
    """Whether two scene_json texts describe the same scene, its length apart."""
    try:
        da, db = json.loads(a), json.loads(b)
    except (TypeError, ValueError):
        return False
    for d in (da, db):
        d.get("protocol", {}).pop("steps", None)
    return da == db


def _scene_of_checkpoint(ckpt, files: RunFiles) -> Scene:
    """The checkpoint's scene, validated as it was when the run began: a run that started
    from a saved state against that state's speeds, not the fall from its placement."""
    try:
        scene = scene_from_dict(ckpt.scene_data, validate=False)
        load = None
        if "parent_time" in ckpt.meta.get("simulation", {}).get("attrs", {}):
            arrays, _ = ckpt.engine_state()
            vx, vy = arrays["state.vx"], arrays["state.vy"]
            load = Load(float(np.max(np.hypot(vx, vy))) if vx.size else 0.0,
                        "the run's saved state (its fastest grain)")
        validate_scene(scene, load=load)
        return scene
    except (ConfigError, ValueError, KeyError) as exc:
        raise ResumeError(f"cannot resume {files.out}: the scene of the checkpoint "
                          f"{files.checkpoint} is not valid here: {exc}") from None


def _checkpoint(files: RunFiles):
    try:
        return read_checkpoint(files.checkpoint)
    except CheckpointError as exc:
        raise ResumeError(f"cannot resume {files.out}: {exc}; remove it and start the run "
                          f"again with --force") from None


def _info(path: Path) -> RunFileInfo:
    try:
        return run_file_info(path)
    except RunFileProblem as exc:
        raise ResumeError(f"cannot resume from {exc.path}: {exc.reason}"
                          f"{_HINTS.get(exc.kind, '')}") from None


def _refuse_finished(info: RunFileInfo, *, extending: bool = False) -> None:
    status = info.status
    if status == schema.RUN_STATUS_COMPLETED and not extending:
        raise AlreadyCompleteError(f"{info.path} is complete (run_status = completed); "
                                   f"nothing to resume (to run it longer: sim-run --extend "
                                   f"{RunFiles(info.path).out} --steps N)")
    if status.startswith(f"{schema.RUN_STATUS_FAILED_PREFIX}: unstable"):
        raise ResumeError(f"{info.path} failed as an unstable run; resuming would fail the "
                          f"same way: change the scene (see its run_end event) and run it again")


def _n(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"
