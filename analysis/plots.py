"""Plots of analysis results: curves and profiles with standard-error bands, fits, scalars.

Each function takes a result of `analysis.profiles`, `analysis.segregation` or
`analysis.fits`, draws on `ax` (a new figure when None) and returns the Axes. A grouped
result (a ``group`` dimension) gives one curve per group, labelled by what differs between
the groups (``β = 20°, rotation off``) and the number of runs behind it. Axes name the
quantity and its unit as the run files state them: reduced units, lengths in small-grain
diameters d, time in sqrt(m d²/ε), speeds in d / sqrt(m d²/ε). The title gives the time
window. Plotting is an edge of the package: the values drawn are computed here.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from analysis import ensemble as ens

LENGTH_UNIT = "d"
TIME_UNIT = "√(m d²/ε)"
SPEED_UNIT = "d/√(m d²/ε)"
RATE_UNIT = "1/√(m d²/ε)"

#: Axis labels of the coordinates results are drawn against.
LABELS = {
    "time": f"time t since the tilt [{TIME_UNIT}]",
    "layer": f"height z above the base [{LENGTH_UNIT}]",
    "distance": f"mean downstream distance x [{LENGTH_UNIT}]",
    "height": f"mean large-grain height [{LENGTH_UNIT}]",
}

#: Quantity and unit of the variables of a run file.
QUANTITIES = {
    "mean_vx": ("mean flow speed ⟨v_x⟩", SPEED_UNIT),
    "vx_layer": ("layer-averaged flow speed v_x", SPEED_UNIT),
    "omega_layer": ("layer-averaged angular velocity ω", RATE_UNIT),
    "mean_height_large": ("mean large-grain height", LENGTH_UNIT),
    "min_height_large": ("minimum large-grain height", LENGTH_UNIT),
    "mean_height_small": ("mean small-grain height", LENGTH_UNIT),
    "surface_height": ("surface height", LENGTH_UNIT),
    "mean_downstream_distance": ("mean downstream distance", LENGTH_UNIT),
    "area_fraction_layer": ("area fraction", None),
    "count_layer": ("grains per layer", None),
    "count_large_layer": ("large grains per layer", None),
    "kinetic_energy": ("kinetic energy", "ε"),
    "rotational_energy": ("rotational energy", "ε"),
}


def quantity_label(var: str, *, relative: bool = False, name: str | None = None) -> str:
    """``"mean flow speed ⟨v_x⟩ [d/√(m d²/ε)]"`` for a variable of the run files."""
    q, unit = QUANTITIES.get(var, (var, None))
    q = name or q
    if relative:
        q = f"rise of the {q} since the tilt"
    return f"{q} [{unit}]" if unit else q


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(6.4, 4.4), layout="constrained")
    return ax


def runs_text(n: int) -> str:
    return f"n = {n} run{'s' if n != 1 else ''}"


def group_label(label: str, n: int) -> str:
    """Legend text of a group: ``"β = 20°, rotation off (n = 4 runs)"``."""
    return f"{label} ({runs_text(n)})" if label else runs_text(n)


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, (float, np.floating, int, np.integer)) else str(v)


def time_window_text(res: xr.Dataset) -> str:
    """``"t ∈ [0, 200]"``: the records a result covers (from ``t_first``/``t_last``, or from
    its ``time`` coordinate where ``avg`` is finite)."""
    if "t_first" in res and "t_last" in res:
        lo, hi = np.nanmin(res["t_first"].to_numpy()), np.nanmax(res["t_last"].to_numpy())
    elif "time" in res.dims and "avg" in res:
        t = res["time"].where(res["avg"].notnull()).to_numpy()
        if not np.isfinite(t).any():
            return "no records"
        lo, hi = np.nanmin(t), np.nanmax(t)
    else:
        lo = res.attrs.get("t_min", np.nan)
        hi = res.attrs.get("t_max", np.nan)
        if lo is None or hi is None:
            return ""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "no records"
    return f"t ∈ [{lo:.4g}, {hi:.4g}]"


def _band_title(res: xr.Dataset) -> str:
    if res.attrs.get("error_method") == "time blocks":
        return f"band: ±1 s.e. over {res.attrs.get('n_error_samples', '?')} time blocks"
    return "band: ±1 s.e. over runs, where n ≥ 2"


def _legend(ax, title: str | None = None) -> None:
    if any(line.get_label() and not line.get_label().startswith("_") for line in ax.lines):
        ax.legend(fontsize="small", title=title, title_fontsize="small")


def _ylabel(res: xr.Dataset, default: str = "") -> str:
    var = res.attrs.get("variable")
    if var in QUANTITIES:
        return quantity_label(var, relative=bool(res.attrs.get("relative", 0)))
    return res["avg"].attrs.get("long_name", res.attrs.get("long_name", default)) \
        if "avg" in res else default


def plot_curve(res: xr.Dataset, ax=None, *, x: str | None = None, label: str | None = None,
               band: bool = True, ylabel: str | None = None, title: bool = True,
               **line_kw):
    """Draw ``avg`` against time (or `x`) with a +-1 standard-error band where ``n >= 2``.

    Parameters
    ----------
    res : xarray.Dataset
        With ``avg``, ``sem`` and ``n`` along ``time`` (or ``distance``, ``height``), e.g.
        from `analysis.segregation.height_vs_time`.
    ax : matplotlib.axes.Axes, optional
    x : str, optional
        Variable to put on the horizontal axis (``"distance"`` for the parametric curve of
        `height_vs_distance`); by default the result's own dimension.
    label : str, optional
        Legend label (each group adds its label and number of runs).
    band : bool
        Shade avg +- sem.
    ylabel : str, optional
        Default: the quantity and its unit.
    title : bool
        Put the time window in the title.
    **line_kw
        Passed to `Axes.plot`.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax)
    res = res.compute()
    for glabel, n, sub in ens.group_rows(res):
        dim = [d for d in sub["avg"].dims][0]
        xdata = sub[x] if x is not None else sub[dim]
        xv, yv = xdata.to_numpy(), sub["avg"].to_numpy()
        ev = sub["sem"].to_numpy()
        ok = np.isfinite(xv) & np.isfinite(yv)
        order = np.argsort(np.where(ok, xv, np.inf), kind="stable")[: int(ok.sum())]
        xv, yv, ev = xv[order], yv[order], ev[order]
        text = ", ".join(s for s in (label, group_label(glabel, n)) if s)
        (line,) = ax.plot(xv, yv, label=text, **line_kw)
        if band and np.isfinite(ev).any():
            ax.fill_between(xv, yv - ev, yv + ev, where=np.isfinite(ev),
                            color=line.get_color(), alpha=0.25, linewidth=0)
    xname = x if x is not None else res["avg"].dims[-1]
    ax.set_xlabel(LABELS.get(xname, xname))
    ax.set_ylabel(ylabel or _ylabel(res))
    if title:
        ax.set_title(time_window_text(res), fontsize="medium")
    _legend(ax, _band_title(res) if band else None)
    return ax


def plot_profile(res: xr.Dataset, ax=None, *, label: str | None = None, band: bool = True,
                 xlabel: str | None = None, title: bool = True, **line_kw):
    """Draw a profile: ``avg`` on the horizontal axis against height ``layer`` (Figs. 12, 13).

    Only occupied layers (``count > 0``) are drawn.

    Parameters
    ----------
    res : xarray.Dataset
        From `analysis.profiles.layer_profile` (``avg``, ``sem`` along ``layer``).
    ax, label, band, title, **line_kw
        As in `plot_curve`.
    xlabel : str, optional
        Default: the quantity and its unit.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax)
    res = res.compute()
    rows = ens.group_rows(res)
    windows_differ = len({time_window_text(sub) for _, _, sub in rows}) > 1
    for glabel, n, sub in rows:
        z = sub["layer"].to_numpy()
        v, e = sub["avg"].to_numpy(), sub["sem"].to_numpy()
        occupied = np.isfinite(v) & (sub["count"].to_numpy() > 0 if "count" in sub
                                     else True)
        z, v, e = z[occupied], v[occupied], e[occupied]
        text = ", ".join(s for s in (label, group_label(glabel, n)) if s)
        if windows_differ:
            text += f", {time_window_text(sub)}"
        (line,) = ax.plot(v, z, label=text, **line_kw)
        if band and np.isfinite(e).any():
            ax.fill_betweenx(z, v - e, v + e, where=np.isfinite(e), color=line.get_color(),
                             alpha=0.25, linewidth=0)
    ax.set_ylabel(LABELS["layer"])
    ax.set_xlabel(xlabel or _ylabel(res))
    if title:
        window = "" if windows_differ else time_window_text(rows[0][2])
        ax.set_title(f"{res.attrs.get('long_name', '')}, {window}".strip(", "),
                     fontsize="medium")
    _legend(ax, _band_title(res) if band else None)
    return ax


def plot_fit(fit: xr.Dataset, points: xr.Dataset | None = None, ax=None, *,
             max_runs: int = 20, title: bool = True):
    """Draw the fitted sqrt law (or power law) over the data it was fitted to (Fig. 4).

    Each group's fit window (the x range fitted) is shaded; runs without a significant rise
    are drawn dotted and not fitted.

    Parameters
    ----------
    fit : xarray.Dataset
        From `analysis.fits.sqrt_law` (``alpha_pooled``) or `analysis.fits.power_law`
        (``a_pooled``, ``b_pooled``).
    points : xarray.Dataset, optional
        From `analysis.fits.fit_data` with the same settings: each run's h(x) is drawn
        thin, the fitted points in full colour.
    ax : matplotlib.axes.Axes, optional
    max_runs : int
        Draw at most this many runs' points.
    title : bool
        Put the model and the time windows fitted in the title.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax)
    fit = fit.compute()
    no_rise_drawn = False
    if points is not None:
        points = points.compute()
        for i in range(min(points.sizes.get("run", 1), max_runs)):
            p = points.isel(run=i) if "run" in points.dims else points
            x, h, use = (p[k].to_numpy() for k in ("x", "h", "use"))
            rose = bool(p["rose"]) if "rose" in p else True
            if not rose:
                ax.plot(x, h, color="0.55", linewidth=0.8, linestyle=":", zorder=1,
                        label=None if no_rise_drawn else "no significant rise (not fitted)")
                no_rise_drawn = True
                continue
            ax.plot(x, h, color="0.75", linewidth=0.6, zorder=1)
            ax.plot(np.where(use, x, np.nan), np.where(use, h, np.nan), color="0.35",
                    linewidth=0.8, zorder=2)
    windows_t = []
    for glabel, n, sub in ens.group_rows(fit):
        runs_of = ens.runs_of_group(fit, glabel)
        x0 = nan_reduce(np.nanmin, fit["x_start"].to_numpy()[runs_of])
        x1 = nan_reduce(np.nanmax, fit["x_end"].to_numpy()[runs_of])
        t1 = nan_reduce(np.nanmax, fit["t_end"].to_numpy()[runs_of])
        name = group_label(glabel, n)
        if not np.isfinite(x1):
            continue
        windows_t.append(t1)
        xs = np.linspace(0.0, x1, 200)
        if "alpha_pooled" in sub:
            a, da = float(sub["alpha_pooled"]), float(sub["alpha_pooled_se"])
            text = f"α = {a:.3g} ± {da:.2g}"
            ys = a * np.sqrt(xs)
        else:
            a, b, db = (float(sub[k]) for k in ("a_pooled", "b_pooled", "b_pooled_se"))
            text = f"a x^b, b = {b:.3g} ± {db:.2g}"
            ys = a * xs ** b
        (line,) = ax.plot(xs, ys, linewidth=2, zorder=3, label=f"{name}: {text}")
        ax.axvspan(x0 if np.isfinite(x0) else 0.0, x1, color=line.get_color(), alpha=0.08,
                   zorder=0, linewidth=0)
    ax.set_xlabel(LABELS["distance"])
    ax.set_ylabel(f"{fit.attrs.get('h_definition', 'large-grain height')} [{LENGTH_UNIT}]",
                  fontsize="small")
    if title:
        model = fit.attrs.get("model", "")
        span = (f"fit windows (shaded) end by t = {max(windows_t):.4g}" if windows_t
                else "no run fitted")
        ax.set_title(f"{model}; {span}", fontsize="medium")
    _legend(ax)
    return ax


def nan_reduce(func, values) -> float:
    """`func` (np.nanmin, ...) of `values`, NaN when none is finite (without a warning)."""
    values = np.asarray(values, dtype=float)
    return float(func(values)) if np.isfinite(values).any() else np.nan


def plot_scalar(res: xr.Dataset, ax=None, *, x: str | None = None, label: str | None = None,
                ylabel: str | None = None, mean: str = "avg", sem: str = "sem", **kw):
    """Draw a per-group quantity with error bars against the parameter grouped on (Fig. 11).

    Parameters
    ----------
    res : xarray.Dataset
        With `mean` and `sem` along ``group`` (a grouped result).
    x : str, optional
        The coordinate along ``group`` to put on the horizontal axis; by default the one
        grouped on (``res.attrs["grouped_by"]``). Where it does not tell the groups apart
        (two scenes with the same value), the groups are drawn by label instead.
    mean, sem : str
        Names of the value and error variables (e.g. ``rate_mean``, ``rate_sem``).

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax)
    res = res.compute()
    x = x or res.attrs.get("grouped_by") or res[mean].dims[0]
    xv = np.atleast_1d(res[x].to_numpy())
    names = [str(v) for v in np.atleast_1d(res[ens.GROUP].to_numpy())] \
        if ens.GROUP in res.dims else [_fmt(v) for v in xv]
    if xv.dtype.kind not in "iuf" or len(set(xv.tolist())) < xv.size:
        xv = np.arange(xv.size)
        ax.set_xticks(xv, names, rotation=20 if len(names) > 3 else 0, fontsize="small")
        xlabel = "group"
    else:
        xlabel = _param_axis(x)
    ax.errorbar(xv, np.atleast_1d(res[mean].to_numpy()), yerr=np.atleast_1d(
        res[sem].to_numpy()), fmt="o-", capsize=3, label=label, **kw)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel or res[mean].attrs.get("long_name", mean))
    if label:
        ax.legend(fontsize="small")
    return ax


def _param_axis(name: str) -> str:
    path = ens.SHORT_PATHS.get(name, name)
    return {"protocol.beta_deg": "chute inclination β [degrees]",
            "grains.d_large": f"large-grain diameter D [{LENGTH_UNIT}]",
            "grains.d_small_min": f"smallest small-grain diameter [{LENGTH_UNIT}]",
            }.get(path, name)


def plot_mu_eff(prof: xr.Dataset, ax=None):
    """Effective friction tau / p against height, one curve per run (bulk layers), with
    tan(beta), which momentum balance demands in steady flow, dashed."""
    import matplotlib.pyplot as plt

    ax = _axes(ax)
    betas = prof["beta_deg"].to_numpy() if "beta_deg" in prof.coords else None
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(prof.sizes["run"], 1)))
    order = np.argsort(betas) if betas is not None else range(prof.sizes["run"])
    seen = set()
    for c, r in zip(colours, order):
        sub = prof.isel(run=r)
        mu = sub["mu_eff"].where(sub["bulk"])
        label = f"β = {_fmt(betas[r])}°" if betas is not None else None
        if label in seen:
            label = None
        seen.add(label)
        ax.plot(mu, sub["layer"], "o-", ms=3, color=c, label=label)
        ax.axvline(float(sub["tan_beta"]), color=c, ls="--", lw=0.8)
    ax.set_xlabel("μ_eff = τ / p")
    ax.set_ylabel("height [d]")
    ax.set_title("bulk layers; dashed: tan β", fontsize="medium")
    _legend(ax)
    return ax


def plot_mu_i(prof: xr.Dataset, fit: xr.Dataset, ax=None):
    """mu_eff against the inertial number I, every bulk layer of every run, and the
    fitted mu(I) curve where the fit applies (its verdict otherwise)."""
    ax = _axes(ax)
    ax.plot(fit["point_i"], fit["point_mu"], "o", ms=3, alpha=0.6,
            label=f"{int(fit['n_points'])} bulk layers, {runs_text(prof.sizes['run'])}")
    if np.isfinite(float(fit["mu_s"])):
        from analysis.rheology import mu_i_model

        i = np.geomspace(float(fit["i_min"]), float(fit["i_max"]), 100)
        ax.plot(i, mu_i_model(i, float(fit["mu_s"]), float(fit["mu_2"]), float(fit["i_0"])),
                "k-", label=f"μ(I): μ_s = {float(fit['mu_s']):.3g}, μ_2 = "
                            f"{float(fit['mu_2']):.3g}, I_0 = {float(fit['i_0']):.3g}")
    else:
        ax.set_title(str(fit["verdict"].item()), fontsize="small")
    ax.set_xscale("log")
    ax.set_xlabel("inertial number I")
    ax.set_ylabel("μ_eff = τ / p")
    _legend(ax)
    return ax
