"""Tiny run files for the datasets tests (imported by the tests and by the crash test's
child process; a unique module name, since several test folders have a ``conftest``).

`write_run` writes a file through the real `RunWriter` and returns, next to its path,
every array it wrote, so tests can compare what comes back bit for bit.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from datasets import schema
from datasets.writer import RunLayout, RunWriter

ALL_FIELDS = schema.GRAIN_FIELDS


def run_attrs(run_id: str = "run-0", **overrides) -> dict:
    """A complete set of caller attributes for `RunWriter.create`."""
    attrs = {
        "run_id": run_id,
        "seed": 7,
        "scene_json": json.dumps({"protocol": {"beta_deg": 20.0}}),
        "command_line": "sim-run scenes/tiny.toml --out run.nc",
        "software_version": "0.1.0",
        "dt": 0.001,
        "layer_width": 1.0,
        "chute_length": 12.0,
        "base_diameter": 2 / 3,
        "base_pitch": 0.75,
        "param_protocol_beta_deg": 20.0,
        "param_contact_mu": 0.5,
        "param_contact_gamma_n": 100.0,
        "param_contact_gamma_s": 100.0,
        "param_contact_rotation": True,
        "param_grains_d_large": 2.0,
        "param_grains_d_small_min": 0.9,
        "param_grains_n_small": 5,
        "param_grains_n_large": 1,
        "param_protocol_g": 1.0,
        "param_output_grain_fields": list(ALL_FIELDS),
    }
    attrs.update(overrides)
    if "scene_json" not in overrides:  # the scene the parameters describe (see its key)
        scene: dict = {"seed": attrs["seed"]}
        for name, value in attrs.items():
            if name.startswith(schema.PARAM_PREFIX):
                section, _, key = name[len(schema.PARAM_PREFIX):].partition("_")
                scene.setdefault(section, {})[key] = value
        attrs["scene_json"] = json.dumps(scene, sort_keys=True)
    return attrs


def make_layout(*, rotation: bool = True, grain_fields=ALL_FIELDS, n_grain: int = 6,
                n_layer: int = 4, n_base: int = 5, chunk_records: int = 16,
                stress: bool = False) -> RunLayout:
    return RunLayout(n_grain=n_grain, n_layer=n_layer, n_base=n_base, rotation=rotation,
                     grain_fields=tuple(grain_fields), chunk_records=chunk_records,
                     stress=stress)


def static_data(layout: RunLayout, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    species = np.zeros(layout.n_grain, np.int8)
    species[-1] = schema.LARGE
    diameter = np.where(species == schema.LARGE, 2.0, rng.uniform(0.9, 1.0, layout.n_grain))
    edges = np.arange(layout.n_layer + 1, dtype=float)
    return {
        "diameter": diameter,
        "mass": diameter**2,
        "species": species,
        "base_x": np.arange(layout.n_base) * 0.75,
        "layer_bounds": np.stack([edges[:-1], edges[1:]], axis=1),
    }


def record_data(layout: RunLayout, k: int, seed: int = 0) -> dict:
    """Record `k` of a run: ``time``, ``step`` and every record variable (seeded)."""
    rng = np.random.default_rng([seed, k])
    out: dict = {"time": 0.5 * k, "step": 500 * k}
    for var in schema.record_variables(rotation=layout.rotation,
                                       grain_fields=layout.grain_fields, stress=layout.stress):
        shape = tuple(layout.size(d) for d in var.dims[1:])
        if np.dtype(var.dtype).kind == "i":
            out[var.name] = rng.integers(0, 1000, shape)
        else:
            out[var.name] = rng.standard_normal(shape)
    return out


def write_run(path, layout: RunLayout | None = None, *, n_records: int = 3, seed: int = 0,
              attrs: dict | None = None, status: str | None = "completed",
              ) -> tuple[pathlib.Path, dict[str, np.ndarray]]:
    """Write a run file; return its path and every array written (records stacked).

    With ``status=None`` the writer is left open (the caller closes it) and the first
    element of the tuple is the writer instead.
    """
    layout = layout or make_layout()
    w = RunWriter.create(path, layout, attrs or run_attrs(), overwrite=False)
    static = static_data(layout, seed)
    w.write_static(**static)
    records = [record_data(layout, k, seed) for k in range(n_records)]
    for rec in records:
        w.append(**rec)
    w.log_event("tilt", "chute tilted to 20 degrees", time=0.0, step=0)
    w.log_event("run_end", "done", time=records[-1]["time"] if records else 0.0,
                step=records[-1]["step"] if records else 0)
    expected = dict(static)
    expected["layer"] = static["layer_bounds"].mean(axis=1)
    expected["grain"] = np.arange(layout.n_grain, dtype=np.int32)
    for name in records[0] if records else ():
        expected[name] = np.array([rec[name] for rec in records])
    expected["event_time"] = np.array([0.0, records[-1]["time"] if records else 0.0])
    expected["event_step"] = np.array([0, records[-1]["step"] if records else 0])
    expected["event_kind"] = np.array([schema.EVENT_KINDS["tilt"],
                                       schema.EVENT_KINDS["run_end"]], np.int8)
    expected["event_message"] = np.array(["chute tilted to 20 degrees", "done"], object)
    if status is None:
        return w, expected
    return w.close(status), expected
