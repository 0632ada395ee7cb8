"""Synthetic run files with planted answers, for tests, the tour notebook and benchmarks.

A `SyntheticRun` describes a run whose observables follow closed forms (no dynamics):

- flow speed ``v(t) = U (1 - exp(-t / tau))`` and mean downstream distance
  ``x(t) = U (t - tau (1 - exp(-t / tau)))``;
- mean large-grain height ``H(t) = min(h0 + alpha sqrt(x(t)), h_top)`` (the sqrt law), or
  ``min(h0 + rise_rate t, h_top)`` when `rise_rate` is set (a steady climb, paper Fig. 11);
- layer profiles ``vx_layer = shear_rate * z`` (or, with `shear_length` set, the shear rate
  falling with height: ``shear_rate * l (1 - exp(-z / l))``) and ``omega_layer = spin``
  (times ``1 + spin_base_peak exp(-z / 2) + spin_surface_peak exp(-(surface - z) / 2)``:
  peaks at the base and at the surface) below the surface, empty layers (count 0, NaN
  values) above it;
- optional Gaussian noise of standard deviation `noise` on heights, speed and profiles;
- with `stress_law` = (mu_s, mu_2, I_0), a steady flow obeying that mu(I) law: layer
  stresses in momentum balance with the weight above each layer (tau = w sin(beta),
  p = w cos(beta), w from the planted area fraction as `analysis.rheology` computes it)
  and the Bagnold velocity profile whose inertial number is everywhere the I at which
  mu(I) = tan(beta); the base carries the whole weight.

Per-grain series (``grain_fields``) are illustrative only: grains sit on a lattice and drift
downstream; the large grains' mean height equals ``H(t)`` exactly. Files are written through
`datasets.writer.RunWriter`, so they obey the schema like simulator output.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import xarray as xr

from datasets import identity, schema
from datasets.writer import RunLayout, RunWriter

BASE_DIAMETER = 2.0 / 3.0  # docs/model.md: small diameter reduced by a third
DT = 1e-3
SETTLE_STEPS = 20_000


# Fields of SyntheticRun that plant the observables (the "physics" of a synthetic run).
_PLANTED = ("surface", "shear_rate", "spin", "speed", "spinup_time", "alpha", "h0", "h_top",
            "rise_rate", "noise", "n_layer", "shear_length", "spin_base_peak",
            "spin_surface_peak", "layering", "stress_law")


@dataclass(frozen=True)
class SyntheticRun:
    """A run with closed-form observables (see the module docstring); all reduced units.

    Parameters
    ----------
    beta_deg, d_large, rotation, seed : run parameters stored like the simulator's.
    n_small, n_large : int
        Grain counts.
    d_small_min : float
        Small diameters are uniform in [d_small_min, 1] (1: monodisperse; paper Fig. 10
        uses 0.75).
    run_id : str, optional
        Defaults to ``"synthetic-b<beta>-D<d_large>-s<seed>-<first digits of the scene
        key>"``.
    chute_length : float
        Period of the chute in x.
    n_time : int
        Records from t = 0 to `t_end` inclusive.
    t_end : float
        Time of the last record.
    n_layer, layer_width : int, float
        Layers ``[k w, (k + 1) w)`` for k = 0 .. n_layer - 1.
    surface : float
        Surface height (constant).
    shear_rate, spin : float
        Planted profile slope d vx / d z and constant angular velocity.
    shear_length : float, optional
        Height over which the shear rate falls (None: a constant shear rate).
    spin_base_peak, spin_surface_peak : float
        Relative size of the spin peaks at the base and at the surface (0: none).
    layering : float
        Relative amplitude of a density modulation with the row spacing of a hexagonal
        pile, sqrt(3)/2, in ``area_fraction_layer`` (0: uniform).
    speed, spinup_time : float
        Final flow speed U and its spin-up time tau.
    alpha, h0, h_top : float
        Sqrt-law prefactor, initial and final mean large-grain height
        (`h_top` defaults to ``surface - d_large / 2``).
    rise_rate : float, optional
        Steady climb rate instead of the sqrt law.
    noise : float
        Standard deviation of the Gaussian noise (0: exact).
    stress_law : (mu_s, mu_2, I_0), optional
        Plant a steady mu(I) flow with its stresses (module doc; the run then has the
        stress variables of ``output.stress = true``).
    grain_fields : tuple of str
        Per-grain series to store.
    chunk_records : int
        Time chunk of the per-grain and profile variables in the file.
    """

    beta_deg: float = 20.0
    d_large: float = 2.0
    n_small: int = 200
    n_large: int = 4
    d_small_min: float = 1.0
    rotation: bool = True
    seed: int = 0
    run_id: str | None = None
    chute_length: float = 75.0
    n_time: int = 41
    t_end: float = 400.0
    n_layer: int = 40
    layer_width: float = 1.0
    surface: float = 30.0
    shear_rate: float = 0.1
    spin: float = -0.05
    shear_length: float | None = None
    spin_base_peak: float = 0.0
    spin_surface_peak: float = 0.0
    layering: float = 0.0
    speed: float = 3.0
    spinup_time: float = 10.0
    alpha: float = 0.5
    h0: float = 8.0
    h_top: float | None = None
    rise_rate: float | None = None
    noise: float = 0.0
    grain_fields: tuple[str, ...] = ("x", "y")
    chunk_records: int = 16
    stress_law: tuple[float, float, float] | None = None
    extra_attrs: dict = field(default_factory=dict)

    # --- planted answers ----------------------------------------------------------------

    @property
    def n_grain(self) -> int:
        return self.n_small + self.n_large

    @property
    def top(self) -> float:
        """Final (plateau) mean large-grain height."""
        return self.surface - self.d_large / 2 if self.h_top is None else self.h_top

    @property
    def times(self) -> np.ndarray:
        """(n_time,) record times [reduced time since the tilt]."""
        return np.linspace(0.0, self.t_end, self.n_time)

    def flow_speed(self, t):
        """Mean downstream velocity v(t)."""
        return self.speed * (1.0 - np.exp(-np.asarray(t) / self.spinup_time))

    def distance(self, t):
        """Mean downstream distance x(t) = integral of v from 0 to t."""
        t = np.asarray(t, dtype=float)
        tau = self.spinup_time
        return self.speed * (t - tau * (1.0 - np.exp(-t / tau)))

    def mean_height(self, t):
        """Mean large-grain height H(t), noise-free."""
        t = np.asarray(t, dtype=float)
        if self.rise_rate is not None:
            h = self.h0 + self.rise_rate * t
        else:
            h = self.h0 + self.alpha * np.sqrt(self.distance(t))
        return np.minimum(h, self.top)

    def vx_profile(self, z):
        """Planted layer-averaged flow speed at heights `z` (noise-free)."""
        z = np.asarray(z, dtype=float)
        if self.shear_length is None:
            return self.shear_rate * z
        return self.shear_rate * self.shear_length * (1.0 - np.exp(-z / self.shear_length))

    def spin_profile(self, z):
        """Planted layer-averaged angular velocity at heights `z` (noise-free)."""
        z = np.asarray(z, dtype=float)
        return self.spin * (1.0 + self.spin_base_peak * np.exp(-z / 2.0)
                            + self.spin_surface_peak * np.exp(-(self.surface - z) / 2.0))

    def min_height(self, t):
        """Minimum large-grain height: trails H(t) by a gap that closes at the top."""
        h = self.mean_height(t)
        return h - 4.0 * (self.top - h) / max(self.top - self.h0, 1e-12)

    def time_to_reach(self, height: float) -> float:
        """Exact time at which H(t) reaches `height` (inf if it never does)."""
        if height <= self.h0:
            return 0.0
        if height > self.top:
            return math.inf
        if self.rise_rate is not None:
            return (height - self.h0) / self.rise_rate
        x_target = ((height - self.h0) / self.alpha) ** 2
        lo, hi = 0.0, max(self.t_end, 1.0)
        while self.distance(hi) < x_target:
            hi *= 2
        for _ in range(200):  # bisection: x(t) is monotone
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.distance(mid) < x_target else (lo, mid)
        return hi

    # --- file content ----------------------------------------------------------------------

    @property
    def base_x(self) -> np.ndarray:
        """(n_base,) base disk centres, spacing 1.1 d_base rounded to a whole count."""
        n = round(self.chute_length / (1.1 * BASE_DIAMETER))
        return (np.arange(n) + 0.5) * self.chute_length / n

    def layout(self) -> RunLayout:
        return RunLayout(n_grain=self.n_grain, n_layer=self.n_layer, n_base=self.base_x.size,
                         rotation=self.rotation, grain_fields=tuple(self.grain_fields),
                         chunk_records=self.chunk_records, stress=self.stress_law is not None)

    def scene(self) -> dict:
        """The run's scene in the simulator's layout (sections of parameters), with the
        planted answers in a ``synthetic`` section: what `datasets.identity.scene_key`
        hashes, so that runs differing only in `seed` form one ensemble."""
        interval = max(1, round(self.t_end / max(self.n_time - 1, 1) / DT))
        planted = {k: v for k, v in asdict(self).items() if k in _PLANTED}
        return {
            "name": "synthetic",
            "seed": int(self.seed),
            "grains": {"n_small": int(self.n_small), "n_large": int(self.n_large),
                       "d_small": 1.0, "d_large": float(self.d_large),
                       "d_small_min": float(self.d_small_min)},
            "contact": {"mu": 0.5, "gamma_n": 100.0,
                        "gamma_s": 100.0 if self.rotation else 0.0,
                        "rotation": bool(self.rotation)},
            "chute": {"length": float(self.chute_length), "base_diameter": BASE_DIAMETER},
            "protocol": {"beta_deg": float(self.beta_deg), "g": 10.0, "dt": DT,
                         "settle_steps": SETTLE_STEPS,
                         "steps": int(round(self.t_end / DT))},
            "output": {"interval": int(interval), "layer_width": float(self.layer_width),
                       "grain_fields": list(self.grain_fields),
                       "chunk_records": int(self.chunk_records)},
            "synthetic": planted,
        }

    def attrs(self) -> dict:
        """Global attributes for `RunWriter.create` (param_* as the simulator names them)."""
        scene = self.scene()
        key = identity.scene_key(scene)
        run_id = self.run_id or (f"synthetic-b{self.beta_deg:g}-D{self.d_large:g}-"
                                 f"s{self.seed}-{key[:6]}")
        n_base = self.base_x.size
        attrs = {
            "run_id": run_id,
            "seed": int(self.seed),
            "scene_json": json.dumps(scene, sort_keys=True),
            "software_version": "synthetic",
            "command_line": "analysis.synthetic",
            "dt": DT,
            "layer_width": float(self.layer_width),
            "chute_length": float(self.chute_length),
            "base_diameter": BASE_DIAMETER,
            "base_pitch": self.chute_length / n_base,
            "rotation": bool(self.rotation),
            "title": "synthetic chute-flow run with planted answers",
        }
        for path, value in identity.flat_scene(scene).items():
            if path not in ("name", "seed"):
                attrs[schema.PARAM_PREFIX + path.replace(".", "_", 1)] = value
        attrs.update(self.extra_attrs)
        return attrs

    def static(self) -> dict:
        """Arguments of `RunWriter.write_static`."""
        small = np.ones(self.n_small)
        if self.d_small_min < 1.0:
            rng = np.random.default_rng([self.seed, 1])  # independent of the noise stream
            small = rng.uniform(self.d_small_min, 1.0, self.n_small)
        d = np.concatenate([small, np.full(self.n_large, self.d_large)])
        species = np.concatenate([np.full(self.n_small, schema.SMALL, np.int8),
                                  np.full(self.n_large, schema.LARGE, np.int8)])
        lo = np.arange(self.n_layer) * self.layer_width
        return {"diameter": d, "mass": d ** 2, "species": species, "base_x": self.base_x,
                "layer_bounds": np.stack([lo, lo + self.layer_width], axis=1)}

    def _lattice(self) -> tuple[np.ndarray, np.ndarray]:
        # Small grains on rows below the surface, large grains spread along x.
        n_rows = max(1, int(self.surface) - 1)
        per_row = math.ceil(self.n_small / n_rows) if self.n_small else 1
        k = np.arange(self.n_small)
        xs = ((k % per_row) + 0.5) * self.chute_length / per_row
        ys = 0.5 + (k // per_row) * (self.surface - 1.0) / n_rows
        xl = (np.arange(self.n_large) + 0.5) * self.chute_length / max(self.n_large, 1)
        return np.concatenate([xs, xl]), np.concatenate([ys, np.zeros(self.n_large)])

    def area_fraction(self, z):
        return np.where(z < self.surface, 0.8 * (1.0 + self.layering * np.cos(
            2.0 * np.pi * z / (np.sqrt(3.0) / 2.0))), 0.0)

    def overburden(self, z):
        """Weight per unit length above each layer (layer mean), as analysis.rheology
        computes it from the area fraction: mass 4/pi per unit grain area, g = 10."""
        mass = 4.0 / math.pi * self.area_fraction(z) * self.layer_width
        return 10.0 * (mass[::-1].cumsum()[::-1] - 0.5 * mass)

    def steady_inertial_number(self) -> float:
        """The I at which the planted mu(I) equals tan(beta)."""
        mu_s, mu_2, i_0 = self.stress_law
        mu = math.tan(math.radians(self.beta_deg))
        if not mu_s < mu < mu_2:
            raise ValueError(f"tan(beta) = {mu:.3g} is outside mu_s .. mu_2: no steady flow")
        return i_0 * (mu - mu_s) / (mu_2 - mu)

    def bagnold_profile(self, z):
        """vx at the layer centres: shear rate I sqrt(p / rho) integrated from the base."""
        p = self.overburden(z) * math.cos(math.radians(self.beta_deg))
        rate = self.steady_inertial_number() * np.sqrt(np.maximum(p, 0.0) / (4.0 / math.pi))
        edges = np.concatenate([[0.0], z])
        mid = np.concatenate([[rate[0]], 0.5 * (rate[1:] + rate[:-1])])
        return np.cumsum(mid * np.diff(edges))

    def _stress_record(self, z, sampled: bool) -> dict:
        b = math.radians(self.beta_deg)
        w = self.overburden(z)
        nan = np.full(z.shape, np.nan)
        zero = np.zeros(z.shape)
        weight = 10.0 * float(self.static()["mass"].sum()) / self.chute_length
        energy = {"elastic_energy": 0.0, "gravity_potential_energy": 0.0}
        if not sampled:
            return {"stress_steps": 0, **{n: nan for n in schema.STRESS_LAYER_VARIABLES},
                    **{n: np.nan for n in schema.DISSIPATION_VARIABLES},
                    "base_traction_x": np.nan, "base_traction_y": np.nan, **energy}
        return {"stress_steps": 100, "stress_xx_layer": -w * math.cos(b),
                "stress_xy_layer": w * math.sin(b), "stress_yx_layer": w * math.sin(b),
                "stress_yy_layer": -w * math.cos(b), "kinetic_stress_xx_layer": zero,
                "kinetic_stress_xy_layer": zero, "kinetic_stress_yy_layer": zero,
                "base_traction_x": weight * math.sin(b), "base_traction_y": -weight * math.cos(b),
                "dissipated_normal": 0.0, "dissipated_viscous": 0.0, "dissipated_coulomb": 0.0,
                **energy}

    def records(self) -> Iterator[dict]:
        """One dict per record: ``time``, ``step`` and every record variable of the layout."""
        rng = np.random.default_rng(self.seed)
        noise = (lambda shape=None: rng.normal(0.0, self.noise, shape)) if self.noise else (
            lambda shape=None: 0.0 if shape is None else np.zeros(shape))
        z = (np.arange(self.n_layer) + 0.5) * self.layer_width
        filled = z < self.surface
        n_filled = max(int(filled.sum()), 1)
        x0, y0 = self._lattice()
        offsets = np.linspace(-1.0, 1.0, self.n_large) if self.n_large > 1 else np.zeros(
            self.n_large)
        large = slice(self.n_small, self.n_grain)
        profile_steps = round(self.t_end / max(self.n_time - 1, 1) / DT)
        ybar = max(float(np.mean(y0[: self.n_small])) if self.n_small else 1.0, 1e-9)
        for t in self.times:
            v, xd = float(self.flow_speed(t)), float(self.distance(t))
            h, hmin = float(self.mean_height(t)), float(self.min_height(t))
            has_large = self.n_large > 0
            rec = {
                "time": float(t),
                "step": SETTLE_STEPS + round(t / DT),
                "mean_vx": v + noise(),
                "mean_height_large": h + noise() if has_large else np.nan,
                "min_height_large": hmin + noise() if has_large else np.nan,
                "mean_height_small": self.surface / 2,
                "mean_downstream_distance": xd,
                "surface_height": self.surface,
                "kinetic_energy": 0.5 * self.n_grain * v ** 2,
                "max_overlap": 0.01,
                "neighbor_rebuilds": 5,
                "profile_steps": profile_steps if t > 0 else 0,
                "vx_layer": np.where(filled, self.vx_profile(z) + noise(z.shape), np.nan),
                "count_layer": np.where(filled, self.n_grain / n_filled, 0.0),
                "count_large_layer": np.where(
                    (z - self.layer_width / 2 <= h) & (h < z + self.layer_width / 2),
                    float(self.n_large), 0.0),
                "area_fraction_layer": self.area_fraction(z),
            }
            if self.stress_law is not None:
                rec.update(self._stress_record(z, t > 0))
                rec["vx_layer"] = np.where(filled, self.bagnold_profile(z), np.nan)
            if self.rotation:
                rec["rotational_energy"] = 0.01 * self.n_grain
                rec["omega_layer"] = np.where(filled, self.spin_profile(z) + noise(z.shape),
                                              np.nan)
            y = y0.copy()
            y[large] = h + offsets * (h - hmin)
            vx = v * y / ybar
            grain = {"x": x0 + xd * y / ybar, "y": y, "vx": vx, "vy": np.zeros_like(y),
                     "omega": np.full_like(y, self.spin)}
            for name in self.layout().grain_fields:
                rec[name] = grain[name]
            yield rec

    # --- output ------------------------------------------------------------------------------

    def write(self, path: str | os.PathLike, *, overwrite: bool = False) -> pathlib.Path:
        """Write the run through `RunWriter`; returns the final path."""
        writer = RunWriter.create(path, self.layout(), self.attrs(), overwrite=overwrite)
        with writer:
            writer.write_static(**self.static())
            writer.log_event("tilt", f"tilt to beta = {self.beta_deg:g} deg", time=0.0,
                             step=SETTLE_STEPS)
            for rec in self.records():
                writer.append(**rec)
            writer.sync()
        return writer.final_path


def write_runs(directory: str | os.PathLike, runs: Sequence[SyntheticRun], *,
               stem: str = "run") -> list[pathlib.Path]:
    """Write several synthetic runs as ``<directory>/<stem>-<i>.nc``; returns the paths."""
    directory = pathlib.Path(directory)
    return [run.write(directory / f"{stem}-{i:03d}.nc") for i, run in enumerate(runs)]


def ensemble(n: int, **kwargs) -> list[SyntheticRun]:
    """`n` runs that differ only in seed (0 .. n-1); `kwargs` set the other parameters."""
    base = SyntheticRun(**kwargs)
    return [replace(base, seed=base.seed + i) for i in range(n)]


def to_dataset(run: SyntheticRun) -> xr.Dataset:
    """The run as an in-memory dataset shaped like a file read by `datasets.open_run`."""
    recs = list(run.records())
    static = run.static()
    data = {}
    for var in run.layout().variables:
        if var.role == schema.RECORD:
            data[var.name] = (var.dims, np.stack([np.asarray(r[var.name]) for r in recs]))
        elif var.role == schema.STATIC:
            data[var.name] = (var.dims, static[var.name])
    ds = xr.Dataset(data, coords={
        schema.TIME: [r["time"] for r in recs],
        "step": (schema.TIME, [r["step"] for r in recs]),
        schema.GRAIN: np.arange(run.n_grain),
        schema.LAYER: static["layer_bounds"].mean(axis=1),
        "layer_bounds": ((schema.LAYER, schema.NV), static["layer_bounds"]),
    })
    for var in run.layout().variables:
        if var.name in ds.variables:
            ds[var.name].attrs.update({"long_name": var.long_name,
                                       **({"units": var.units} if var.units else {})})
    attrs = run.attrs()
    attrs["run_status"] = schema.RUN_STATUS_COMPLETED
    ds.attrs = {k: (int(v) if isinstance(v, bool) else v) for k, v in attrs.items()}
    return ds
