"""Snapshots of the grains, drawn to scale, and animations of a run (paper Figs. 5, 6).

Disks are drawn in data units (one small-grain diameter is one unit on both axes), large
grains highlighted, the fixed base disks at ``y = 0``; periodic x is wrapped into
``[0, chute_length)`` and a disk cut by the boundary is drawn on both sides. An arrow shows
the flow direction (+x) and a second one the direction of gravity, ``(sin beta, -cos beta)``.

Needs the per-grain series ``x`` and ``y`` (a scene opts in with ``output.grain_fields``).
Only the frames drawn are read from the file.
"""

from __future__ import annotations

import os
import pathlib
import warnings

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis.errors import AnalysisError
from datasets import schema

TIME, RUN = schema.TIME, schema.RUN
SMALL_COLOR, LARGE_COLOR, BASE_COLOR = "#c9d3df", "#d62728", "#404040"


def select_run(ds: xr.Dataset, run: int | str = 0) -> xr.Dataset:
    """One run of `ds`: by position (int) or by ``run_id`` (str); no-op without ``run``."""
    if RUN not in ds.dims:
        return ds
    if isinstance(run, str):
        ids = [str(v) for v in ds["run_id"].to_numpy()] if "run_id" in ds.coords else []
        if run not in ids:
            raise AnalysisError(f"no run with run_id {run!r} (have: {', '.join(ids[:5])}"
                                f"{', ...' if len(ids) > 5 else ''})")
        return ds.isel({RUN: ids.index(run)})
    if not -ds.sizes[RUN] <= run < ds.sizes[RUN]:
        raise AnalysisError(f"run index {run} out of range (there are {ds.sizes[RUN]} runs)")
    return ds.isel({RUN: run})


def chute_length(ds: xr.Dataset) -> float:
    """Period of the chute in x: the ``chute_length`` attribute, else n_base * spacing."""
    if "chute_length" in ds.attrs:
        return float(ds.attrs["chute_length"])
    pitch = ds.attrs.get("base_pitch", ds.attrs.get("base_spacing"))  # 1.0: base_spacing
    if pitch is not None and "base_x" in ds:
        return float(pitch) * ds["base_x"].count().item()
    raise AnalysisError("cannot tell the chute length: no chute_length attribute")


def _param(ds: xr.Dataset, coord: str, default=None):
    if coord in ds.coords:
        return ds[coord].item()
    attr = schema.RUN_COORDINATES.get(coord, coord)
    return ds.attrs.get(attr, default)


def frame(ds: xr.Dataset, time: float | None = None) -> dict:
    """The arrays needed to draw one record of one run (reads only that record).

    Parameters
    ----------
    ds : xarray.Dataset
        One run (see `select_run`) with ``x``, ``y``, ``diameter``, ``species``.
    time : float, optional
        Nearest record to this time; the last record when None.

    Returns
    -------
    dict
        ``time`` (float), ``x`` (wrapped into [0, L)), ``y``, ``d``, ``large`` (bool): (n,)
        arrays; ``base_x``, ``base_d``; ``L``; ``beta_deg``.
    """
    ens.require(ds, "x", "y", "diameter", "species",
                why="snapshots need the per-grain series x and y "
                    "(scene output.grain_fields = [\"x\", \"y\"])")
    rec = ds.isel({TIME: -1}) if time is None else ds.sel({TIME: time}, method="nearest")
    L = chute_length(ds)
    x, y = rec["x"].to_numpy(), rec["y"].to_numpy()
    d, species = ds["diameter"].to_numpy(), ds["species"].to_numpy()
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(d)  # NaN-padded grains of a shorter run
    base_x = ds["base_x"].to_numpy() if "base_x" in ds else np.array([])
    return {
        "time": float(rec[TIME]), "x": np.mod(x[ok], L), "y": y[ok], "d": d[ok],
        "large": species[ok] == schema.LARGE, "base_x": base_x[np.isfinite(base_x)],
        "base_d": float(ds.attrs.get("base_diameter", 2.0 / 3.0)), "L": L,
        "beta_deg": _param(ds, "beta_deg"),
    }


def _disks(ax, x, y, d, L, **kw):
    from matplotlib.collections import EllipseCollection

    # Periodic images: a disk within d/2 of an end is drawn again one period away.
    xs, ys, ds_ = [x], [y], [d]
    left, right = x < d / 2, x > L - d / 2
    xs += [x[left] + L, x[right] - L]
    ys += [y[left], y[right]]
    ds_ += [d[left], d[right]]
    x, y, d = np.concatenate(xs), np.concatenate(ys), np.concatenate(ds_)
    coll = EllipseCollection(d, d, np.zeros_like(d), units="xy", offsets=np.column_stack([x, y]),
                             offset_transform=ax.transData, **kw)
    ax.add_collection(coll)
    return coll


def snapshot(ds: xr.Dataset, time: float | None = None, *, run: int | str = 0, ax=None,
             small_color: str = SMALL_COLOR, large_color: str = LARGE_COLOR,
             show_base: bool = True, arrows: bool = True, title: bool = True):
    """Draw the grains of one run at one time, to scale.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many (pick one with `run`), with per-grain ``x`` and ``y``.
    time : float, optional
        Draw the record nearest this time [reduced time since the tilt]; the last if None.
    run : int or str
        Run position or ``run_id`` when `ds` has a ``run`` dimension.
    ax : matplotlib.axes.Axes, optional
    small_color, large_color : str
        Fill colours of the small and large grains.
    show_base : bool
        Draw the fixed base disks (centres on y = 0, diameter ``base_diameter``).
    arrows : bool
        Draw the flow-direction and gravity arrows.
    title : bool
        Put the time (and run id) in the title.

    Returns
    -------
    matplotlib.axes.Axes
    """
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(10, 4.5), layout="constrained")
    one = select_run(ds, run)
    f = frame(one, time)
    L = f["L"]
    _disks(ax, f["x"][~f["large"]], f["y"][~f["large"]], f["d"][~f["large"]], L,
           facecolors=small_color, edgecolors="0.45", linewidths=0.3)
    _disks(ax, f["x"][f["large"]], f["y"][f["large"]], f["d"][f["large"]], L,
           facecolors=large_color, edgecolors="black", linewidths=0.6, zorder=3)
    if show_base and f["base_x"].size:
        bd = np.full(f["base_x"].size, f["base_d"])
        _disks(ax, f["base_x"], np.zeros_like(f["base_x"]), bd, L, facecolors=BASE_COLOR,
               edgecolors="none")
    top = float(np.max(f["y"] + f["d"] / 2)) if f["y"].size else 10.0
    ax.set_xlim(0.0, L)
    ax.set_ylim(-f["base_d"], top + 6.0)
    ax.set_aspect("equal")
    ax.set_xlabel("x (small-grain diameters, wrapped into [0, L))")
    ax.set_ylabel("height y")
    if arrows:
        y0 = top + 3.0
        ax.annotate("", xy=(0.16 * L, y0), xytext=(0.04 * L, y0),
                    arrowprops={"arrowstyle": "-|>", "color": "black", "lw": 1.5})
        ax.text(0.17 * L, y0, "flow", va="center", fontsize="small")
        beta = f["beta_deg"]
        if beta is not None and np.isfinite(beta):
            b = np.deg2rad(float(beta))
            gx, gy = 3.0 * np.sin(b), -3.0 * np.cos(b)
            x0 = 0.9 * L
            ax.annotate("", xy=(x0 + gx, y0 + 1.5 + gy), xytext=(x0, y0 + 1.5),
                        arrowprops={"arrowstyle": "-|>", "color": "tab:blue", "lw": 1.2})
            ax.text(x0 - 0.5, y0 + 1.5, f"g (β = {float(beta):g}°)", ha="right",
                    va="center", fontsize="small", color="tab:blue")
    if title:
        rid = one.attrs.get("run_id") or (str(one["run_id"].item()) if "run_id" in one.coords
                                          else "")
        ax.set_title(f"{rid}  t = {f['time']:g}".strip(), fontsize="medium")
    return ax


def snapshots(ds: xr.Dataset, times, *, run: int | str = 0, axes=None, **kwargs):
    """One `snapshot` panel per time, stacked vertically (Figs. 5 and 6 side by side).

    Returns
    -------
    numpy.ndarray of matplotlib.axes.Axes
    """
    times = list(np.atleast_1d(times))
    if axes is None:
        import matplotlib.pyplot as plt

        _, axes = plt.subplots(len(times), 1, figsize=(10, 3.6 * len(times)),
                               layout="constrained", squeeze=False)
        axes = axes[:, 0]
    for ax, t in zip(axes, times):
        snapshot(ds, t, run=run, ax=ax, **kwargs)
    return np.asarray(axes)


def animate(ds: xr.Dataset, path: str | os.PathLike, *, run: int | str = 0, times=None,
            fps: int = 10, dpi: int = 80, **kwargs) -> pathlib.Path:
    """Write an animation of one run: MP4 (ffmpeg) or GIF (pillow), chosen by the suffix.

    Parameters
    ----------
    ds : xarray.Dataset
        One run or many (pick with `run`), with per-grain ``x``, ``y``.
    path : str or os.PathLike
        Output file, ``.mp4`` or ``.gif``. Without ffmpeg an ``.mp4`` request writes a
        ``.gif`` beside it instead, with a warning.
    run : int or str
        Run position or ``run_id``.
    times : sequence of float, optional
        Frame times (nearest records); every record by default.
    fps, dpi : int
        Frames per second and resolution.
    **kwargs
        Passed to `snapshot`.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    import matplotlib.pyplot as plt
    from matplotlib import animation

    path = pathlib.Path(path)
    one = select_run(ds, run)
    frames = list(one[TIME].to_numpy() if times is None else np.atleast_1d(times))
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise AnalysisError(f"{path}: animations are written as .mp4 or .gif")
    if path.suffix.lower() == ".mp4" and not animation.writers.is_available("ffmpeg"):
        warnings.warn("ffmpeg is not available: writing a GIF instead of MP4", stacklevel=2)
        path = path.with_suffix(".gif")
    writer = (animation.FFMpegWriter(fps=fps) if path.suffix.lower() == ".mp4"
              else animation.PillowWriter(fps=fps))
    fig, ax = plt.subplots(figsize=(10, 4.5), layout="constrained")

    def draw(t):
        ax.clear()
        snapshot(one, t, ax=ax, **kwargs)

    path.parent.mkdir(parents=True, exist_ok=True)
    anim = animation.FuncAnimation(fig, draw, frames=frames, repeat=False)
    try:
        anim.save(path, writer=writer, dpi=dpi)
    finally:
        plt.close(fig)
    return path
