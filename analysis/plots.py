"""Plots of analysis results: curves and profiles with standard-error bands, fits, scalars.

Each function takes a result of `analysis.profiles`, `analysis.segregation` or
`analysis.fits`, draws on `ax` (a new figure when None) and returns the Axes. A result
grouped with ``by=...`` (attribute ``grouped_by``) gives one curve per group. Plotting is an
edge of the package: the values drawn are computed here.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

LABELS = {
    "time": "time t (reduced units)",
    "layer": "height above the base (small-grain diameters)",
    "distance": "mean downstream distance x (small-grain diameters)",
    "height": "mean large-grain height (small-grain diameters)",
    "beta_deg": "chute inclination beta (degrees)",
    "d_large": "large-grain diameter D",
}


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(6, 4), layout="constrained")
    return ax


def _groups(res: xr.Dataset):
    """(label, subset) per group of a grouped result, or one unlabelled entry."""
    by = res.attrs.get("grouped_by")
    if by and by in res.dims:
        return [(f"{by} = {_fmt(v)}", res.sel({by: v})) for v in res[by].to_numpy()]
    return [(None, res)]


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, (float, np.floating, int, np.integer)) else str(v)


def plot_curve(res: xr.Dataset, ax=None, *, x: str | None = None, label: str | None = None,
               band: bool = True, ylabel: str | None = None, **line_kw):
    """Draw ``avg`` against time (or `x`) with a +-1 standard-error band.

    Parameters
    ----------
    res : xarray.Dataset
        With ``avg`` and ``sem`` along ``time`` (or ``distance``), e.g. from
        `analysis.segregation.height_vs_time`.
    ax : matplotlib.axes.Axes, optional
    x : str, optional
        Variable to put on the horizontal axis (``"distance"`` or ``"height"`` for the
        parametric curves); by default the result's only dimension besides the group.
    label : str, optional
        Legend label (groups get ``by = value`` appended).
    band : bool
        Shade avg +- sem.
    ylabel : str, optional
    **line_kw
        Passed to `Axes.plot`.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax)
    res = res.compute()
    for glabel, sub in _groups(res):
        xdata = sub[x] if x is not None else sub[sub["avg"].dims[0]]
        order = np.argsort(xdata.to_numpy(), kind="stable")
        xv, yv = xdata.to_numpy()[order], sub["avg"].to_numpy()[order]
        ev = sub["sem"].to_numpy()[order]
        text = ", ".join(s for s in (label, glabel) if s) or None
        (line,) = ax.plot(xv, yv, label=text, **line_kw)
        if band and np.isfinite(ev).any():
            ax.fill_between(xv, yv - ev, yv + ev, color=line.get_color(), alpha=0.25,
                            linewidth=0)
    xname = x if x is not None else res["avg"].dims[-1]
    ax.set_xlabel(LABELS.get(xname, xname))
    ax.set_ylabel(ylabel or res["avg"].attrs.get("long_name", res.attrs.get("long_name", "")))
    if any(line.get_label() and not line.get_label().startswith("_") for line in ax.lines):
        ax.legend(fontsize="small")
    return ax


def plot_profile(res: xr.Dataset, ax=None, *, label: str | None = None, band: bool = True,
                 xlabel: str | None = None, **line_kw):
    """Draw a profile: ``avg`` on the horizontal axis against height ``layer`` (Figs. 12, 13).

    Parameters
    ----------
    res : xarray.Dataset
        From `analysis.profiles.layer_profile` (``avg``, ``sem`` along ``layer``).
    ax, label, band, **line_kw
        As in `plot_curve`.
    xlabel : str, optional

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax)
    res = res.compute()
    for glabel, sub in _groups(res):
        z = sub["layer"].to_numpy()
        v, e = sub["avg"].to_numpy(), sub["sem"].to_numpy()
        text = ", ".join(s for s in (label, glabel) if s) or None
        (line,) = ax.plot(v, z, label=text, **line_kw)
        if band and np.isfinite(e).any():
            ax.fill_betweenx(z, v - e, v + e, color=line.get_color(), alpha=0.25, linewidth=0)
    ax.set_ylabel(LABELS["layer"])
    ax.set_xlabel(xlabel or res.attrs.get("long_name", res.attrs.get("variable", "")))
    if any(line.get_label() and not line.get_label().startswith("_") for line in ax.lines):
        ax.legend(fontsize="small")
    return ax


def plot_fit(fit: xr.Dataset, points: xr.Dataset | None = None, ax=None, *,
             max_runs: int = 20):
    """Draw the fitted sqrt law (or power law) over the data it was fitted to (Fig. 4).

    Parameters
    ----------
    fit : xarray.Dataset
        From `analysis.fits.sqrt_law` (``alpha_pooled``) or `analysis.fits.power_law`
        (``a_pooled``, ``b_pooled``).
    points : xarray.Dataset, optional
        From `analysis.fits.fit_data` with the same settings: each run's h(x) is drawn
        thin, the fitted range in full colour.
    ax : matplotlib.axes.Axes, optional
    max_runs : int
        Draw at most this many runs' points.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax)
    fit = fit.compute()
    xmax = 1.0
    if points is not None:
        points = points.compute()
        for i in range(min(points.sizes.get("run", 1), max_runs)):
            p = points.isel(run=i) if "run" in points.dims else points
            x, h, use = (p[k].to_numpy() for k in ("x", "h", "use"))
            ax.plot(x, h, color="0.7", linewidth=0.6, zorder=1)
            ax.plot(np.where(use, x, np.nan), np.where(use, h, np.nan), color="0.35",
                    linewidth=0.8, zorder=2)
            xmax = max(xmax, float(np.nanmax(np.where(np.isfinite(x), x, 0.0))))
    elif "x_end" in fit:
        xmax = max(xmax, float(np.nanmax(fit["x_end"].to_numpy())))
    xs = np.linspace(0.0, xmax, 200)
    by = fit.attrs.get("grouped_by")
    groups = ([(f"{by} = {_fmt(v)}", fit.sel({by: v})) for v in fit[by].to_numpy()]
              if by else [(None, fit)])
    for (glabel, sub), value in zip(groups, fit[by].to_numpy() if by else [None]):
        if "x_end" in fit and "run" in fit["x_end"].dims:
            ends = fit["x_end"]
            if by and f"{by}_of_run" in fit.coords:
                ends = ends.where(fit[f"{by}_of_run"] == value)
            if np.isfinite(ends.to_numpy()).any():
                xs = np.linspace(0.0, float(np.nanmax(ends.to_numpy())), 200)
        if "alpha_pooled" in sub:
            a, da = float(sub["alpha_pooled"]), float(sub["alpha_pooled_se"])
            text = f"alpha = {a:.3g} ± {da:.2g}"
            ys = a * np.sqrt(xs)
        else:
            a, b, db = (float(sub[k]) for k in ("a_pooled", "b_pooled", "b_pooled_se"))
            text = f"a x^b, b = {b:.3g} ± {db:.2g}"
            ys = a * xs ** b
        ax.plot(xs, ys, linewidth=2, zorder=3,
                label=", ".join(s for s in (glabel, text) if s))
    ax.set_xlabel(LABELS["distance"])
    ax.set_ylabel(fit.attrs.get("h_definition", "large-grain height"), fontsize="small")
    ax.legend(fontsize="small")
    return ax


def plot_scalar(res: xr.Dataset, ax=None, *, x: str | None = None, label: str | None = None,
                ylabel: str | None = None, mean: str = "avg", sem: str = "sem", **kw):
    """Draw a per-group quantity with error bars against the group coordinate (Fig. 11 rate).

    Parameters
    ----------
    res : xarray.Dataset
        With `mean` and `sem` along one dimension (the ``by`` coordinate).
    x : str, optional
        That dimension; by default ``res.attrs["grouped_by"]``.
    mean, sem : str
        Names of the value and error variables (e.g. ``rate_mean``, ``rate_sem``).

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = _axes(ax)
    res = res.compute()
    x = x or res.attrs.get("grouped_by") or res[mean].dims[0]
    xv = res[x].to_numpy()
    if xv.dtype.kind not in "iuf":
        xv = np.arange(xv.size)
        ax.set_xticks(xv, [str(v) for v in res[x].to_numpy()])
    ax.errorbar(xv, np.atleast_1d(res[mean].to_numpy()), yerr=np.atleast_1d(
        res[sem].to_numpy()), fmt="o-", capsize=3, label=label, **kw)
    ax.set_xlabel(LABELS.get(x, x))
    ax.set_ylabel(ylabel or res[mean].attrs.get("long_name", mean))
    if label:
        ax.legend(fontsize="small")
    return ax
