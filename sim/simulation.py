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
"""

from __future__ import annotations

import hashlib
import math
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from datasets import schema
from datasets.writer import RunLayout, RunWriter
from sim import __version__
from sim.config import Scene
from sim.engine import Engine, UnstableRunError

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
    }
    for key, value in scene.flat_params().items():
        if key != "seed":
            attrs[schema.PARAM_PREFIX + key] = value
    return attrs


class Simulation:
    """One run of a scene into one dataset. ``run()`` returns the final path."""

    def __init__(self, scene: Scene, out: str | Path, *, overwrite: bool = False,
                 command_line: str = "", progress: Callable[[int, int], None] | None = None,
                 log: Callable[[str], None] | None = None):
        self.scene = scene
        self.out = Path(out)
        self.overwrite = overwrite
        self.command_line = command_line or " ".join(sys.argv)
        self.progress = progress
        self.log = log or (lambda msg: None)
        self.engine: Engine | None = None
        self.writer: RunWriter | None = None

    # --- protocol -----------------------------------------------------------------------
    def open(self) -> None:
        """Place the grains and create the dataset with its static part (steps 1 of run)."""
        sc = self.scene
        eng = self.engine = Engine(sc)
        n_mobile = eng.state.n_mobile
        layout = RunLayout(n_grain=n_mobile, n_layer=eng.n_layers, n_base=eng.base_x.size,
                           rotation=sc.rotating, grain_fields=sc.grain_fields)
        self.writer = RunWriter.create(self.out, layout, dataset_attributes(sc, self.command_line),
                                       overwrite=self.overwrite)
        try:
            self._write_static()
            self._event("run_start", f"scene '{sc.name}', seed {sc.seed}, {n_mobile} grains, "
                                     f"{eng.base_x.size} base disks")
        except BaseException as exc:
            self.writer.close(f"{schema.RUN_STATUS_FAILED_PREFIX}: {type(exc).__name__}: {exc}")
            raise

    def run(self) -> Path:
        sc = self.scene
        pr, o = sc.protocol, sc.output
        self.open()
        eng, w = self.engine, self.writer
        try:
            total = pr.settle_steps + pr.steps
            if pr.settle_steps:
                self._event("settle_start", f"{pr.settle_steps} steps with vertical gravity")
                eng.accumulate_profiles = False
                done = 0
                while done < pr.settle_steps:
                    n = min(o.interval, pr.settle_steps - done)
                    eng.advance(n)
                    done += n
                    self._report(eng.step, total)
                self._event("settle_end", f"settled; surface height {eng.surface_height():.4g}")
            self.tilt()
            self._record()
            done = 0
            while done < pr.steps:
                n = min(o.interval, pr.steps - done)
                eng.advance(n)
                done += n
                self._record()
                self._report(eng.step, total)
            self._event("run_end", "completed")
            return w.close(schema.RUN_STATUS_COMPLETED)
        except UnstableRunError as exc:
            self._event("run_end", str(exc))
            w.close(f"{schema.RUN_STATUS_FAILED_PREFIX}: {exc}")
            raise
        except KeyboardInterrupt:
            self._event("run_end", "interrupted by the user or a signal")
            w.close(schema.RUN_STATUS_INTERRUPTED)
            raise
        except BaseException as exc:
            if not w.closed:
                try:
                    self._event("run_end", f"{type(exc).__name__}: {exc}")
                finally:
                    w.close(f"{schema.RUN_STATUS_FAILED_PREFIX}: {type(exc).__name__}: {exc}")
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

    # --- helpers ------------------------------------------------------------------------
    def _report(self, step: int, total: int) -> None:
        if self.progress is not None:
            self.progress(step, total)

    def _event(self, kind: str, message: str) -> None:
        eng = self.engine
        self.writer.log_event(kind, message, time=eng.time, step=eng.step)
        self.writer.sync()
        self.log(f"[{kind}] t = {eng.time:.4g}: {message}")

    def _write_static(self) -> None:
        eng, o = self.engine, self.scene.output
        s = eng.state
        d = 2 * s.radius[: s.n_mobile]
        edges = np.arange(eng.n_layers + 1) * o.layer_width
        self.writer.write_static(diameter=d, mass=d * d, species=eng.species, base_x=eng.base_x,
                                 layer_bounds=np.stack([edges[:-1], edges[1:]], axis=1))

    def _record(self) -> None:
        eng, w = self.engine, self.writer
        s = eng.state
        m = s.n_mobile
        x = eng.unwrapped_x()
        y, vx, vy = s.y[:m], s.vx[:m], s.vy[:m]
        large = eng.species == schema.LARGE
        mass = s.mass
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
            omega = s.omega[:m]
            fields["omega"] = omega
            values["rotational_energy"] = float(0.5 * (omega * omega / s.inv_inertia[:m]).sum())
        for name in self.scene.grain_fields:
            values[name] = fields[name]
        values.update(eng.take_profiles())
        k = w.append(time=eng.time, step=eng.step, **values)
        w.sync()
        if (k + 1) % FLUSH_EVENT_EVERY == 0:
            w.log_event("flush", f"{k + 1} records on disk", time=eng.time, step=eng.step)
