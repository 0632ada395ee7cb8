"""The onset slope: the smallest inclination at which the large grains rise, and how each
ingredient of a scene moves it.

A study of this kind runs a base scene and variants of it that change one ingredient each
(gravity, the base roughness, the damping, ...), every one at a few slopes β and seeds.
`onset_table` groups such runs by scene (`analysis.ensemble.groups` with ``by="beta"``),
names each scene's ingredient by the parameters in which it differs from the base (the
value most of the scenes share), and gives per ingredient and β whether the large grains
rose (`analysis.segregation.rise_test`, per run), their rise and climb rate
(`analysis.fits.rise_rate`), the surface height, and the layering of the pile
(`layering`). The onset slope of an ingredient is then `ONSET_RULE`.

`layering` measures how strongly the grains stack in layers parallel to the base: the
relative RMS of the density profile ``area_fraction_layer`` over the bulk of the flowing
layer once its linear trend is removed (0 for a uniform density; order 1 for grains sitting
on discrete rows). It needs profile layers thinner than a grain (``output.layer_width``
0.25, say): a grain's area counts in the layer of its centre.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import fits, profiles, segregation, windows
from datasets import schema

RUN, TIME, LAYER = schema.RUN, schema.TIME, schema.LAYER

#: The bulk of the layer for `layering`: this far above the base ...
BULK_BOTTOM = 2.0
#: ... and this far below the surface [small-grain diameters].
BULK_TOP = 3.0
#: An ingredient rose at a slope when at least this fraction of its runs rose.
ROSE_FRACTION = 0.5

ONSET_RULE = (f"the onset slope is the smallest β tested at which the large grains rose in "
              f"at least {ROSE_FRACTION:.0%} of the runs and did so at every larger β tested "
              f"(rose: {windows.RULES['rise']}); '> β' when they rose at no slope tested, "
              f"'≤ β' when they rose at the smallest")
LAYERING_RULE = (f"layering: RMS of the area-fraction profile about its straight-line trend, "
                 f"over the layers from {BULK_BOTTOM:g} d above the base to {BULK_TOP:g} d "
                 f"below the surface (steady-tail mean), relative to its mean; time-averaged "
                 f"after the spin-up, per run, then the mean over the runs")


def layering(runs: xr.Dataset) -> xr.DataArray:
    """Layering index of each run (see the module docstring and `LAYERING_RULE`).

    Returns
    -------
    xarray.DataArray, dims (run,)
        NaN for a run whose bulk holds fewer than 4 layers.
    """
    r = ens.as_runs(runs)
    t_min = float(np.nanmax(windows.spinup_end(r).compute().to_numpy()))
    phi = profiles.per_run_profile(r, "area_fraction_layer",
                                   t_min=t_min if np.isfinite(t_min) else None).compute()
    surface = windows.tail_mean(ens.series(windows.after_tilt(r)["surface_height"])).compute()
    z = phi[LAYER].to_numpy().astype(float)
    out = np.full(phi.sizes[RUN], np.nan)
    for i in range(phi.sizes[RUN]):
        p = phi.isel({RUN: i}).to_numpy()
        bulk = (z >= BULK_BOTTOM) & (z <= float(surface[i]) - BULK_TOP) & np.isfinite(p)
        if bulk.sum() < 4:
            continue
        resid = windows.detrended(z[bulk], p[bulk])
        out[i] = float(np.sqrt(np.mean(resid ** 2)) / np.mean(p[bulk]))
    return xr.DataArray(out, dims=RUN, coords={c: r[c] for c in ens.run_coords(r)},
                        attrs={"long_name": "layering index of the pile", "units": "1",
                               "rule": LAYERING_RULE})


@dataclass
class Point:
    """One ingredient at one slope."""

    beta: float
    n_runs: int
    n_rose: int
    rise: float
    rise_se: float
    rate: float
    rate_se: float
    surface: float
    surface_se: float
    layering: float
    layering_se: float
    run_ids: list = field(default_factory=list)

    @property
    def rose(self) -> bool:
        return self.n_runs > 0 and self.n_rose >= ROSE_FRACTION * self.n_runs


@dataclass
class Ingredient:
    """One scene of the study (the base case, or one ingredient changed) at every slope."""

    name: str                       # "base case", or the parameters changed ("g = 5")
    params: dict                    # the parameters changed and their values
    points: list[Point] = field(default_factory=list)

    @property
    def betas(self) -> list[float]:
        return [p.beta for p in self.points]

    def at(self, beta: float) -> Point | None:
        return next((p for p in self.points if p.beta == beta), None)

    @property
    def onset(self) -> float | None:
        """The onset slope (`ONSET_RULE`); None when the large grains rose at no slope."""
        pts = sorted(self.points, key=lambda p: p.beta)
        for k, p in enumerate(pts):
            if all(q.rose for q in pts[k:]):
                return p.beta
        return None

    @property
    def onset_text(self) -> str:
        pts = sorted(self.points, key=lambda p: p.beta)
        if not pts:
            return "n/a"
        onset = self.onset
        if onset is None:
            return f"> {pts[-1].beta:g}"
        if onset == pts[0].beta:
            return f"≤ {onset:g}"
        below = max(p.beta for p in pts if p.beta < onset)
        return f"{onset:g} (not at {below:g})"

    def to_json(self) -> dict:
        return {"name": self.name, "params": self.params, "onset": self.onset,
                "onset_text": self.onset_text,
                "points": [p.__dict__ for p in sorted(self.points, key=lambda p: p.beta)]}


def _stats(values: np.ndarray) -> tuple[float, float]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float(
        "nan")


def onset_table(runs: xr.Dataset, *, by: str = "beta", ignore: tuple[str, ...] = ()
                ) -> list[Ingredient]:
    """Per ingredient (scene apart from `by`) and slope: rose, rise, rate, surface, layering.

    Parameters
    ----------
    runs : xarray.Dataset
        The runs of the study (several scenes, several slopes, seeds).
    by : str
        The slope parameter (``beta``).
    ignore : tuple of str
        Scene sections (``"synthetic"``) or parameters (``section.key``) that do not name
        an ingredient: runs that differ only there are one ingredient.

    Returns
    -------
    list of Ingredient
        The base case first (the scene whose parameters are the most common values), then
        the others by name.
    """
    r = ens.as_runs(runs)
    found = ens.groups(r, by)
    test = segregation.rise_test(r).compute()
    rate = fits.rise_rate(r)["rate"].compute().to_numpy()
    surf = windows.tail_mean(ens.series(windows.after_tilt(r)["surface_height"])).compute()
    layer = layering(r).to_numpy()
    surf = surf.to_numpy()
    rose, rise = test["rose"].to_numpy(), test["rise"].to_numpy()
    ids = r["run_id"].to_numpy() if "run_id" in r.coords else np.arange(r.sizes[RUN])

    def named(k: str) -> bool:
        path = ens.SHORT_PATHS.get(k, k)
        return k not in ignore and path not in ignore and path.split(".")[0] not in ignore

    # base values: the value most scenes share, per parameter that differs
    names = sorted({k for g in found for k in g.params if named(k)})
    base = {k: Counter(_hashable(g.params[k]) for g in found).most_common(1)[0][0]
            for k in names}
    members: dict[tuple, dict[float, list[np.ndarray]]] = {}
    labels: dict[tuple, tuple[str, dict]] = {}
    for g in found:
        changed = {k: v for k, v in g.params.items() if named(k) and _hashable(v) != base[k]}
        key = tuple(sorted((k, _hashable(v)) for k, v in changed.items()))
        labels.setdefault(key, (", ".join(ens.format_value(k, v) for k, v in changed.items())
                                or "base case", {k: _plain(v) for k, v in changed.items()}))
        members.setdefault(key, {}).setdefault(float(g.value), []).append(g.index)
    out = []
    for key, slopes in members.items():
        ing = Ingredient(*labels[key])
        for beta, parts in sorted(slopes.items()):
            i = np.concatenate(parts)
            ing.points.append(Point(beta, int(i.size), int(np.sum(rose[i])), *_stats(rise[i]),
                                    *_stats(rate[i]), *_stats(surf[i]), *_stats(layer[i]),
                                    [str(v) for v in ids[i]]))
        out.append(ing)
    return sorted(out, key=lambda ing: (ing.name != "base case", ing.name))


def _hashable(v):
    v = v.item() if hasattr(v, "item") else v
    return round(v, 9) if isinstance(v, float) else v


def _plain(v):
    v = v.item() if hasattr(v, "item") else v
    return v if isinstance(v, (int, float, str, bool)) else str(v)


def follows(table: list[Ingredient], beta: float) -> dict:
    """Whether the onset follows the layering: Spearman's rank correlation, over the
    ingredients, between the layering at slope `beta` and (a) the onset slope (as the
    midpoint of its bracket; an open bracket at its end), (b) the rise at `beta`."""
    from scipy import stats

    lay, onset, rise = [], [], []
    for ing in table:
        p = ing.at(beta)
        if p is None or not np.isfinite(p.layering):
            continue
        pts = sorted(ing.betas)
        o = ing.onset
        if o is None:
            o = pts[-1] + 1.0  # above the bracket
        elif o != pts[0]:
            o = 0.5 * (o + max(b for b in pts if b < o))
        lay.append(p.layering)
        onset.append(o)
        rise.append(p.rise)
    res = {"n": len(lay), "beta": beta}
    for name, y in (("onset", onset), ("rise", rise)):
        if len(lay) >= 4 and np.ptp(y) > 0 and np.ptp(lay) > 0:
            rho, p = stats.spearmanr(lay, y)
            res[name] = {"rho": float(rho), "p": float(p)}
        else:
            res[name] = {"rho": float("nan"), "p": float("nan")}
    return res


def plot_onset(table: list[Ingredient], ax=None):
    """The rise of the mean large-grain height against β, one curve per ingredient, each
    point marked filled where the large grains rose (`ONSET_RULE`)."""
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(7.5, 5.0), layout="constrained")
    for k, ing in enumerate(table):
        pts = sorted(ing.points, key=lambda p: p.beta)
        b = np.array([p.beta for p in pts]) + 0.06 * (k - len(table) / 2)
        rise = np.array([p.rise for p in pts])
        err = np.array([p.rise_se if np.isfinite(p.rise_se) else 0.0 for p in pts])
        style = "-" if ing.name == "base case" else "--" if k % 2 else ":"
        line = ax.errorbar(b, rise, yerr=err, linestyle=style, capsize=2,
                           linewidth=2.2 if ing.name == "base case" else 1.0,
                           label=f"{ing.name}: onset {ing.onset_text}")
        color = line[0].get_color()
        rose = np.array([p.rose for p in pts])
        ax.plot(b[rose], rise[rose], "o", color=color, ms=5)
        ax.plot(b[~rose], rise[~rose], "o", mfc="white", color=color, ms=5)
    ax.axhline(windows.MIN_RISE, color="0.6", linewidth=0.8, linestyle=":")
    ax.set_xlabel("chute inclination β [degrees]")
    ax.set_ylabel("rise of the mean large-grain height, tilt to steady tail [d]")
    ax.set_title("onset of the rise: filled = rose (rise test), open = did not", fontsize="medium")
    ax.legend(fontsize="x-small", ncol=2)
    return ax
