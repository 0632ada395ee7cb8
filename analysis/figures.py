"""The paper's figures, one function each: ``figNN(runs, ax=None, ...) -> (ax, data)``.

Hirshfeld & Rapaport (1997) draw thirteen figures; each function here draws one from run
files opened with `analysis.open_runs` (or one run from `analysis.open_run`) and returns the
Axes and the numbers it drew as an `xarray.Dataset` (computed, with the rules and windows of
`analysis.windows` in its ``attrs``). Nothing here computes a statistic of its own: the
curves are `analysis.segregation`, `analysis.profiles` and `analysis.fits` results drawn by
`analysis.plots`, so the script that reproduces the paper, the tour notebook and
``chute-analyze figure N`` draw the same thing.

| function | paper | what | grouped by (default) |
| --- | --- | --- | --- |
| `fig01` | Fig. 1 | mean large-grain height against time, surface height dotted | β |
| `fig02` | Fig. 2 | mean and minimum large-grain height against time | one scene |
| `fig03` | Fig. 3 | mean flow speed (all grains) against time | β |
| `fig04` | Fig. 4 | mean large-grain height against mean downstream distance, sqrt-law fits | β |
| `fig05`, `fig06` | Figs. 5, 6 | snapshots early and late in one run | one run |
| `fig07` | Fig. 7 | mean large-grain height against time | rotation |
| `fig08` | Fig. 8 | mean flow speed against time | rotation |
| `fig09` | Fig. 9 | flow speed against mean large-grain height | rotation |
| `fig10` | Fig. 10 | mean large-grain height against time | small-grain sizes |
| `fig11` | Fig. 11 | height of a single large grain against time, spread over runs | D |
| `fig12` | Fig. 12 | layer-averaged flow speed against height | β |
| `fig13` | Fig. 13 | layer-averaged angular velocity against height | β |

`FIGURES` maps the figure number to its function.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import fits, plots, profiles, render, segregation, windows
from analysis.errors import AnalysisError
from datasets import schema

TIME, RUN, GROUP = schema.TIME, schema.RUN, ens.GROUP

#: Early snapshot (Fig. 5): the record nearest this fraction of the run after the tilt.
EARLY_SNAPSHOT = 0.05
#: Fig. 11: error bars drawn at about this many times.
ERRORBAR_POINTS = 25
BAND = "band: ±1 s.e. over runs, where n ≥ 2"


def _axes(ax, size=(6.4, 4.4)):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=size, layout="constrained")
    return ax


def _title(ax, number: int, what: str, window: str = "") -> None:
    ax.set_title(f"Fig. {number}: {what}" + (f"\n{window}" if window else ""),
                 fontsize="medium")


def _colors(ax, n: int) -> list:
    """Colours of the last `n` lines drawn (one per group, in group order)."""
    return [line.get_color() for line in ax.lines[-n:]] if n else []


def _groups_of(res: xr.Dataset) -> int:
    return int(res.sizes.get(GROUP, 1))


def _rules(*names: str) -> dict:
    return {f"rule_{n}": windows.RULES[n] for n in names}


def _rename(res: xr.Dataset, prefix: str) -> xr.Dataset:
    return res.rename({v: f"{prefix}_{v}" for v in res.data_vars})


def _merge(*parts: xr.Dataset, attrs: dict) -> xr.Dataset:
    out = xr.merge(parts, combine_attrs="drop", compat="override", join="outer")
    out.attrs = {k: v for k, v in attrs.items() if v is not None}
    return out


def _surface_lines(ax, surf: xr.Dataset, colors: list) -> None:
    for (_, _, sub), color in zip(ens.group_rows(surf), colors):
        ax.plot(sub[TIME].to_numpy(), sub["avg"].to_numpy(), ":", color=color, linewidth=1)


# --- Figs. 1-4: segregation and flow against time and distance -----------------------------


def fig01(runs: xr.Dataset, ax=None, *, by: str = "beta"):
    """Fig. 1: mean large-grain height against time, one curve per inclination (dotted: the
    surface height of the same runs).

    Returns
    -------
    (Axes, xarray.Dataset)
        ``height_avg``, ``height_sem``, ``height_n``, ``surface_avg``, ... along
        ([group,] time).
    """
    ax = _axes(ax)
    h = segregation.height_vs_time(runs, "mean", by=by).compute()
    surf = segregation.time_series(runs, "surface_height", by=by).compute()
    plots.plot_curve(h, ax=ax, title=False)
    _surface_lines(ax, surf, _colors(ax, _groups_of(h)))
    _title(ax, 1, "mean large-grain height (dotted: surface height)",
           plots.time_window_text(h))
    data = _merge(_rename(h, "height"), _rename(surf, "surface"),
                  attrs={**h.attrs, "figure": 1, **_rules("after_tilt")})
    return ax, data


def fig02(runs: xr.Dataset, ax=None):
    """Fig. 2: mean and minimum large-grain height against time, for one scene (select the
    runs of one inclination first).

    Raises
    ------
    AnalysisError
        When the runs belong to several scenes.
    """
    _one_scene(runs, "Fig. 2")
    ax = _axes(ax)
    mean = segregation.height_vs_time(runs, "mean").compute()
    low = segregation.height_vs_time(runs, "min").compute()
    surf = segregation.time_series(runs, "surface_height").compute()
    plots.plot_curve(mean, ax=ax, label="mean height", title=False)
    plots.plot_curve(low, ax=ax, label="minimum height", title=False,
                     ylabel=plots.quantity_label("mean_height_large",
                                                 name="large-grain height"))
    ax.plot(surf[TIME].to_numpy(), surf["avg"].to_numpy(), "k:", linewidth=1,
            label="surface height")
    ax.legend(fontsize="small", title=BAND, title_fontsize="small")
    _title(ax, 2, f"mean and minimum large-grain height{_scene_text(runs)}",
           plots.time_window_text(mean))
    data = _merge(_rename(mean, "mean_height"), _rename(low, "min_height"),
                  _rename(surf, "surface"), attrs={**mean.attrs, "figure": 2})
    return ax, data


def fig03(runs: xr.Dataset, ax=None, *, by: str = "beta"):
    """Fig. 3: mean flow speed of all grains against time, one curve per inclination.

    Returns
    -------
    (Axes, xarray.Dataset)
        ``avg``, ``sem``, ``n`` along ([group,] time) and the end of each run's spin-up
        (``t_spinup``, per run).
    """
    ax = _axes(ax)
    v = segregation.flow_speed(runs, by=by).compute()
    plots.plot_curve(v, ax=ax, title=False)
    _title(ax, 3, "mean flow speed (all grains)", plots.time_window_text(v))
    spin = windows.spinup_end(ens.as_runs(runs)).compute().rename("t_spinup")
    data = _merge(v, spin.to_dataset(), attrs={**v.attrs, "figure": 3,
                                                **_rules("spinup")})
    return ax, data


def fig04(runs: xr.Dataset, ax=None, *, by: str = "beta", n_boot: int = 300, seed: int = 0):
    """Fig. 4: mean large-grain height against the mean downstream distance, with the sqrt
    law ``h = h(0) + alpha sqrt(x)`` fitted to the rise (`analysis.fits.sqrt_law`) and the
    verdict on it from the free exponent (`analysis.fits.power_law`, `analysis.fits.verdict`)
    drawn over each group whose large grains rose (dashed, over its fit window).

    Returns
    -------
    (Axes, xarray.Dataset)
        The curve (``avg``, ``sem``, ``n``, ``distance`` along ([group,] time)) and per group
        ``alpha_pooled``, ``alpha_pooled_se``, ``b_pooled``, ``b_pooled_se``, ``n_rose``,
        ``x_end`` and ``verdict``.
    """
    ax = _axes(ax)
    curve = segregation.height_vs_distance(runs, "mean", by=by).compute()
    sq = fits.sqrt_law(runs, by=by, n_boot=n_boot, seed=seed).compute()
    pw = fits.power_law(runs, by=by, n_boot=max(50, n_boot // 3), seed=seed).compute()
    words = fits.verdict(pw)
    plots.plot_curve(curve, ax=ax, x="distance", title=False)
    colors = _colors(ax, _groups_of(curve))
    per_group = []
    verdicts = np.atleast_1d(words["group_verdict"].to_numpy())
    for i, ((label, n, c), (_, _, s)) in enumerate(zip(ens.group_rows(curve),
                                                         ens.group_rows(sq))):
        p = pw.isel({GROUP: i}) if GROUP in pw.dims else pw
        runs_of = ens.runs_of_group(sq, label)
        x_end = plots.nan_reduce(np.nanmax, sq["x_end"].to_numpy()[runs_of])
        alpha, alpha_se = float(s["alpha_pooled"]), float(s["alpha_pooled_se"])
        h0 = float(c["avg"].to_numpy()[0])
        per_group.append([alpha, alpha_se, float(p["b_pooled"]), float(p["b_pooled_se"]),
                          int(s["n_rose"]), x_end, str(verdicts[i])])
        if np.isfinite(alpha) and np.isfinite(x_end):
            xs = np.linspace(0.0, x_end, 200)
            ax.plot(xs, h0 + alpha * np.sqrt(xs), "--", color=colors[i], linewidth=1.5,
                    label=f"h(0) + α√x, α = {alpha:.3g} ± {alpha_se:.2g}; {verdicts[i]}")
    ax.legend(fontsize="x-small", title=BAND, title_fontsize="x-small")
    _title(ax, 4, "mean large-grain height against distance; dashed: sqrt-law fits",
           plots.time_window_text(curve))
    names = ("alpha_pooled", "alpha_pooled_se", "b_pooled", "b_pooled_se", "n_rose", "x_end",
             "verdict")
    cols = list(zip(*per_group)) if per_group else [[] for _ in names]
    dim = (GROUP,) if GROUP in curve.dims else ()
    fitted = xr.Dataset({name: (dim, np.asarray(col) if dim else np.asarray(col[0]))
                         for name, col in zip(names, cols)})
    if dim:
        fitted = fitted.assign_coords({GROUP: curve[GROUP]})
    data = _merge(curve, fitted, attrs={
        **curve.attrs, "figure": 4, "fit": sq.attrs.get("fit_range"),
        "h_definition": sq.attrs.get("h_definition"), "verdict_rule": words.attrs["rule"],
        **_rules("rise", "plateau")})
    return ax, data


# --- Figs. 5, 6: snapshots -------------------------------------------------------------------


def _snapshot(runs, number: int, when: str, time, run, ax):
    one = render.select_run(runs, run)
    t = one[TIME].to_numpy()
    t = t[t >= 0]
    if t.size == 0:
        raise AnalysisError(f"Fig. {number}: the run has no records after the tilt")
    if time is None:
        time = float(t[-1]) if when == "late" else float(
            t[np.argmin(np.abs(t - EARLY_SNAPSHOT * t[-1]))])
    ax = _axes(ax, (10, 4.2))
    render.snapshot(one, time, ax=ax)
    f = render.frame(one, time)
    beta = f["beta_deg"]
    scene = f", β = {float(beta):g}°" if beta is not None else ""
    ax.set_title(f"Fig. {number}: {when} snapshot, t = {f['time']:.4g}{scene} "
                 f"(large grains in red)", fontsize="medium")
    large = f["large"]
    data = xr.Dataset(
        {"x": ("grain", f["x"]), "y": ("grain", f["y"]), "diameter": ("grain", f["d"]),
         "large": ("grain", large.astype(np.int8)),
         "mean_height_large": ((), float(np.mean(f["y"][large])) if large.any() else np.nan),
         "min_height_large": ((), float(np.min(f["y"][large])) if large.any() else np.nan)},
        attrs={"figure": number, "time": float(f["time"]), "chute_length": float(f["L"]),
               "long_name": "grains drawn (x wrapped into [0, L))", "units": "1"})
    return ax, data


def fig05(runs: xr.Dataset, ax=None, *, time: float | None = None, run: int | str = 0):
    """Fig. 5: a snapshot early in one run (default: the record nearest
    `EARLY_SNAPSHOT` of its duration). Needs the per-grain series ``x`` and ``y``."""
    return _snapshot(runs, 5, "early", time, run, ax)


def fig06(runs: xr.Dataset, ax=None, *, time: float | None = None, run: int | str = 0):
    """Fig. 6: a snapshot late in the same run (default: its last record)."""
    return _snapshot(runs, 6, "late", time, run, ax)


# --- Figs. 7-10: what changes the segregation ---------------------------------------------------


def fig07(runs: xr.Dataset, ax=None, *, by: str = "rotation"):
    """Fig. 7: mean large-grain height against time, with and without rotation."""
    ax = _axes(ax)
    h = segregation.height_vs_time(runs, "mean", by=by).compute()
    plots.plot_curve(h, ax=ax, title=False)
    _title(ax, 7, "mean large-grain height, with and without rotation",
           plots.time_window_text(h))
    return ax, _merge(h, attrs={**h.attrs, "figure": 7})


def fig08(runs: xr.Dataset, ax=None, *, by: str = "rotation"):
    """Fig. 8: mean flow speed against time, with and without rotation."""
    ax = _axes(ax)
    v = segregation.flow_speed(runs, by=by).compute()
    plots.plot_curve(v, ax=ax, title=False)
    _title(ax, 8, "mean flow speed, with and without rotation", plots.time_window_text(v))
    return ax, _merge(v, attrs={**v.attrs, "figure": 8})


def fig09(runs: xr.Dataset, ax=None, *, by: str = "rotation"):
    """Fig. 9: flow speed against the mean large-grain height, with and without rotation.

    Thick: `analysis.segregation.speed_vs_height` (records binned in height, spin-up left
    out). Thin: the ensemble means of speed and height at equal times from the tilt to the
    end of the later spin-up, in time order (where the speed changes at nearly fixed
    height).

    Returns
    -------
    (Axes, xarray.Dataset)
        ``binned_avg``, ``binned_sem``, ``binned_n`` along ([group,] height) and
        ``speed_avg``, ``height_avg`` (and errors) along ([group,] time) up to the end of the
        later spin-up.
    """
    ax = _axes(ax)
    binned = segregation.speed_vs_height(runs, by=by).compute()
    v = segregation.flow_speed(runs, by=by).compute()
    h = segregation.height_vs_time(runs, "mean", by=by).compute()
    t_spin = float(np.nanmax(windows.spinup_end(ens.as_runs(runs)).compute().to_numpy()))
    plots.plot_curve(binned, ax=ax, x="height", title=False, linewidth=2)
    colors = _colors(ax, _groups_of(binned))
    early = v[TIME] <= t_spin
    keep = np.flatnonzero(early.to_numpy())
    for (_, _, vs), (_, _, hs), color in zip(ens.group_rows(v), ens.group_rows(h), colors):
        ax.plot(hs["avg"].where(early).to_numpy(), vs["avg"].where(early).to_numpy(),
                color=color, linewidth=0.8, alpha=0.8)
    ax.set_xlabel(plots.LABELS["height"])
    _title(ax, 9, "flow speed against large-grain height",
           f"thick: binned in height after the spin-up; thin: t ≤ {t_spin:.3g} in time order")
    data = _merge(_rename(binned, "binned"),
                  _rename(v.isel({TIME: keep}), "speed"),
                  _rename(h.isel({TIME: keep}), "height"),
                  attrs={"figure": 9, "t_spinup_max": t_spin, "form": binned.attrs["form"],
                         **_rules("spinup")})
    return ax, data


def fig10(runs: xr.Dataset, ax=None, *, by: str = "d_small_min"):
    """Fig. 10: mean large-grain height against time, monodisperse against polydisperse
    small grains (dotted: the surface heights)."""
    ax = _axes(ax)
    h = segregation.height_vs_time(runs, "mean", by=by).compute()
    surf = segregation.time_series(runs, "surface_height", by=by).compute()
    plots.plot_curve(h, ax=ax, title=False)
    _surface_lines(ax, surf, _colors(ax, _groups_of(h)))
    _title(ax, 10, "constant and mixed small-grain sizes (dotted: surface height)",
           plots.time_window_text(h))
    data = _merge(_rename(h, "height"), _rename(surf, "surface"),
                  attrs={**h.attrs, "figure": 10})
    return ax, data


def fig11(runs: xr.Dataset, ax=None, *, by: str = "D"):
    """Fig. 11: height of a single large grain against time for several size ratios D;
    error bars are the spread (standard deviation) over the runs, as in the paper.

    Returns
    -------
    (Axes, xarray.Dataset)
        ``avg``, ``sem``, ``n`` and ``spread`` along ([group,] time).
    """
    ax = _axes(ax)
    h = segregation.height_vs_time(runs, "mean", by=by).compute()
    spread = (h["sem"] * np.sqrt(h["n"])).assign_attrs(
        long_name="standard deviation over runs", units="1")
    h = h.assign(spread=spread)
    step = max(1, h.sizes[TIME] // ERRORBAR_POINTS)
    for label, n, sub in ens.group_rows(h):
        t, m, s = (sub[k].to_numpy() for k in (TIME, "avg", "spread"))
        ok = np.isfinite(m)
        t, m, s = t[ok][::step], m[ok][::step], s[ok][::step]
        ax.errorbar(t, m, yerr=np.where(np.isfinite(s), s, 0.0), capsize=2, marker="o", ms=3,
                    label=plots.group_label(label, n))
    ax.set_xlabel(plots.LABELS["time"])
    ax.set_ylabel(plots.quantity_label("mean_height_large", name="height of the large grain"))
    ax.legend(fontsize="small", title="error bars: spread over runs", title_fontsize="small")
    _title(ax, 11, "a single large grain", plots.time_window_text(h))
    return ax, _merge(h, attrs={**h.attrs, "figure": 11})


# --- Figs. 12, 13: profiles ----------------------------------------------------------------------


def fig12(runs: xr.Dataset, ax=None, *, by: str = "beta", t_min: float | None = None):
    """Fig. 12: layer-averaged flow speed against height, one profile per inclination
    (`analysis.profiles.velocity_profile`; after the spin-up unless `t_min` is given)."""
    ax = _axes(ax, (5.6, 5.6))
    res = profiles.velocity_profile(runs, by=by, t_min=t_min,
                                    skip_spinup=t_min is None).compute()
    plots.plot_profile(res, ax=ax, title=False)
    _title(ax, 12, "layer-averaged flow speed", _profile_window(res))
    return ax, _merge(res, attrs={**res.attrs, "figure": 12})


def fig13(runs: xr.Dataset, ax=None, *, by: str = "beta", t_min: float | None = None):
    """Fig. 13: layer-averaged angular velocity (counter-clockwise positive) against height,
    one profile per inclination (`analysis.profiles.spin_profile`)."""
    ax = _axes(ax, (5.6, 5.6))
    res = profiles.spin_profile(runs, by=by, t_min=t_min,
                                skip_spinup=t_min is None).compute()
    plots.plot_profile(res, ax=ax, title=False)
    ax.axvline(0.0, color="0.6", linewidth=0.8)
    _title(ax, 13, "layer-averaged angular velocity (ccw > 0)", _profile_window(res))
    return ax, _merge(res, attrs={**res.attrs, "figure": 13})


def _profile_window(res: xr.Dataset) -> str:
    text = plots.time_window_text(res)
    return text + (", after the spin-up" if res.attrs.get("skip_spinup") else "")


# --- helpers -------------------------------------------------------------------------------------


def _one_scene(runs: xr.Dataset, what: str) -> None:
    found = ens.groups(ens.as_runs(runs))
    if len(found) > 1:
        raise AnalysisError(f"{what} draws one scene; the runs hold {len(found)}: "
                            + "; ".join(g.label for g in found) + " (select one first)")


def _scene_text(runs: xr.Dataset) -> str:
    r = ens.as_runs(runs)
    if "beta_deg" in r.coords:
        return f", β = {float(r['beta_deg'].to_numpy()[0]):g}°"
    return ""


FIGURES = {1: fig01, 2: fig02, 3: fig03, 4: fig04, 5: fig05, 6: fig06, 7: fig07, 8: fig08,
           9: fig09, 10: fig10, 11: fig11, 12: fig12, 13: fig13}


def figure(number: int, runs: xr.Dataset, ax=None, **kwargs):
    """Draw paper figure `number` (1-13) from `runs`; returns (Axes, data)."""
    try:
        func = FIGURES[int(number)]
    except (KeyError, ValueError):
        raise AnalysisError(f"figure {number!r}: the paper has Figs. 1-13") from None
    return func(runs, ax=ax, **kwargs)
