"""What a run writes, sampled from the engine: the static variables once, a record at
every sample (datasets.schema names them all). Every per-grain value is in grain-id order,
whatever order the engine stores the grains in."""

from __future__ import annotations

import math

import numpy as np

from datasets import schema
from sim.config import Scene
from sim.engine import Engine


def static_values(eng: Engine, scene: Scene) -> dict[str, np.ndarray]:
    """Diameters, masses, species, base positions and layer bounds (`RunWriter.write_static`)."""
    d = 2 * eng.in_grain_order(eng.state.radius)
    edges = np.arange(eng.n_layers + 1) * scene.output.layer_width
    return {"diameter": d, "mass": d * d, "species": eng.species, "base_x": eng.base_x,
            "layer_bounds": np.stack([edges[:-1], edges[1:]], axis=1)}


def record_values(eng: Engine, scene: Scene, x_tilt: np.ndarray,
                  rebuilds_seen: int) -> dict[str, object]:
    """One record's variables (`RunWriter.append`, time and step apart): the per-grain
    series the scene asks for, the scalars, and the layer profiles accumulated since the
    last record (taking them resets the engine's sums)."""
    s = eng.state
    x = eng.unwrapped_x()
    y, vx, vy = (eng.in_grain_order(a) for a in (s.y, s.vx, s.vy))
    large = eng.species == schema.LARGE
    mass = eng.in_grain_order(s.mass)
    values: dict[str, object] = {
        "mean_vx": float(vx.mean()),
        "mean_height_large": float(y[large].mean()) if large.any() else math.nan,
        "min_height_large": float(y[large].min()) if large.any() else math.nan,
        "mean_height_small": float(y[~large].mean()) if (~large).any() else math.nan,
        "mean_downstream_distance": float((x - x_tilt).mean()),
        "surface_height": eng.surface_height(),
        "kinetic_energy": float(0.5 * (mass * (vx * vx + vy * vy)).sum()),
        "max_overlap": eng.max_overlap(),
        "neighbor_rebuilds": eng.rebuilds - rebuilds_seen,
    }
    fields = {"x": x, "y": y, "vx": vx, "vy": vy}
    if eng.rotating:
        omega = eng.in_grain_order(s.omega)
        fields["omega"] = omega
        inertia = 1.0 / eng.in_grain_order(s.inv_inertia)
        values["rotational_energy"] = float(0.5 * (omega * omega * inertia).sum())
    for name in scene.grain_fields:
        values[name] = fields[name]
    values.update(eng.take_profiles())
    if eng.samples_stress:
        values.update(eng.take_stress())
    return values
