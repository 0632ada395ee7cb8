"""``chute-analyze``: figures and tables from one run file or hundreds.

Every subcommand opens the runs lazily (`datasets.open_runs`), computes once, prints a short
table, writes a figure (``--out``, PNG by default) and the plotted numbers beside it (same
name, ``.nc`` by default or ``.csv``)::

    chute-analyze profiles runs/b*.nc --t-min 100 --by beta_deg --out figs/fig12.png
    chute-analyze segregation runs/b*.nc --by beta_deg --vs distance
    chute-analyze flow runs/rot*.nc runs/norot*.nc --by rotation --vs height
    chute-analyze fit runs/b*.nc --by beta_deg --data-format csv
    chute-analyze snapshot runs/b17.nc --times 10 400 --animate figs/b17.gif
    chute-analyze summary runs/single_D*.nc --by d_large

Errors (no matching files, a bad file, runs that cannot be combined, a missing variable)
are one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import warnings
from collections.abc import Sequence

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import fits, plots, profiles, render, segregation
from analysis.errors import AnalysisError
from datasets.errors import RunFileError
from datasets.reader import open_runs

PROG = "chute-analyze"
FIG_FORMATS = ("png", "pdf", "svg")
DATA_FORMATS = ("netcdf", "csv")
MAX_ROWS = 12


class CLIError(Exception):
    """A user error reported as one line, exit status 2."""


# --- argument parsing -----------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Analyse chute-flow run files: "
                                "profiles, segregation curves, flow speed, sqrt-law fits, "
                                "snapshots, summaries.")
    sub = p.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")

    def common(name: str, help_: str, *, files_help: str = "run files or glob patterns"):
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.add_argument("files", nargs="+", metavar="FILE", help=files_help)
        sp.add_argument("--out", type=pathlib.Path, default=None,
                        help=f"figure path (default ./{name}.<format>); the numbers go "
                             "beside it with .nc or .csv")
        sp.add_argument("--format", choices=FIG_FORMATS, default=None,
                        help="figure format (default: from --out, else png)")
        sp.add_argument("--data-format", choices=DATA_FORMATS, default="netcdf",
                        help="format of the plotted numbers (default netcdf)")
        sp.add_argument("--t-min", type=float, default=None, help="start of the time window")
        sp.add_argument("--t-max", type=float, default=None, help="end of the time window")
        sp.add_argument("--by", default=None, metavar="PARAM",
                        help="group runs by a run parameter (beta_deg, d_large, rotation, "
                             "...): one curve per value with its ensemble band")
        sp.add_argument("--skip-bad", action="store_true",
                        help="leave out files that cannot be read instead of stopping")
        return sp

    sp = common("profiles", "layer-averaged flow speed and spin against height (Figs. 12, 13)")
    sp.add_argument("--quantity", choices=("vx", "omega", "both"), default="both",
                    help="which profile (default both; omega only for rotating runs)")
    sp.add_argument("--blocks", type=int, default=10,
                    help="time blocks for the error bars of a single run (default 10)")

    sp = common("segregation", "large-grain height against time or distance (Figs. 1, 2, 4)")
    sp.add_argument("--vs", choices=("time", "distance"), default="time")
    sp.add_argument("--stat", choices=("mean", "min", "both"), default="mean",
                    help="mean and/or minimum large-grain height (default mean)")
    sp.add_argument("--relative", action="store_true",
                    help="plot the rise above the height at the tilt")

    sp = common("flow", "mean flow speed against time, or against large-grain height (Figs. 3, "
                        "8, 9)")
    sp.add_argument("--vs", choices=("time", "height"), default="time")

    sp = common("fit", "fit h = alpha sqrt(x) and h = a x^b to the large-grain rise (Fig. 4)")
    sp.add_argument("--stat", choices=("mean", "min"), default="mean")
    sp.add_argument("--absolute", action="store_true",
                    help="fit the absolute height instead of the rise since the tilt")
    sp.add_argument("--fraction", type=float, default=0.9,
                    help="fit range ends where this fraction of the climb is done (0.9)")
    sp.add_argument("--reference", choices=segregation.REFERENCES, default="plateau",
                    help="the climb's end: its final plateau (default) or the surface")
    sp.add_argument("--x-min", type=float, default=0.0, help="smallest distance fitted")
    sp.add_argument("--method", choices=fits.POWER_METHODS, default="curve_fit",
                    help="free-exponent fit method (default curve_fit)")
    sp.add_argument("--n-boot", type=int, default=1000, help="bootstrap resamples (1000)")
    sp.add_argument("--seed", type=int, default=0, help="bootstrap seed (0)")

    sp = common("snapshot", "grains drawn to scale at chosen times (Figs. 5, 6)",
                files_help="run file(s); --run picks one")
    sp.add_argument("--times", type=float, nargs="+", default=None,
                    help="times to draw (nearest records; default first and last)")
    sp.add_argument("--run", default="0",
                    help="run position (0, 1, ...) or run_id when several files are given")
    sp.add_argument("--animate", type=pathlib.Path, default=None, metavar="MOVIE",
                    help="also write an animation (.mp4 with ffmpeg, else .gif)")
    sp.add_argument("--fps", type=int, default=10, help="animation frames per second (10)")
    sp.add_argument("--frames", type=int, default=None,
                    help="animate this many evenly spaced records (default all)")

    sp = common("summary", "one line per run plus segregation time and climb rate by group "
                           "(Fig. 11)")
    sp.add_argument("--fraction", type=float, default=0.9,
                    help="segregation: mean large height reaches this fraction of the "
                         "surface (0.9)")
    return p


# --- entry point ------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``chute-analyze``; returns the exit status (0 ok, 2 user error)."""
    args = _parser().parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")  # files only, no window
    try:
        ds = _open(args)
        try:
            return COMMANDS[args.command](ds, args)
        finally:
            ds.close()
    except CLIError as err:
        return _fail(str(err))
    except FileNotFoundError as err:
        return _fail(str(err))
    except RunFileError as err:
        reason = "; ".join(line.strip(" -") for line in err.reason.splitlines())
        hint = "" if args.skip_bad else " (--skip-bad leaves bad files out)"
        return _fail(f"{err.path}: {reason}{hint}")
    except AnalysisError as err:
        return _fail(str(err))
    except ValueError as err:  # open_runs: runs that cannot be combined
        return _fail(str(err).splitlines()[0])


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def _open(args) -> xr.Dataset:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = open_runs(args.files, skip_bad=args.skip_bad)
    for w in caught:
        print(f"{PROG}: warning: {w.message}", file=sys.stderr)
    print(f"{ens.n_runs(ds)} run(s), {ds.sizes.get('time', 0)} records")
    return ds


# --- outputs ----------------------------------------------------------------------------------


def _paths(args) -> tuple[pathlib.Path, pathlib.Path]:
    out = args.out or pathlib.Path(f"{args.command}.{args.format or 'png'}")
    fmt = args.format or (out.suffix[1:].lower() if out.suffix[1:].lower() in FIG_FORMATS
                          else "png")
    fig_path = out.with_suffix(f".{fmt}")
    data_path = out.with_suffix(".csv" if args.data_format == "csv" else ".nc")
    fig_path.parent.mkdir(parents=True, exist_ok=True)
    return fig_path, data_path


def _clean_attrs(attrs: dict) -> dict:
    out = {}
    for k, v in attrs.items():
        if v is None:
            continue
        if isinstance(v, (bool, np.bool_)):
            v = int(v)
        elif not isinstance(v, (str, int, float, np.number, np.ndarray, list, tuple)):
            v = str(v)
        out[k] = v
    return out


def _for_file(res: xr.Dataset) -> xr.Dataset:
    res = res.copy()
    res.attrs = _clean_attrs(res.attrs)
    for name in res.variables:
        res[name].attrs = _clean_attrs(res[name].attrs)
        if res[name].dtype == object:
            res[name] = res[name].astype(str)
    return res


def write_data(res: xr.Dataset, path: pathlib.Path, data_format: str) -> list[pathlib.Path]:
    """Write computed numbers as NetCDF (one file) or CSV (one file per set of dimensions:
    ``NAME.csv`` for the main table, ``NAME_<dims>.csv`` for the others)."""
    res = _for_file(res)
    if data_format == "netcdf":
        res.to_netcdf(path)
        return [path]
    groups: dict[tuple, list[str]] = {}
    for name, var in res.data_vars.items():
        groups.setdefault(var.dims, []).append(name)
    written = []
    for i, (dims, names) in enumerate(sorted(groups.items(), key=lambda kv: -len(kv[1]))):
        target = path if i == 0 else path.with_name(
            f"{path.stem}_{'_'.join(dims) or 'scalars'}{path.suffix}")
        sub = res[names]
        sub = sub.drop_vars([c for c in sub.coords if set(sub[c].dims) - set(dims)])
        df = sub.to_dataframe() if dims else sub.to_pandas().to_frame().T
        df.to_csv(target)
        written.append(target)
    return written


def _finish(fig, res: xr.Dataset, args, table: str) -> int:
    import matplotlib.pyplot as plt

    fig_path, data_path = _paths(args)
    fig.savefig(fig_path, dpi=150)
    plt.close(fig)
    written = write_data(res, data_path, args.data_format)
    print(table)
    print(f"figure: {fig_path}")
    print("data:   " + ", ".join(str(p) for p in written))
    return 0


def _figure(nrows: int = 1, ncols: int = 1, **kw):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(nrows, ncols, layout="constrained", squeeze=False,
                             figsize=kw.pop("figsize", (6.4 * ncols, 4.4 * nrows)), **kw)
    return fig, axes.ravel()


def _fmt(v, digits: int = 4) -> str:
    if isinstance(v, (float, np.floating)):
        return "nan" if not np.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def table(rows: list[list], headers: list[str], max_rows: int = MAX_ROWS) -> str:
    """Fixed-width text table; long tables are thinned to about `max_rows` evenly spread
    rows (the last one always shown)."""
    if len(rows) > max_rows:
        keep = sorted(set(np.linspace(0, len(rows) - 1, max_rows).round().astype(int)))
        rows = [rows[i] for i in keep]
    cells = [[_fmt(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h)
              for i, h in enumerate(headers)]
    line = lambda r: "  ".join(c.rjust(w) for c, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(headers), line(["-" * w for w in widths]), *map(line, cells)])


def _group_rows(res: xr.Dataset, dim: str, cols: list[str]) -> str:
    """Table of `cols` along `dim`, one block per group of a grouped result."""
    out = []
    for label, sub in plots._groups(res):
        rows = [[float(sub[dim][i])] + [sub[c].to_numpy()[i] for c in cols]
                for i in range(sub.sizes[dim])]
        if label:
            out.append(f"[{label}]")
        out.append(table(rows, [dim] + cols))
    return "\n".join(out)


def _merge_named(parts: dict[str, xr.Dataset]) -> xr.Dataset:
    """Several results in one dataset, variables prefixed by the part name."""
    merged = xr.merge([p.rename({v: f"{name}_{v}" for v in p.data_vars})
                       for name, p in parts.items()], combine_attrs="drop",
                      compat="override", join="outer")
    first = next(iter(parts.values()))
    merged.attrs = {**first.attrs, "parts": json.dumps({k: dict(_clean_attrs(p.attrs))
                                                        for k, p in parts.items()},
                                                       default=str)}
    return merged


# --- subcommands ------------------------------------------------------------------------------


def cmd_profiles(ds: xr.Dataset, args) -> int:
    kw = dict(t_min=args.t_min, t_max=args.t_max, n_blocks=args.blocks, by=args.by)
    want = ["vx", "omega"] if args.quantity == "both" else [args.quantity]
    if args.quantity == "both" and "omega_layer" not in ds:
        want = ["vx"]
    funcs = {"vx": profiles.velocity_profile, "omega": profiles.spin_profile}
    parts = {q: funcs[q](ds, **kw) for q in want}
    parts = dict(zip(parts, _compute(*parts.values())))
    fig, axes = _figure(1, len(parts))
    tables = []
    for ax, (q, res) in zip(axes, parts.items()):
        plots.plot_profile(res, ax=ax)
        tables.append(f"{res.attrs['long_name']} ({res.attrs['error_method']} errors, "
                      f"t in [{res.attrs['t_first']:g}, {res.attrs['t_last']:g}])")
        tables.append(_group_rows(res, "layer", ["avg", "sem", "n"]))
    return _finish(fig, _merge_named(parts), args, "\n".join(tables))


def cmd_segregation(ds: xr.Dataset, args) -> int:
    stats = ["mean", "min"] if args.stat == "both" else [args.stat]
    kw = dict(t_min=args.t_min, t_max=args.t_max, by=args.by, relative=args.relative)
    if args.vs == "time":
        parts = {s: segregation.height_vs_time(ds, s, **kw) for s in stats}
    else:
        parts = {s: segregation.height_vs_distance(ds, s, **kw) for s in stats}
    parts = dict(zip(parts, _compute(*parts.values())))
    fig, (ax,) = _figure()
    tables = []
    for s, res in parts.items():
        x = None if args.vs == "time" else "distance"
        plots.plot_curve(res, ax=ax, x=x, label=f"{s} height",
                         ylabel="large-grain height" + (" rise" if args.relative else ""))
        cols = ["avg", "sem", "n"] + (["distance"] if x else [])
        tables.append(f"{s} large-grain height against {args.vs}")
        tables.append(_group_rows(res, "time", cols))
    return _finish(fig, _merge_named(parts), args, "\n".join(tables))


def cmd_flow(ds: xr.Dataset, args) -> int:
    kw = dict(t_min=args.t_min, t_max=args.t_max, by=args.by)
    if args.vs == "time":
        (res,) = _compute(segregation.flow_speed(ds, **kw))
        x, cols = None, ["avg", "sem", "n"]
    else:
        (res,) = _compute(segregation.speed_vs_height(ds, **kw))
        x, cols = "height", ["height", "avg", "sem", "n"]
    fig, (ax,) = _figure()
    plots.plot_curve(res, ax=ax, x=x, ylabel="mean flow speed")
    text = f"mean flow speed against {args.vs}\n" + _group_rows(res, "time", cols)
    return _finish(fig, res, args, text)


def cmd_fit(ds: xr.Dataset, args) -> int:
    if args.t_min is not None:
        raise CLIError("fit: the range starts at the tilt; use --x-min to drop early points")
    if args.t_max is not None:
        ds = ds.sel(time=slice(None, args.t_max))
    kw = dict(stat=args.stat, relative=not args.absolute, fraction=args.fraction,
              reference=args.reference, x_min=args.x_min)
    sq = fits.sqrt_law(ds, n_boot=args.n_boot, seed=args.seed, by=args.by, **kw)
    pw = fits.power_law(ds, method=args.method, n_boot=min(args.n_boot, 200), seed=args.seed,
                        by=args.by, **kw)
    sq, pw, pts = _compute(sq, pw, fits.fit_data(ds, **kw))
    fig, axes = _figure(1, 2, figsize=(12.8, 4.6))
    plots.plot_fit(sq, pts, ax=axes[0])
    axes[0].set_title(sq.attrs["model"])
    plots.plot_fit(pw, pts, ax=axes[1])
    axes[1].set_title(pw.attrs["model"])
    by = args.by
    labels = sq[by].to_numpy() if by else ["all"]
    rows = []
    for i, label in enumerate(labels):
        pick = (lambda r, v: r[v].to_numpy()[i]) if by else (lambda r, v: r[v].item())
        rows.append([label, pick(sq, "n_runs"), pick(sq, "alpha_pooled"),
                     pick(sq, "alpha_pooled_se"), pick(sq, "alpha_mean"),
                     pick(sq, "alpha_sem"), pick(pw, "b_pooled"), pick(pw, "b_pooled_se")])
    text = table(rows, [by or "group", "runs", "alpha", "alpha_se(boot)", "alpha_mean",
                        "alpha_sem", "b", "b_se"])
    text += (f"\nh: {sq.attrs['h_definition']}; fit range: {sq.attrs['fit_range']}"
             f"\nper-run x_end: {_fmt(float(np.nanmin(sq['x_end'])))} .. "
             f"{_fmt(float(np.nanmax(sq['x_end'])))}; completed "
             f"{int(sq['completed'].sum())}/{sq.sizes['run']} runs")
    res = xr.merge([sq, pw.rename({v: f"power_{v}" for v in pw.data_vars
                                   if v not in ("t_end", "x_end", "completed")})],
                   combine_attrs="drop", compat="override", join="outer")
    res.attrs = {**sq.attrs, "power_law_method": pw.attrs["method"],
                 "power_law_n_boot": pw.attrs["n_boot"]}
    return _finish(fig, res, args, text)


def cmd_snapshot(ds: xr.Dataset, args) -> int:
    run: int | str = int(args.run) if args.run.lstrip("-").isdigit() else args.run
    one = render.select_run(ds, run)
    t = one["time"].to_numpy()
    times = args.times if args.times else sorted({float(t[0]), float(t[-1])})
    times = [tt for tt in times if args.t_min is None or tt >= args.t_min]
    times = [tt for tt in times if args.t_max is None or tt <= args.t_max]
    if not times:
        raise CLIError("snapshot: no time left inside --t-min/--t-max")
    axes = render.snapshots(one, times)
    fig = axes[0].figure
    frames = [render.frame(one, tt) for tt in times]
    rows = [[f["time"], f["x"].size, int(f["large"].sum()),
             float(np.mean(f["y"][f["large"]])) if f["large"].any() else np.nan,
             float(np.max(f["y"] + f["d"] / 2))] for f in frames]
    res = xr.Dataset(
        {"n_grains": ("time", [r[1] for r in rows]),
         "n_large": ("time", [r[2] for r in rows]),
         "mean_height_large": ("time", [r[3] for r in rows]),
         "top": ("time", [r[4] for r in rows]),
         "x": (("time", "grain"), np.stack([f["x"] for f in frames])),
         "y": (("time", "grain"), np.stack([f["y"] for f in frames])),
         "diameter": ("grain", frames[0]["d"]),
         "large": ("grain", frames[0]["large"].astype(np.int8))},
        coords={"time": [f["time"] for f in frames]},
        attrs={"long_name": "grains drawn in the snapshot (x wrapped into [0, L))",
               "chute_length": frames[0]["L"], "units": "1"})
    text = table(rows, ["time", "grains", "large", "mean_h_large", "top"])
    if args.animate:
        frames = None
        if args.frames:
            pick = np.linspace(0, t.size - 1, min(args.frames, t.size)).round().astype(int)
            frames = t[np.unique(pick)]
        movie = render.animate(one, args.animate, times=frames, fps=args.fps)
        text += f"\nanimation: {movie}"
    return _finish(fig, res, args, text)


def cmd_summary(ds: xr.Dataset, args) -> int:
    runs = ens.as_runs(ds)
    win = ens.time_window(runs, args.t_min, args.t_max)
    n_tail = max(1, win.sizes["time"] // 10)
    tail = win.isel(time=slice(-n_tail, None))
    per_run = xr.Dataset({
        "n_records": win["mean_vx"].count("time"),
        "t_last": win["time"].where(win["mean_vx"].notnull()).max("time"),
        "final_speed": tail["mean_vx"].mean("time"),
        "final_height_large": tail["mean_height_large"].mean("time"),
        "surface_height": tail["surface_height"].mean("time"),
    })
    seg = segregation.segregation_time(runs, fraction=args.fraction, by=args.by)
    rate = fits.rise_rate(runs, t_min=args.t_min, t_max=args.t_max,
                          stop_fraction=args.fraction, by=args.by)
    per_run, seg, rate = _compute(per_run, seg, rate)
    cols = ["run_id", "beta_deg", "d_large", "rotation", "seed", "run_status"]
    rows = []
    for i in range(runs.sizes["run"]):
        meta = [runs[c].to_numpy()[i] if c in runs.coords else "" for c in cols]
        rows.append(meta + [int(per_run["n_records"][i]), float(per_run["t_last"][i]),
                            float(per_run["final_speed"][i]),
                            float(per_run["final_height_large"][i]),
                            float(per_run["surface_height"][i]), float(seg["t_seg"][i]),
                            float(rate["rate"][i])])
    headers = cols + ["records", "t_last", "speed_end", "h_large_end", "surface", "t_seg",
                      "rise_rate"]
    text = table(rows, headers, max_rows=40)
    fig, axes = _figure(1, 2, figsize=(12, 4.4))
    if args.by:
        plots.plot_scalar(seg, ax=axes[0], ylabel=f"segregation time (h = {args.fraction:g} "
                                                 "surface)")
        plots.plot_scalar(rate, ax=axes[1], mean="rate_mean", sem="rate_sem",
                          ylabel="climb rate of the large grains")
        grows = [[v, int(seg["n"][i]), int(seg["n_runs"][i]), float(seg["avg"][i]),
                  float(seg["sem"][i]), float(rate["rate_mean"][i]), float(rate["rate_sem"][i])]
                 for i, v in enumerate(seg[args.by].to_numpy())]
        text += "\n" + table(grows, [args.by, "segregated", "runs", "t_seg", "t_seg_sem",
                                     "rate", "rate_sem"])
    else:
        idx = np.arange(runs.sizes["run"])
        axes[0].plot(idx, seg["t_seg"].to_numpy(), "o")
        axes[0].set_ylabel(f"segregation time (h = {args.fraction:g} surface)")
        axes[1].errorbar(idx, rate["rate"].to_numpy(), yerr=rate["rate_se"].to_numpy(),
                         fmt="o", capsize=3)
        axes[1].set_ylabel("climb rate of the large grains")
        for ax in axes:
            ax.set_xlabel("run")
    seg_r = seg.rename({v: f"t_seg_{v}" for v in ("avg", "sem", "n") if v in seg})
    res = xr.merge([per_run, seg_r, rate], combine_attrs="drop", compat="override",
                   join="outer")
    res.attrs = {"segregation_rule": seg.attrs.get("rule", ""),
                 "rise_rate_fit_range": rate.attrs.get("fit_range", ""),
                 **({"grouped_by": args.by} if args.by else {})}
    return _finish(fig, res, args, text)


def _compute(*objs):
    """Compute lazy results, one `.compute()` each.

    Not ``dask.compute(*objs)``: with dask's graph optimisation it loses dependencies of a
    Dataset whose variables feed each other ("Missing dependency", pydata/xarray#11329).
    """
    return tuple(o.compute() for o in objs)


COMMANDS = {
    "profiles": cmd_profiles,
    "segregation": cmd_segregation,
    "flow": cmd_flow,
    "fit": cmd_fit,
    "snapshot": cmd_snapshot,
    "summary": cmd_summary,
}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
