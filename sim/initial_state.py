"""Starting a run from a saved state: ``--initial-state RUN.nc[@TIME]``, and the settled
pile a settle-once sweep shares between its slopes.

A state is taken one of two ways:

* **exactly**, from the state a completed run keeps after its last record (``RUN.nc.ckpt``,
  `sim.checkpoint`): every array of the engine, pair list and storage order included. The
  new run then continues the parent's trajectory bit for bit (under its own beta, length
  and output). Used for the last record when the new scene changes only what the engine's
  state does not hold (`EXACT_FREE`) and the software and machine are the parent's;
* **from a record**: positions (unwrapped x, y), velocities, spins and diameters of every
  grain at that record, the base checked against the scene's. Forces, neighbour lists and
  storage order are built afresh, so the run follows the parent's own continuation only
  to rounding (then, the flow being chaotic, as another realisation).

Either way the grains are taken with the overlaps they have (the 2 % rule is for grains
written by hand), the run does not settle again unless ``protocol.settle_steps`` is set,
t = 0 and the downstream distance 0 are its start, and gravity is tilted to its beta. The
dataset records its parent (``parent_run_id``, ``parent_path``, ``parent_time``) and has a
scene key of its own, made from its scene's, the parent's and the parent time
(`datasets.identity.derived_scene_key`): runs from different piles of one settle scene form one ensemble,
runs from the same pile are one trajectory.

A settle-once sweep starts each slope from its seed's pile exactly (`PileStart`): the
result is bit for bit the ordinary run of that scene and seed (same scene key, same
trajectory), with the pile recorded as provenance (``pile_run_id``, ``pile_path``).
"""

from __future__ import annotations

import copy
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datasets import identity, schema
from sim.build import InitialGrains, base_positions
from sim.checkpoint import PHASE_MEASURE, CheckpointError, read_checkpoint
from sim.config import ConfigError, Scene
from sim.engine import Engine
from sim.provenance import continuation_differences
from sim.runfile_probe import ProbeError, read_record
from sim.runfiles import RunFiles
from sim.simulation import Simulation, Start
from sim.stability import Load

# Scene entries a run may change against the state it starts from (the grains, the base
# and the chute's period come from the state).
LOCKED = ("grains", "chute.length", "chute.base", "chute.base_diameter",
          "chute.base_spacing_ratio")
# Entries the engine's saved state does not depend on: a new scene that differs from the
# parent's only in these can take the parent's exact state (gravity enters the kicks, not
# the saved contact forces).
EXACT_FREE = (("name", None), ("seed", None), ("protocol", "beta_deg"), ("protocol", "steps"),
              ("protocol", "settle_steps"), ("protocol", "g"), ("protocol", "gravity"),
              ("output", "grain_fields"), ("output", "interval"), ("output", "profile_stride"),
              ("output", "stress"), ("output", "stress_stride"))
# Entries that do not change settling: slopes whose scenes differ only in these share one
# settled pile (sim.sweep).
SETTLE_FREE = (("name", None), ("protocol", "beta_deg"), ("protocol", "steps"),
               ("output", "grain_fields"), ("output", "stress"), ("output", "stress_stride"))
_STATE_FIELDS = ("x", "y", "vx", "vy")


def settle_scene(scene: dict) -> dict:
    """What settling depends on: runs with equal settle scenes settle identically."""
    return identity.without(scene, SETTLE_FREE)


def parse_spec(text: str) -> tuple[Path, float | None]:
    """``RUN.nc`` or ``RUN.nc@TIME`` -> (path, time or None for the last record)."""
    path, sep, when = text.rpartition("@")
    if sep:
        try:
            t = float(when)
        except ValueError:
            return Path(text), None  # an @ in the file name
        if not math.isfinite(t):
            raise ConfigError([f"--initial-state {text}: the time {when!r} must be finite"])
        return Path(path), t
    return Path(text), None


@dataclass
class ParentState:
    """One record of a run file (and, for its last, the state the run keeps)."""

    path: Path
    attrs: dict
    index: int
    n_records: int
    time: float
    step: int
    fields: list[str]
    arrays: dict[str, np.ndarray] = field(repr=False)
    checkpoint: object | None = field(default=None, repr=False)

    @property
    def scene_data(self) -> dict:
        return schema.current_scene(json.loads(self.attrs["scene_json"]))

    @property
    def is_last(self) -> bool:
        return self.index == self.n_records - 1

    def saved_state(self):
        """The parent's kept state when it is the state at this record, else None."""
        ck = self.checkpoint
        if (ck is not None and self.is_last and ck.phase == PHASE_MEASURE
                and ck.step == self.step and ck.n_records == self.n_records):
            return ck
        return None

    def has_grain_state(self, rotating: bool) -> bool:
        need = _STATE_FIELDS + (("omega",) if rotating and self.parent_rotates else ())
        return all(f in self.fields for f in need)

    @property
    def parent_rotates(self) -> bool:
        return bool(self.attrs.get("rotation"))


def read_parent(text: str) -> ParentState:
    """The record ``--initial-state`` names (read in a child process: a corrupt file cannot
    hang or crash sim-run), with the parent's kept state. ConfigError in one line."""
    path, when = parse_spec(text)
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "record.npz"
        try:
            meta = read_record(path, when, npz)
        except ProbeError as exc:
            raise ConfigError([f"--initial-state {exc.path}: {exc.reason}"]) from None
        with np.load(npz) as data:
            arrays = {k: data[k] for k in data.files}
    if not isinstance(meta["attrs"].get("scene_json"), str):
        raise ConfigError([f"--initial-state {path}: the file has no scene_json attribute "
                           f"(not written by sim-run?)"])
    ckpt_file = RunFiles(path).checkpoint
    ckpt = None
    if ckpt_file.exists():
        try:
            ckpt = read_checkpoint(ckpt_file)
        except CheckpointError:
            ckpt = None  # the records serve instead
    return ParentState(path, meta["attrs"], int(meta["index"]), int(meta["n_records"]),
                       float(meta["time"]), int(meta["step"]), list(meta["fields"]), arrays,
                       ckpt)


def child_scene_data(parent: ParentState) -> dict:
    """The scene a run from `parent` starts with, before the user's changes: the parent's
    scene, without settling."""
    data = parent.scene_data
    data.setdefault("protocol", {})["settle_steps"] = 0
    return data


def locked_changes(parent: ParentState, scene: Scene) -> list[str]:
    """One line for every entry the new scene changes that the state fixes."""
    flat_p = identity.flat_scene(parent.scene_data)
    flat_c = identity.flat_scene(json.loads(scene.to_json()))
    lines = []
    for key in sorted(set(flat_p) | set(flat_c)):
        if any(key == k or key.startswith(k + ".") for k in LOCKED) and \
                flat_p.get(key) != flat_c.get(key):
            lines.append(f"{key} = {flat_c.get(key)!r} cannot change from {flat_p.get(key)!r}: "
                         f"the grains and the base come from --initial-state {parent.path}")
    explicit_p = parent.scene_data.get("grains", {}).get("explicit", [])
    if json.loads(scene.to_json())["grains"]["explicit"] != explicit_p:
        lines.append(f"grains.explicit cannot change: the grains come from --initial-state "
                     f"{parent.path}")
    return lines


def start_load(parent: ParentState) -> Load:
    """The speeds a run from `parent` starts with (for the time-step check)."""
    a = parent.arrays
    if all(f in a for f in ("vx", "vy")):
        speed = float(np.max(np.hypot(a["vx"], a["vy"]))) if a["vx"].size else 0.0
    else:
        ck = parent.saved_state()
        arr = ck.engine_state()[0] if ck is not None else {}
        vx, vy = arr.get("state.vx"), arr.get("state.vy")
        speed = float(np.max(np.hypot(vx, vy))) if vx is not None and vx.size else 0.0
    return Load(speed, f"the state at t = {parent.time:g} of {parent.path.name} (its fastest "
                       f"grain)")


def exact_reason(parent: ParentState, scene: Scene) -> str | None:
    """Why the parent's exact saved state cannot serve a run of `scene` (None: it can)."""
    ck = parent.saved_state()
    if ck is None:
        if not parent.is_last:
            return "a run keeps its exact state for its last record only"
        if parent.checkpoint is None:
            return f"{RunFiles(parent.path).checkpoint.name} is missing or unreadable"
        return "its saved state is not the state at its last record"
    if scene.protocol.settle_steps:
        return "the new run settles again (protocol.settle_steps > 0)"
    if identity.without(ck.scene_data, EXACT_FREE) != identity.without(
            json.loads(scene.to_json()), EXACT_FREE):
        return "the new scene changes what the engine's state holds"
    changed = continuation_differences(ck.saved_by)
    if changed:
        return "it was saved by other software or on another machine (" + "; ".join(changed) + ")"
    return None


def grains_of_record(parent: ParentState, scene: Scene) -> InitialGrains:
    """The grains of `parent`'s record as a new run's initial grains; ConfigError naming
    the option that stores them if the record lacks them."""
    a = parent.arrays
    if not parent.has_grain_state(scene.rotating):
        need = list(_STATE_FIELDS) + (["omega"] if scene.rotating and parent.parent_rotates
                                      else [])
        missing = [f for f in need if f not in parent.fields]
        raise ConfigError([f"--initial-state {parent.path}: it holds no per-grain "
                           f"{', '.join(missing)} at t = {parent.time:g} (its "
                           f"output.grain_fields is {parent.fields}); run it with "
                           f"output.grain_fields including {', '.join(need)} (the default "
                           f"stores them all)"])
    n = a["diameter"].size
    omega = a["omega"] if "omega" in a else np.zeros(n)
    return InitialGrains(x=a["x"].astype(np.float64), y=a["y"].astype(np.float64),
                         vx=a["vx"].astype(np.float64), vy=a["vy"].astype(np.float64),
                         omega=omega.astype(np.float64),
                         diameter=a["diameter"].astype(np.float64),
                         species=a["species"].astype(np.int8))


def check_grains(parent: ParentState, scene: Scene) -> list[str]:
    """Problems of the record's grains in the new scene (base, top wall)."""
    lines = []
    base = parent.arrays.get("base_x", np.zeros(0))
    want = base_positions(scene)
    if base.shape != want.shape or not np.allclose(base, want, rtol=0, atol=1e-9):
        lines.append(f"--initial-state {parent.path}: its base ({base.size} disks) is not the "
                     f"one of the scene ({want.size} disks at spacing "
                     f"{scene.chute.base_pitch:g})")
    a = parent.arrays
    if "y" in a and scene.chute.top_wall:
        top = float(np.max(a["y"] + a["diameter"] / 2)) if a["y"].size else 0.0
        if top > scene.chute.height:
            lines.append(f"chute.height = {scene.chute.height:g} is below the highest grain "
                         f"of --initial-state {parent.path} (its top at y = {top:.4g})")
    return lines


def engine_from_checkpoint(scene: Scene, ckpt) -> Engine:
    """An engine of `scene` in the exact state `ckpt` holds (ValueError if it does not
    fit): built on the checkpoint's own grains, so that no placement is made."""
    arrays, scalars = ckpt.engine_state()
    m = int(scalars["state.n_mobile"])
    omega = arrays.get("state.omega")
    # species is kept in grain-id order, the per-grain arrays in storage order
    species, order = arrays["engine.species"], arrays.get("engine.grain_order")
    if order is not None and order.shape == species.shape:
        species = species[order]
    grains = InitialGrains(
        x=arrays["state.x"][:m].copy(), y=arrays["state.y"][:m].copy(),
        vx=arrays["state.vx"][:m].copy(), vy=arrays["state.vy"][:m].copy(),
        omega=omega[:m].copy() if omega is not None and omega.size else np.zeros(m),
        diameter=2 * arrays["state.radius"][:m], species=species.copy())
    eng = Engine(scene, grains=grains)
    eng.restore_state(arrays, scalars)
    return eng


class StateStart(Start):
    """A run from `parent`'s record: exactly where the parent's kept state allows, else
    from the record's per-grain values."""

    def __init__(self, parent: ParentState):
        self.parent = parent

    def begin(self, sim: Simulation) -> None:
        p, sc = self.parent, sim.scene
        why_not = exact_reason(p, sc)
        eng = None
        if why_not is None:
            try:
                eng = engine_from_checkpoint(sc, p.saved_state())
            except ValueError as exc:
                why_not = f"it does not fit this scene ({exc})"
        if eng is not None:
            eng.tilt_step = eng.step  # the clock of the new run starts here
            sim.settle_from = sim.settle_until = eng.step
            sim.settles = False
            how = "its exact saved state"
        else:
            eng = Engine(sc, grains=grains_of_record(p, sc))
            how = (f"its per-grain record; forces and neighbour lists rebuilt (the exact "
                   f"state was not used: {why_not})")
        parent_key = identity.run_identity(p.attrs)["scene_key"]
        attrs = {"parent_run_id": str(p.attrs.get("run_id", "")),
                 "parent_path": os.path.abspath(p.path), "parent_time": p.time,
                 "scene_key": identity.derived_scene_key(sc.to_json(), parent_key, p.time)}
        sim.create(eng, attrs=attrs, note=f"started from {p.path} at t = {p.time:g} (record "
                                          f"{p.index}, step {p.step}): {how}")


class PileStart(Start):
    """A settle-once slope: the settled pile's exact state, then the ordinary protocol
    from the tilt on. Where the pile cannot serve, the run settles itself (the same
    result: settling is deterministic) and says why."""

    def __init__(self, pile: str | os.PathLike):
        self.pile = Path(pile)

    def begin(self, sim: Simulation) -> None:
        sc = sim.scene
        files = RunFiles(self.pile)
        try:
            ckpt = read_checkpoint(files.checkpoint)
            reason = self._unfit(ckpt, sc)
            eng = None if reason else engine_from_checkpoint(sc, ckpt)
        except (CheckpointError, ValueError, KeyError) as exc:
            reason, eng = f"{type(exc).__name__}: {exc}", None
        if eng is None:
            sim.create(Engine(sc), note=f"settles itself: the pile {self.pile} cannot serve "
                                        f"({reason})")
            return
        sim.settle_from = sim.settle_until = eng.step
        sim.settles = False
        sim.create(eng, attrs={"pile_run_id": str(ckpt.meta["run_id"]),
                               "pile_path": os.path.abspath(self.pile)},
                   note=f"settled pile from {self.pile} (run {ckpt.meta['run_id']}: "
                        f"{eng.step} settle steps, made once for every slope of this seed)")

    @staticmethod
    def _unfit(ckpt, scene: Scene) -> str | None:
        if ckpt.phase != PHASE_MEASURE or ckpt.step != scene.protocol.settle_steps:
            return f"its state is at step {ckpt.step}, not at the end of settling"
        if settle_scene(ckpt.scene_data) != settle_scene(json.loads(scene.to_json())):
            return "it was settled for another scene"
        changed = continuation_differences(ckpt.saved_by)
        if changed:
            return "it was saved by other software or on another machine (" + \
                "; ".join(changed) + ")"
        return None


def pile_scene(scene: dict) -> dict:
    """The scene of the settled pile a slope of `scene` starts from: the chute horizontal
    (beta = 0), no measured steps, every per-grain field (so that --initial-state can start
    from its record too)."""
    out = copy.deepcopy(scene)
    out["name"] = f"{scene.get('name', 'scene')}_pile"
    out.setdefault("protocol", {}).update(beta_deg=0.0, steps=0)
    out.setdefault("output", {})["grain_fields"] = list(schema.GRAIN_FIELDS)
    return out
