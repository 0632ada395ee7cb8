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
    chute-analyze figure 4 runs/beta/*.nc --out figs/fig04.png

Errors (no matching files, a bad file, runs that cannot be combined, a missing variable)
are one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import warnings
from collections.abc import Sequence

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import fits, plots, profiles, render, rheology, segregation, windows
from analysis.errors import AnalysisError
from datasets.errors import RunFileError
from datasets.reader import open_runs
from datasets.schema import RUN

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
                        help="group runs by a scene parameter: section.key (contact.mu), a "
                             "bare key naming one (mu, rotation, d_large), or beta, D, dt, "
                             "g, steps, threads; runs of different scenes always form "
                             "separate groups, labelled by what differs")
        sp.add_argument("--skip-bad", action="store_true",
                        help="leave out files that cannot be read instead of stopping")
        return sp

    sp = common("profiles", "layer-averaged flow speed and spin against height (Figs. 12, 13); "
                            "without --t-min, after the spin-up")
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

    sp.add_argument("--all-times", action="store_true",
                    help="continue each curve after its shortest run ends, over the runs "
                         "that remain (n in the table); default: stop there")

    sp = common("flow", "mean flow speed against time, or against large-grain height (Figs. 3, "
                        "8, 9)")
    sp.add_argument("--vs", choices=("time", "height"), default="time",
                    help="time, or the mean large-grain height (binned, spin-up left out)")
    sp.add_argument("--all-times", action="store_true",
                    help="continue each curve after its shortest run ends, over the runs "
                         "that remain (n in the table); default: stop there")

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

    sp = sub.add_parser("figure", help="draw one of the paper's figures (1-13) as "
                                       "analysis.figures draws it",
                        description="Draw paper figure N from run files, as the "
                                    "reproduction script draws it (analysis.figures.figNN), "
                                    "and write the numbers drawn beside it.")
    sp.add_argument("number", type=int, choices=range(1, 14), metavar="N",
                    help="figure number, 1-13")
    sp.add_argument("files", nargs="+", metavar="FILE", help="run files or glob patterns")
    sp.add_argument("--out", type=pathlib.Path, default=None,
                    help="figure path (default ./figNN.<format>); the numbers go beside it")
    sp.add_argument("--format", choices=FIG_FORMATS, default=None)
    sp.add_argument("--data-format", choices=DATA_FORMATS, default="netcdf")
    sp.add_argument("--by", default=None, metavar="PARAM",
                    help="group on this parameter instead of the figure's own (beta for "
                         "Figs. 1, 3, 4, 12, 13; rotation for 7-9; d_small_min for 10; D for "
                         "11)")
    sp.add_argument("--run", default="0", help="Figs. 5, 6: run position or run_id")
    sp.add_argument("--time", type=float, default=None,
                    help="Figs. 5, 6: time of the snapshot (default: early / last record)")
    sp.add_argument("--skip-bad", action="store_true",
                    help="leave out files that cannot be read instead of stopping")

    sp = common("rheology", "stress profiles, the momentum balance and the mu(I) curve of runs "
                            "written with output.stress = true; without --t-min, after the "
                            "spin-up")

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
    except BrokenPipeError:  # stdout closed early (`| head`): the files are written
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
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
    ds = _without_settle_only(ds)
    print(f"{ens.n_runs(ds)} run(s), {ds.sizes.get('time', 0)} records")
    if args.by is None and args.command not in ("snapshot", "summary", "figure"):
        found = ens.groups(ens.as_runs(ds))
        if len(found) > 1:
            print(f"note: the runs belong to {len(found)} scenes, averaged separately: "
                  + "; ".join(g.label for g in found) + " (--by PARAM groups them by a "
                  "parameter)")
    return ds


def _without_settle_only(ds: xr.Dataset) -> xr.Dataset:
    """Leave out runs with no measured step (``protocol.steps = 0``: the settled piles a
    sweep starts its slopes from), saying so; all of them left out is an error."""
    if "run" not in ds.dims or "protocol.steps" not in ds.coords:
        return ds
    settle_only = np.asarray(ds["protocol.steps"].to_numpy() == 0)
    if not settle_only.any():
        return ds
    if settle_only.all():
        raise CLIError("every run given has no measured steps (protocol.steps = 0: settled "
                       "piles only)")
    print(f"note: left out {int(settle_only.sum())} run(s) without measured steps "
          f"(protocol.steps = 0, e.g. a sweep's settled piles): "
          + ", ".join(str(p) for p in ds["path"].to_numpy()[settle_only][:3])
          + (", ..." if settle_only.sum() > 3 else ""))
    return ds.isel(run=np.flatnonzero(~settle_only))


# --- outputs ----------------------------------------------------------------------------------


def _paths(args) -> tuple[pathlib.Path, pathlib.Path]:
    name = f"fig{args.number:02d}" if args.command == "figure" else args.command
    out = args.out or pathlib.Path(f"{name}.{args.format or 'png'}")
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
    # Indexes on coordinates that are not dimensions (the parameter grouped on) do not
    # survive a file; the coordinates themselves do.
    res = res.drop_indexes([n for n in res.xindexes if n not in res.dims])
    res.attrs = _clean_attrs(res.attrs)
    text = {n: res[n].astype(str) for n in res.variables if res[n].dtype == object}
    res = res.assign_coords({n: v for n, v in text.items() if n in res.coords})
    res = res.assign({n: v for n, v in text.items() if n not in res.coords})
    for name in res.variables:
        res[name].attrs = _clean_attrs(res[name].attrs)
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


def _group_rows(res: xr.Dataset, dim: str, cols: list[str], *, keep=None) -> str:
    """Table of `cols` along `dim`, one block per group of a grouped result. Rows whose
    ``avg`` is NaN (no data, or fewer runs than the group has) are left out, and so are
    rows `keep` rejects."""
    out = []
    for label, n, sub in ens.group_rows(res):
        rows = []
        for i in range(sub.sizes[dim]):
            if "avg" in sub and not np.isfinite(sub["avg"].to_numpy()[i]):
                continue
            if keep is not None and not keep(sub, i):
                continue
            rows.append([float(sub[dim][i])] + [sub[c].to_numpy()[i] for c in cols])
        window = f", {plots.time_window_text(sub)}" if "t_first" in sub else ""
        out.append(f"[{plots.group_label(label, n)}{window}]")
        out.append(table(rows, [dim] + cols) if rows else "(no data)")
        if dim == "time" and rows and "n" in sub and n > 1:
            out.append(_membership_note(sub, n, rows[-1][0]))
    return "\n".join(s for s in out if s)


def _membership_note(sub: xr.Dataset, n: int, t_last: float) -> str:
    """Where a group's curve stops, and why (the shortest run ends there)."""
    counts = sub["n"].to_numpy()
    t = sub["time"].to_numpy()
    later = (t > t_last) & (counts > 0)
    if not later.any():
        return ""
    return (f"(ends at t = {t_last:g}, where the shortest of its {n} runs ends; "
            f"--all-times continues with the runs that remain, n in the table)")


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
    # Without --t-min the window starts after the spin-up (the flow speed has saturated).
    kw = dict(t_min=args.t_min, t_max=args.t_max, n_blocks=args.blocks, by=args.by,
              skip_spinup=args.t_min is None)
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
        spin = "; spin-up left out" if res.attrs.get("skip_spinup") else ""
        tables.append(f"{res.attrs['long_name']} [{plots.QUANTITIES[res.attrs['variable']][1]}]"
                      f" ({res.attrs['error_method']} errors; occupied layers only{spin})")
        tables.append(_group_rows(res, "layer", ["avg", "sem", "n", "count"],
                                  keep=lambda sub, i: sub["count"].to_numpy()[i] > 0))
    return _finish(fig, _merge_named(parts), args, "\n".join(tables))


def cmd_segregation(ds: xr.Dataset, args) -> int:
    stats = ["mean", "min"] if args.stat == "both" else [args.stat]
    kw = dict(t_min=args.t_min, t_max=args.t_max, by=args.by, relative=args.relative,
              common=not args.all_times)
    if args.vs == "time":
        parts = {s: segregation.height_vs_time(ds, s, **kw) for s in stats}
    else:
        parts = {s: segregation.height_vs_distance(ds, s, **kw) for s in stats}
    parts = dict(zip(parts, _compute(*parts.values())))
    fig, (ax,) = _figure()
    tables = []
    for s, res in parts.items():
        x = None if args.vs == "time" else "distance"
        var = segregation.HEIGHT_VARS[s]
        plots.plot_curve(res, ax=ax, x=x, label=f"{s} height",
                         ylabel=plots.quantity_label("mean_height_large", relative=args.relative,
                                                     name="large-grain height"))
        cols = ["avg", "sem", "n"] + (["distance"] if x else [])
        tables.append(f"{plots.quantity_label(var, relative=args.relative)} against "
                      f"{args.vs}, {plots.time_window_text(res)}")
        tables.append(_group_rows(res, "time", cols))
    return _finish(fig, _merge_named(parts), args, "\n".join(tables))


def cmd_flow(ds: xr.Dataset, args) -> int:
    kw = dict(t_min=args.t_min, t_max=args.t_max, by=args.by)
    fig, (ax,) = _figure()
    if args.vs == "time":
        (res,) = _compute(segregation.flow_speed(ds, common=not args.all_times, **kw))
        plots.plot_curve(res, ax=ax)
        text = (f"{plots.quantity_label('mean_vx')} against time, "
                f"{plots.time_window_text(res)}\n" + _group_rows(res, "time", ["avg", "sem", "n"]))
    else:
        (res,) = _compute(segregation.speed_vs_height(ds, **kw))
        plots.plot_curve(res, ax=ax, x="height", title=False)
        ax.set_title(f"binned in height, spin-up left out"
                     f"{', ' + _window_args(args) if _window_args(args) else ''}",
                     fontsize="medium")
        text = (f"{plots.quantity_label('mean_vx')} against the mean large-grain height "
                f"[d], binned ({res.attrs['form']}; spin-up {res.attrs['spinup']})\n"
                + _group_rows(res, "height", ["avg", "sem", "n", "records"]))
    return _finish(fig, res, args, text)


def _window_args(args) -> str:
    if args.t_min is None and args.t_max is None:
        return ""
    lo = "0" if args.t_min is None else f"{args.t_min:g}"
    hi = "end" if args.t_max is None else f"{args.t_max:g}"
    return f"t ∈ [{lo}, {hi}]"


def _pm(v, e, digits: int = 4) -> str:
    if not np.isfinite(v):
        return "nan"
    return f"{v:.{digits}g} ± {e:.2g}" if np.isfinite(e) else f"{v:.{digits}g}"


def _span(lo, hi) -> str:
    return f"[{lo:.4g}, {hi:.4g}]" if np.isfinite(lo) and np.isfinite(hi) else "-"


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
    words = fits.verdict(pw)
    fig, axes = _figure(1, 2, figsize=(12.8, 4.8))
    plots.plot_fit(sq, pts, ax=axes[0])
    plots.plot_fit(pw, pts, ax=axes[1])
    text = [f"sqrt law h = alpha sqrt(x) and free exponent h = a x^b "
            f"(h: {sq.attrs['h_definition']} [d]; x: {sq.attrs['x_definition']} [d]; "
            f"t [{plots.TIME_UNIT}])"]
    n = sq.sizes["run"]
    if n > 1:
        text += ["per group:", _fit_group_table(sq, pw, words)]
    if n <= MAX_RUN_ROWS:
        text += ["per run:", _fit_run_table(sq, pw, words)]
    else:
        counts = {v: int((words["verdict"] == v).sum()) for v in np.unique(words["verdict"])}
        text.append("per run: " + "; ".join(f"{v}: {c}" for v, c in counts.items())
                    + " (every run in the data file)")
    text.append(f"completed {int(sq['completed'].sum())}/{n} runs (rose significantly and "
                f"ended on a plateau); rose significantly: {int(sq['rose'].sum())}/{n}")
    text += _fit_warnings(sq, pw)
    text += ["rules:",
             f"- rise: {windows.RULES['rise']}",
             f"- plateau: {windows.RULES['plateau']}; steady tail: {windows.RULES['steady_tail']}",
             f"- fit window: {sq.attrs['fit_range']}",
             f"- spin-up: {windows.RULES['spinup']}",
             f"- errors: {pw.attrs['error']}",
             f"- verdict: {windows.RULES['sqrt_verdict']}; inconclusive below "
             f"{windows.MIN_INDEPENDENT:g} independent points"]
    res = xr.merge([sq, pw.rename({v: f"power_{v}" for v in pw.data_vars
                                   if v not in fits._PER_RUN_FROM_DATA})],
                   combine_attrs="drop", compat="override", join="outer")
    res = res.assign(verdict=words["verdict"], group_verdict=words["group_verdict"])
    res.attrs = {**sq.attrs, "power_law_method": pw.attrs["method"],
                 "power_law_n_boot": pw.attrs["n_boot"],
                 "verdict_rule": windows.RULES["sqrt_verdict"]}
    return _finish(fig, res, args, "\n".join(text))


MAX_RUN_ROWS = 40


def _fit_group_table(sq, pw, words) -> str:
    rows = []
    gv = np.atleast_1d(words["group_verdict"].to_numpy())
    for i, (label, n, s) in enumerate(ens.group_rows(sq)):
        p = pw.isel({ens.GROUP: i}) if ens.GROUP in pw.dims else pw
        runs_of = ens.runs_of_group(sq, label)
        nr = int(s["n_rose"])
        pick = (lambda v: sq[v].to_numpy()[runs_of])  # noqa: E731
        x0, x1 = plots.nan_reduce(np.nanmin, pick("x_start")), plots.nan_reduce(
            np.nanmax, pick("x_end"))
        t0, t1 = plots.nan_reduce(np.nanmin, pick("t_start")), plots.nan_reduce(
            np.nanmax, pick("t_end"))
        rows.append([label or "all", n, f"{nr}/{n}", f"{int(s['n_completed'])}/{n}",
                     _pm(float(s["alpha_pooled"]), float(s["alpha_pooled_se"])),
                     _pm(float(p["b_pooled"]), float(p["b_pooled_se"]), 3),
                     _fmt(float(p["b_pooled_z"]), 3), _fmt(float(s["r2_pooled"]), 4),
                     _fmt(float(p["n_independent_total"]), 3), _span(x0, x1), _span(t0, t1),
                     str(gv[i])])
    return table(rows, ["group", "runs", "rose", "completed", "alpha ± se", "b ± se",
                        "(b-1/2)/se", "R2(sqrt)", "n_indep", "x window", "t window",
                        "verdict"])


def _fit_run_table(sq, pw, words) -> str:
    rows = []
    for i in range(sq.sizes["run"]):
        r, p = sq.isel(run=i), pw.isel(run=i)
        rows.append([str(r["run_id"].item()) if "run_id" in r.coords else str(i),
                     str(r["group_of_run"].item()) if "group_of_run" in r.coords else "",
                     _pm(float(r["rise"]), float(r["rise_se"]), 3),
                     "yes" if bool(r["plateau"]) else "no",
                     "yes" if bool(r["completed"]) else "no",
                     _pm(float(r["alpha"]), float(r["alpha_se"])),
                     _pm(float(p["b"]), float(p["b_se"]), 3), _fmt(float(p["b_z"]), 3),
                     _fmt(float(r["r2"]), 4), _fmt(float(p["n_independent"]), 3),
                     _span(float(r["x_start"]), float(r["x_end"])),
                     _span(float(r["t_start"]), float(r["t_end"])),
                     str(words["verdict"].to_numpy()[i])])
    return table(rows, ["run_id", "group", "rise ± se", "plateau", "completed", "alpha ± se",
                        "b ± se", "(b-1/2)/se", "R2(sqrt)", "n_indep", "x window",
                        "t window", "verdict"], max_rows=MAX_RUN_ROWS)


def _fit_warnings(sq, pw) -> list[str]:
    out = []
    ids = [str(v) for v in sq["run_id"].to_numpy()] if "run_id" in sq.coords else [
        str(i) for i in range(sq.sizes["run"])]
    for i, rid in enumerate(ids):
        r, p = sq.isel(run=i), pw.isel(run=i)
        if not bool(r["rose"]):
            continue
        if bool(r["window_in_spinup"]):
            out.append(f"warning: {rid}: the fit window (t <= {float(r['t_end']):.4g}) lies "
                       f"within the flow's spin-up (the flow speed saturates at t = "
                       f"{float(r['t_spinup']):.4g}: {windows.RULES['spinup']})")
        if bool(p["few_points"]):
            out.append(f"warning: {rid}: the fit window holds {float(p['n_independent']):.3g} "
                       f"independent points (fewer than {windows.MIN_INDEPENDENT:g}: "
                       f"records / autocorrelation time of the residuals); its errors are "
                       f"unreliable")
        if not bool(r["completed"]):
            out.append(f"note: {rid}: not completed (no plateau at its end: still climbing); "
                       f"the fit window runs to its last record")
    for label, n, s in ens.group_rows(sq):
        nr = int(s["n_rose"])
        if 0 < nr < n:
            out.append(f"note: {label or 'all'}: pooled over the {nr} of {n} runs that rose "
                       f"significantly; the other {n - nr} are not fitted")
    return out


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
    per_run = xr.Dataset({
        "n_records": win["mean_vx"].count("time"),
        "t_last": windows.last_time(win["mean_vx"]),
        "final_speed": windows.tail_mean(win["mean_vx"]),
        "final_height_large": windows.tail_mean(win["mean_height_large"]),
        "surface_height": windows.tail_mean(win["surface_height"]),
        "t_spinup": windows.spinup_end(runs),
    })
    rise = segregation.rise_test(runs)
    seg = segregation.segregation_time(runs, fraction=args.fraction, by=args.by)
    rate = fits.rise_rate(runs, t_min=args.t_min, t_max=args.t_max,
                          stop_fraction=args.fraction, by=args.by)
    per_run, rise, seg, rate = _compute(per_run, rise, seg, rate)
    cols = ["run_id", "beta_deg", "d_large", "rotation", "seed", "run_status"]
    rows = []
    for i in range(runs.sizes["run"]):
        meta = [runs[c].to_numpy()[i] if c in runs.coords else "" for c in cols]
        rows.append(meta + [int(per_run["n_records"][i]), float(per_run["t_last"][i]),
                            float(per_run["t_spinup"][i]), float(per_run["final_speed"][i]),
                            float(per_run["final_height_large"][i]),
                            float(per_run["surface_height"][i]),
                            "yes" if bool(rise["rose"][i]) else "no",
                            float(seg["t_seg"][i]), float(rate["rate"][i])])
    headers = cols + ["records", "t_last", "t_spinup", "speed_end", "h_large_end", "surface",
                      "rose", "t_seg", "rise_rate"]
    text = (f"per run; *_end: means over the steady tail ({windows.RULES['steady_tail']}); "
            f"rose: {windows.RULES['rise']}; t_seg: {seg.attrs['rule']}\n"
            + table(rows, headers, max_rows=40))
    fig, axes = _figure(1, 2, figsize=(12, 4.4))
    if args.by:
        plots.plot_scalar(seg, ax=axes[0], ylabel=f"segregation time (h = {args.fraction:g} "
                                                 f"surface) [{plots.TIME_UNIT}]")
        plots.plot_scalar(rate, ax=axes[1], mean="rate_mean", sem="rate_sem",
                          ylabel=f"climb rate of the large grains [{plots.SPEED_UNIT}]")
        grows = [[label, int(s["n"]), n, float(s["avg"]), float(s["sem"]),
                  float(r["rate_mean"]), float(r["rate_sem"])]
                 for (label, n, s), (_, _, r) in zip(ens.group_rows(seg), ens.group_rows(rate))]
        text += "\n" + table(grows, ["group", "segregated", "runs", "t_seg", "t_seg_sem",
                                     "rate", "rate_sem"])
    else:
        _summary_series(runs, per_run, seg, args.fraction, axes)
    seg_r = seg.rename({v: f"t_seg_{v}" for v in ("avg", "sem", "n") if v in seg})
    res = xr.merge([per_run, rise, seg_r, rate], combine_attrs="drop", compat="override",
                   join="outer")
    res.attrs = {"segregation_rule": seg.attrs.get("rule", ""),
                 "rise_rate_fit_range": rate.attrs.get("fit_range", ""),
                 "rise_rule": windows.RULES["rise"], "steady_tail": windows.RULES["steady_tail"],
                 "spinup_rule": windows.RULES["spinup"],
                 **({"grouped_by": seg.attrs["grouped_by"]} if args.by else {})}
    return _finish(fig, res, args, text)


def _summary_series(runs, per_run, seg, fraction, axes, max_runs: int = 20) -> None:
    """Without groups: each run's large-grain height (with the segregation target) and flow
    speed (with the end of the spin-up) against time: never an empty panel."""
    win = ens.time_window(runs)
    t = win["time"].to_numpy()
    sub = win[["mean_height_large", "surface_height", "mean_vx"]].isel(
        run=slice(0, max_runs)).compute()
    for i in range(sub.sizes["run"]):
        rid = str(runs["run_id"].to_numpy()[i]) if "run_id" in runs.coords else str(i)
        (line,) = axes[0].plot(t, sub["mean_height_large"].to_numpy()[i], label=rid)
        axes[0].plot(t, fraction * sub["surface_height"].to_numpy()[i], linestyle="--",
                     color=line.get_color(), linewidth=0.8)
        ts = float(seg["t_seg"][i])
        if np.isfinite(ts):
            axes[0].axvline(ts, color=line.get_color(), linestyle=":", linewidth=0.8)
        axes[1].plot(t, sub["mean_vx"].to_numpy()[i], color=line.get_color(), label=rid)
        tsp = float(per_run["t_spinup"][i])
        if np.isfinite(tsp):
            axes[1].axvline(tsp, color=line.get_color(), linestyle=":", linewidth=0.8)
    axes[0].set_ylabel(plots.quantity_label("mean_height_large"))
    axes[0].set_title(f"dashed: {fraction:g} × surface height; dotted: segregation time",
                      fontsize="small")
    axes[1].set_ylabel(plots.quantity_label("mean_vx"))
    axes[1].set_title("dotted: end of the spin-up", fontsize="small")
    for ax in axes:
        ax.set_xlabel(plots.LABELS["time"])
        ax.legend(fontsize="x-small", title=plots.runs_text(runs.sizes["run"]),
                  title_fontsize="x-small")


def cmd_figure(ds: xr.Dataset, args) -> int:
    from analysis import figures

    kw = {}
    if args.by is not None:
        if args.number in (2, 5, 6):
            raise CLIError(f"figure {args.number} draws one scene: --by does not apply")
        kw["by"] = args.by
    if args.number in (5, 6):
        kw["run"] = int(args.run) if args.run.lstrip("-").isdigit() else args.run
        kw["time"] = args.time
    ax, data = figures.figure(args.number, ds, **kw)
    lines = [ax.get_title().replace("\n", "; ")]
    if ens.GROUP in data.dims:
        runs = data["n_runs"].to_numpy() if "n_runs" in data.coords else [""] * data.sizes[
            ens.GROUP]
        lines += [f"- {label} ({plots.runs_text(int(n))})" if n != "" else f"- {label}"
                  for label, n in zip(data[ens.GROUP].to_numpy(), runs)]
    if "verdict" in data:
        lines.append("sqrt law: " + "; ".join(str(v) for v in np.atleast_1d(
            data["verdict"].to_numpy())))
    return _finish(ax.figure, data, args, "\n".join(lines))


def _compute(*objs):
    """Compute lazy results, one `.compute()` each.

    Not ``dask.compute(*objs)``: with dask's graph optimisation it loses dependencies of a
    Dataset whose variables feed each other ("Missing dependency", pydata/xarray#11329).
    """
    return tuple(o.compute() for o in objs)


def cmd_rheology(ds: xr.Dataset, args) -> int:
    prof = rheology.stress_profiles(ds, t_min=args.t_min, t_max=args.t_max,
                                    skip_spinup=args.t_min is None)
    fit = rheology.mu_of_i(prof)
    bal = rheology.momentum_balance(prof)
    fig, axes = _figure(1, 2)
    plots.plot_mu_eff(prof, ax=axes[0])
    plots.plot_mu_i(prof, fit, ax=axes[1])
    rows = []
    for r in np.argsort(prof["beta_deg"].to_numpy(), kind="stable"):
        sub, b = prof.isel({RUN: r}), bal.isel({RUN: r})
        rows.append([str(prof[RUN].values[r])[:8], float(sub["beta_deg"]),
                     float(b["tan_beta"]), float(b["mu_eff_bulk"]), int(b["n_bulk"]),
                     float(b["max_balance_shear"]), float(b["max_balance_pressure"]),
                     float(sub["t_first"]), float(sub["t_last"])])
    text = [f"stress per run ({prof.attrs['convention']}; bulk: {prof.attrs['bulk']}; "
            f"{prof.attrs['window']})",
            table(rows, ["run", "beta", "tan_beta", "mu_eff_bulk", "n_bulk", "max|shear-w sin|",
                         "max|p-w cos|", "t_first", "t_last"]),
            "(balance columns: the largest relative residual over the bulk layers of "
            "tau = w sin(beta), p = w cos(beta), w the weight above the layer)"]
    verdict = str(fit["verdict"].item())
    if verdict == rheology.FITTED:
        text.append(f"mu(I) = mu_s + (mu_2 - mu_s) / (1 + I_0 / I) over {int(fit['n_points'])} "
                    f"bulk layers, I = {float(fit['i_min']):.3g} .. {float(fit['i_max']):.3g}: "
                    f"mu_s {_pm(float(fit['mu_s']), float(fit['mu_s_se']))}, mu_2 "
                    f"{_pm(float(fit['mu_2']), float(fit['mu_2_se']))}, I_0 "
                    f"{_pm(float(fit['i_0']), float(fit['i_0_se']))}, rms "
                    f"{float(fit['rms']):.3g} ({fit.attrs['errors']})")
    else:
        text.append(verdict)
    res = prof.drop_vars([c for c in prof.coords if c not in (RUN, "layer", "beta_deg")])
    res = xr.merge([res, fit.rename({v: f"fit_{v}" for v in fit.data_vars})],
                   combine_attrs="drop_conflicts")
    return _finish(fig, res, args, "\n".join(text))


COMMANDS = {
    "rheology": cmd_rheology,
    "profiles": cmd_profiles,
    "segregation": cmd_segregation,
    "flow": cmd_flow,
    "fit": cmd_fit,
    "snapshot": cmd_snapshot,
    "summary": cmd_summary,
    "figure": cmd_figure,
}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
