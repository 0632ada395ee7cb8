#!/usr/bin/env python
"""Reproduce Hirshfeld & Rapaport (1997): run the sweeps, draw Figs. 1-13, write the report.

    python scripts/reproduce_paper.py                 # full mode: runs/paper, figures/, results/
    python scripts/reproduce_paper.py --quick         # small scenes, a few minutes
    python scripts/reproduce_paper.py --no-run        # only figures + report from finished runs
    python scripts/reproduce_paper.py --scheduler tcp://host:8786   # runs on a dask cluster

Finished runs are reused (the sweeps skip complete files), so an interrupted call picks up
where it stopped. Every verdict in the report is computed from the data by the rules printed
next to it; nothing in the report is written by hand.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "sweeps"

# One spec per figure group; conventions.toml is item 5 of the issue (the open conventions).
SPECS = {
    "beta": "fig01-04_12-13_beta.toml",
    "snapshots": "fig05-06_snapshots.toml",
    "rotation": "fig07-09_rotation.toml",
    "polydisperse": "fig10_polydisperse.toml",
    "single": "fig11_single_large.toml",
    "conventions": "conventions.toml",
    "conventions_more": "conventions_more.toml",
}

# Thresholds of the verdicts (stated in the report).
REACH_FRACTION = 0.9     # "reached the surface": mean large height >= 0.9 * surface height
SAT_FRACTION = 0.9       # flow speed saturated: >= 0.9 * its final plateau
TAIL = 0.1               # final plateau: mean over the last 10 % of the records
STEADY_R2 = 0.8          # single-grain climb "steady": R^2 of a straight line >= 0.8
Z = 2.0                  # "significant": difference beyond 2 standard errors


# ---------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------

def run_all(out: Path, mode: str, scheduler: str | None, workers: int | None,
            names: list[str], extra_set: dict | None = None, seeds: int | None = None) -> dict:
    from sim.sweep import load_sweep, run_sweeps

    sweeps = [load_sweep(SWEEPS / SPECS[n], out, mode=mode, extra_set=extra_set, seeds=seeds)
              for n in names]
    report = run_sweeps(sweeps, scheduler=scheduler, n_workers=workers, progress=True,
                        out_root=out)
    failed = [f"{o.run.sweep}/{o.run.label}: {o.reason}" for o in report.failed]
    return {"wall_s": report.wall_s, "workers": report.n_workers, "failed": failed,
            "counts": {k: report.count(k) for k in ("completed", "skipped", "linked")}}


def open_sweep(out: Path, name: str):
    import analysis

    spec = json.loads((out / name / "sweep_status.json").read_text()) \
        if (out / name / "sweep_status.json").exists() else None
    files = sorted(str(p) for p in (out / name).glob("*.nc"))
    if not files:
        return None, spec
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = analysis.open_runs(files, skip_bad=True)
    keep = np.flatnonzero(ds["run_status"].to_numpy() == "completed")
    if keep.size == 0:
        return None, spec
    return ds.isel(run=keep), spec


def sweep_of(name: str, out: Path):
    from sim.sweep import load_sweep
    return load_sweep(SWEEPS / SPECS[name], out)


# ---------------------------------------------------------------------------------------
# numbers
# ---------------------------------------------------------------------------------------

def msem(values) -> tuple[float, float, int]:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, 0
    return float(v.mean()), (float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1
                             else math.nan), int(v.size)


def fmt(m, s=None, digits=3) -> str:
    if m is None or not np.isfinite(m):
        return "n/a"
    if s is None or not np.isfinite(s):
        return f"{m:.{digits}g}"
    return f"{m:.{digits}g} ± {s:.2g}"


def arr(ds, var):
    return ds[var].compute().to_numpy()


def tail_mean(a: np.ndarray, frac: float = TAIL) -> np.ndarray:
    """Per run (rows) mean over the last `frac` of the finite records."""
    out = np.full(a.shape[0], np.nan)
    for i, row in enumerate(a):
        row = row[np.isfinite(row)]
        if row.size:
            k = max(1, int(round(frac * row.size)))
            out[i] = row[-k:].mean()
    return out


def first_time(t: np.ndarray, ok: np.ndarray) -> np.ndarray:
    out = np.full(ok.shape[0], np.nan)
    for i, row in enumerate(ok):
        idx = np.flatnonzero(row)
        if idx.size:
            out[i] = t[idx[0]]
    return out


def after_tilt(ds):
    t = ds["time"].to_numpy()
    return ds.isel(time=np.flatnonzero(t >= 0))


def per_run_metrics(ds) -> dict:
    """Per-run segregation and flow numbers (arrays along run)."""
    ds = after_tilt(ds)
    t = ds["time"].to_numpy()
    h, hmin = arr(ds, "mean_height_large"), arr(ds, "min_height_large")
    surf, v = arr(ds, "surface_height"), arr(ds, "mean_vx")
    v_final = tail_mean(v)
    t_sat = first_time(t, v >= SAT_FRACTION * v_final[:, None])
    reached = h >= REACH_FRACTION * surf
    t90 = first_time(t, reached)
    # initial rise rate: slope of h(t) over the first quarter of the run
    n = max(3, len(t) // 4)
    rate = np.array([np.polyfit(t[:n][np.isfinite(r[:n])], r[:n][np.isfinite(r[:n])], 1)[0]
                     if np.isfinite(r[:n]).sum() >= 3 else np.nan for r in h])
    return {"t": t, "h": h, "hmin": hmin, "surf": surf, "v": v, "v_final": v_final,
            "t_sat": t_sat, "t90": t90, "h_final": tail_mean(h), "hmin_final": tail_mean(hmin),
            "surf_final": tail_mean(surf), "h0": h[:, 0], "rate": rate,
            "rise": tail_mean(h) - h[:, 0]}


def group_index(ds, coord):
    vals = ds[coord].to_numpy()
    return {v: np.flatnonzero(vals == v) for v in np.unique(vals)}


# ---------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------

def _fig(nrows=1, ncols=1, **kw):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt.subplots(nrows, ncols, layout="constrained", **kw)


def _save(fig, path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt
    plt.close(fig)


def band(ax, x, a, label, **kw):
    """Mean over runs (rows of a) with a +-1 standard-error band."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        n = np.isfinite(a).sum(0)
        m = np.nanmean(a, 0)
        s = np.nanstd(a, 0, ddof=1) / np.sqrt(np.maximum(n, 1))
    (line,) = ax.plot(x, m, label=f"{label} (n={a.shape[0]})", **kw)
    if a.shape[0] > 1:
        ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.25, linewidth=0)
    return line


def figures(out: Path, figdir: Path, data: dict) -> dict:
    import analysis
    from analysis import fits

    made = {}
    beta, beta_m = data.get("beta"), data.get("beta_m")
    if beta is not None:
        groups = group_index(beta, "beta_deg")
        t = beta_m["t"]
        fig, ax = _fig(figsize=(6.5, 4.5))
        for b, idx in groups.items():
            line = band(ax, t, beta_m["h"][idx], f"β = {b:g}°")
            ax.plot(t, np.nanmean(beta_m["surf"][idx], 0), ":", color=line.get_color(), lw=1)
        ax.set(xlabel="time t", ylabel="mean height of the large grains",
               title="Fig. 1: mean large-grain height (dotted: surface height)")
        ax.legend(fontsize="small")
        _save(fig, figdir / "fig01.png")
        made[1] = "fig01.png"

        b20 = min(groups, key=lambda b: abs(b - 20.0))
        idx = groups[b20]
        fig, ax = _fig(figsize=(6.5, 4.5))
        band(ax, t, beta_m["h"][idx], "mean height")
        band(ax, t, beta_m["hmin"][idx], "minimum height")
        ax.plot(t, np.nanmean(beta_m["surf"][idx], 0), "k:", lw=1, label="surface height")
        ax.set(xlabel="time t", ylabel="height of the large grains",
               title=f"Fig. 2: mean and minimum large-grain height, β = {b20:g}°")
        ax.legend(fontsize="small")
        _save(fig, figdir / "fig02.png")
        made[2] = "fig02.png"

        fig, ax = _fig(figsize=(6.5, 4.5))
        for b, idx in groups.items():
            band(ax, t, beta_m["v"][idx], f"β = {b:g}°")
        ax.set(xlabel="time t", ylabel="mean flow speed (all grains)",
               title="Fig. 3: flow speed")
        ax.legend(fontsize="small")
        _save(fig, figdir / "fig03.png")
        made[3] = "fig03.png"

        fig, ax = _fig(figsize=(6.5, 4.5))
        x = arr(after_tilt(beta), "mean_downstream_distance")
        for b, idx in groups.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                xm = np.nanmean(x[idx], 0)
            line = band(ax, xm, beta_m["h"][idx], f"β = {b:g}°")
            fit = data["alpha"].get(b)
            if fit is not None and b in data["fit_betas"]:
                xs = np.linspace(0, fit["x_end"], 100)
                ax.plot(xs, beta_m["h0"][idx].mean() + fit["alpha"] * np.sqrt(xs), "--",
                        color=line.get_color(), lw=1.5,
                        label=f"fit h0 + α√x, α = {fmt(fit['alpha'], fit['alpha_se'])}")
        ax.set(xlabel="mean downstream distance x", ylabel="mean height of the large grains",
               title="Fig. 4: large-grain height against distance (sqrt-law fits)")
        ax.legend(fontsize="x-small")
        _save(fig, figdir / "fig04.png")
        made[4] = "fig04.png"

        for num, var, name, xlabel in ((12, "vx_layer", "velocity", "layer-averaged flow speed"),
                                       (13, "omega_layer", "spin", "layer-averaged angular "
                                                                  "velocity ω (ccw > 0)")):
            fig, ax = _fig(figsize=(5.5, 5.5))
            for b in groups:
                prof = data["profiles"][var].get(b)
                if prof is None:
                    continue
                z, m, s = prof
                (line,) = ax.plot(m, z, label=f"β = {b:g}°")
                ax.fill_betweenx(z, m - s, m + s, color=line.get_color(), alpha=0.25, lw=0)
            if num == 13:
                ax.axvline(0, color="0.6", lw=0.8)
            ax.set(xlabel=xlabel, ylabel="height above the base",
                   title=f"Fig. {num}: {xlabel.split(' (')[0]} profile")
            ax.legend(fontsize="small")
            _save(fig, figdir / f"fig{num:02d}.png")
            made[num] = f"fig{num:02d}.png"

    snap = data.get("snapshots")
    if snap is not None:
        from analysis import render
        one = render.select_run(snap, 0)
        tt = one["time"].to_numpy()
        tt = tt[tt >= 0]
        early, late = float(tt[min(len(tt) - 1, max(1, len(tt) // 20))]), float(tt[-1])
        for num, when in ((5, early), (6, late)):
            fig, ax = _fig(figsize=(10, 4.2))
            render.snapshot(one, when, ax=ax)
            ax.set_title(f"Fig. {num}: {'early' if num == 5 else 'late'} snapshot, t = "
                         f"{when:g} (large grains start at the base; polydisperse small "
                         f"grains; β = {float(one['beta_deg']):g}°)", fontsize="small")
            _save(fig, figdir / f"fig{num:02d}.png")
            made[num] = f"fig{num:02d}.png"

    rot, rot_m = data.get("rotation"), data.get("rotation_m")
    if rot is not None:
        groups = group_index(rot, "rotation")
        t = rot_m["t"]
        label = {True: "with rotation", False: "without rotation", 1: "with rotation",
                 0: "without rotation"}
        for num, key, ylabel in ((7, "h", "mean height of the large grains"),
                                 (8, "v", "mean flow speed")):
            fig, ax = _fig(figsize=(6.5, 4.5))
            for g, idx in groups.items():
                band(ax, t, rot_m[key][idx], label.get(g, str(g)))
            ax.set(xlabel="time t", ylabel=ylabel,
                   title=f"Fig. {num}: {ylabel}, with and without rotation")
            ax.legend(fontsize="small")
            _save(fig, figdir / f"fig{num:02d}.png")
            made[num] = f"fig{num:02d}.png"
        fig, ax = _fig(figsize=(6.5, 4.5))
        for g, idx in groups.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                hm = np.nanmean(rot_m["h"][idx], 0)
                vm = np.nanmean(rot_m["v"][idx], 0)
                vs = np.nanstd(rot_m["v"][idx], 0, ddof=1) / np.sqrt(len(idx))
            (line,) = ax.plot(hm, vm, label=f"{label.get(g, g)} (n={len(idx)})")
            if len(idx) > 1:
                ax.fill_between(hm, vm - vs, vm + vs, color=line.get_color(), alpha=0.2, lw=0)
        ax.set(xlabel="mean height of the large grains", ylabel="mean flow speed",
               title="Fig. 9: flow speed against large-grain height (parametric in t)")
        ax.legend(fontsize="small")
        _save(fig, figdir / "fig09.png")
        made[9] = "fig09.png"

    poly, poly_m = data.get("polydisperse"), data.get("polydisperse_m")
    if poly is not None:
        groups = group_index(poly, "d_small_min")
        fig, ax = _fig(figsize=(6.5, 4.5))
        for g, idx in groups.items():
            name = "monodisperse (d = 1)" if g >= 1 else f"polydisperse, d in [{g:g}, 1]"
            band(ax, poly_m["t"], poly_m["h"][idx], name)
        ax.set(xlabel="time t", ylabel="mean height of the large grains",
               title="Fig. 10: constant and mixed small-grain sizes")
        ax.legend(fontsize="small")
        _save(fig, figdir / "fig10.png")
        made[10] = "fig10.png"

    single, single_m = data.get("single"), data.get("single_m")
    if single is not None:
        groups = group_index(single, "d_large")
        t = single_m["t"]
        fig, ax = _fig(figsize=(6.5, 4.5))
        step = max(1, len(t) // 25)
        for g, idx in groups.items():
            a = single_m["h"][idx]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                m = np.nanmean(a, 0)
                s = np.nanstd(a, 0, ddof=1) if len(idx) > 1 else np.zeros_like(m)
            ax.errorbar(t[::step], m[::step], yerr=s[::step], capsize=2, marker="o", ms=3,
                        label=f"D = {g:g} (n={len(idx)})")
        ax.set(xlabel="time t", ylabel="height of the single large grain",
               title="Fig. 11: single large grain (error bars: spread over runs)")
        ax.legend(fontsize="small")
        _save(fig, figdir / "fig11.png")
        made[11] = "fig11.png"
    return made


# ---------------------------------------------------------------------------------------
# the claims
# ---------------------------------------------------------------------------------------

def profile(ds, var, t_min):
    from analysis import profiles
    res = profiles.layer_profile(ds, var, t_min=t_min).compute()
    z = res["layer"].to_numpy().astype(float)
    if "layer_bounds" in res.coords:
        lb = res["layer_bounds"].to_numpy()
        z = lb.mean(axis=-1) if lb.ndim == 2 else z
    m, s, c = res["avg"].to_numpy(), res["sem"].to_numpy(), res["count"].to_numpy()
    ok = np.isfinite(m) & (c >= 1.0)  # layers holding at least one grain on average
    return z[ok], m[ok], np.nan_to_num(s[ok])


def analyse(out: Path, mode: str) -> dict:
    data: dict = {"mode": mode}
    for name in SPECS:
        ds, status = open_sweep(out, name)
        data[name] = ds
        data[name + "_status"] = status
        if ds is not None and name != "snapshots":
            data[name + "_m"] = per_run_metrics(ds)
    beta = data.get("beta")
    data["alpha"], data["profiles"], data["fit_betas"] = {}, {"vx_layer": {}, "omega_layer": {}}, []
    if beta is not None:
        from analysis import fits
        groups = group_index(beta, "beta_deg")
        bs = sorted(groups)
        data["fit_betas"] = bs[-2:] if len(bs) > 2 else bs[-1:]
        t_end = float(beta["time"].max())
        for b, idx in groups.items():
            sub = beta.isel(run=idx)
            try:
                sq = fits.sqrt_law(sub, n_boot=300).compute()
                pw = fits.power_law(sub, n_boot=100).compute()
                data["alpha"][b] = {
                    "alpha": float(sq["alpha_pooled"]), "alpha_se": float(sq["alpha_pooled_se"]),
                    "x_end": float(np.nanmax(sq["x_end"].to_numpy())),
                    "b": float(pw["b_pooled"]), "b_se": float(pw["b_pooled_se"]),
                    "alpha_runs": sq["alpha"].to_numpy(), "b_runs": pw["b"].to_numpy()}
            except Exception as exc:  # noqa: BLE001 - reported as n/a
                data["alpha"][b] = None
                data.setdefault("notes", []).append(f"sqrt-law fit at beta={b:g}: {exc}")
            for var in ("vx_layer", "omega_layer"):
                if var in sub:
                    data["profiles"][var][b] = profile(sub, var, t_min=0.1 * t_end)
    return data


def _verdict(ok: bool | None) -> str:
    return {True: "reproduced", False: "not reproduced", None: "inconclusive"}[ok]


def claims(data: dict) -> list[dict]:
    rows = []

    def row(claim, figs, numbers, ok, rule):
        rows.append({"claim": claim, "figures": figs, "numbers": numbers,
                     "verdict": _verdict(ok), "rule": rule})

    bm = data.get("beta_m")
    if bm is not None:
        groups = group_index(data["beta"], "beta_deg")
        bs = sorted(groups)
        # 0. surface height (the paper: ~30)
        s = msem(bm["surf_final"])
        row("Steady flowing layer about 30 high (base case)", "text, Figs. 1/12",
            f"surface height {fmt(*s[:2])} (all β, n = {s[2]}); by β: " + ", ".join(
                f"{b:g}°: {fmt(*msem(bm['surf_final'][groups[b]])[:2])}" for b in bs),
            None if not np.isfinite(s[0]) else bool(abs(s[0] - 30) <= 0.15 * 30),
            "reproduced if the mean final surface height is within 15 % of 30")
        # 1. rise to the surface for all but the smallest beta
        frac = {b: np.isfinite(bm["t90"][groups[b]]).mean() for b in bs}
        rel = {b: msem((bm["h_final"] / bm["surf_final"])[groups[b]]) for b in bs}
        upper_ok = all(frac[b] >= 0.5 for b in bs[1:]) if len(bs) > 1 else frac[bs[0]] >= 0.5
        ok = None
        if len(bs) > 1:
            ok = bool(upper_ok)
        row("Large grains rise to (close to) the surface for all but the smallest β",
            "Figs. 1, 2",
            "; ".join(f"β={b:g}°: final h/surface {fmt(*rel[b][:2])}, runs reaching "
                      f"{REACH_FRACTION:g}·surface {frac[b]:.0%}, t90 "
                      f"{fmt(*msem(bm['t90'][groups[b]])[:2])}" for b in bs),
            ok, f"reproduced if in every β above the smallest at least half the runs reach "
                f"h >= {REACH_FRACTION:g} x surface height within the run; t90 = first such "
                f"time (n/a: never)")
        # 1b. smallest beta does not finish
        if len(bs) > 1:
            row("… while the smallest β does not finish segregating", "Fig. 1",
                f"β={bs[0]:g}°: runs reaching {frac[bs[0]]:.0%}, final h/surface "
                f"{fmt(*rel[bs[0]][:2])}", None if not upper_ok else bool(frac[bs[0]] < 0.5),
                "reproduced if fewer than half the runs at the smallest β reach it while the "
                "larger β do (inconclusive when the larger β do not)")
        # 2. faster for larger beta
        rates = {b: msem(bm["rate"][groups[b]]) for b in bs}
        if len(bs) > 1:
            r_lo, r_hi = rates[bs[0]], rates[bs[-1]]
            diff = r_hi[0] - r_lo[0]
            err = math.hypot(r_hi[1] if np.isfinite(r_hi[1]) else 0,
                             r_lo[1] if np.isfinite(r_lo[1]) else 0)
            mono = all(rates[a][0] <= rates[b][0] for a, b in zip(bs, bs[1:]))
            ok = (bool(diff > Z * err and mono) if err > 0 else None) if diff > 0 else (
                False if err > 0 and -diff > Z * err else None)
            row("Segregation is faster for larger β", "Figs. 1, 4",
                "initial rise rate dh/dt (first quarter of the run): " + ", ".join(
                    f"{b:g}°: {fmt(*rates[b][:2])}" for b in bs),
                ok, f"reproduced if the rate grows with β in every step and largest minus "
                    f"smallest > {Z:g} standard errors; not reproduced if it falls "
                    f"significantly; else inconclusive")
        # 3. flow saturates well before segregation completes
        ts = {b: msem(bm["t_sat"][groups[b]]) for b in bs}
        t90 = {b: msem(bm["t90"][groups[b]]) for b in bs}
        vf = {b: msem(bm["v_final"][groups[b]]) for b in bs}
        pairs = [(ts[b][0], t90[b][0]) for b in bs if np.isfinite(t90[b][0])]
        ok = None if not pairs else bool(all(a < 0.5 * c for a, c in pairs))
        row("The flow speed saturates well before segregation completes", "Figs. 1, 3",
            "; ".join(f"β={b:g}°: limiting speed {fmt(*vf[b][:2])}, t_sat {fmt(*ts[b][:2])},"
                      f" t90 {fmt(*t90[b][:2])}" for b in bs),
            ok, f"t_sat: first time the speed reaches {SAT_FRACTION:g} x its final plateau "
                f"(mean of the last {TAIL:.0%}); reproduced if t_sat < t90 / 2 for every β "
                "that segregates; inconclusive if none does")
        # 4. sqrt law
        al = data["alpha"]
        parts, zs = [], []
        for b in bs:
            f = al.get(b)
            if not f:
                continue
            zb = (f["b"] - 0.5) / f["b_se"] if f["b_se"] and np.isfinite(f["b_se"]) else math.nan
            zs.append((b, zb, f["b"]))
            parts.append(f"β={b:g}°: α = {fmt(f['alpha'], f['alpha_se'])}, free exponent "
                         f"{fmt(f['b'], f['b_se'])}")
        fb = [z for b, z, _ in zs if b in data["fit_betas"] and np.isfinite(z)]
        rises = [msem(bm["rise"][groups[b]]) for b in data["fit_betas"]]
        rising = all(r[0] > Z * (r[1] if np.isfinite(r[1]) else np.inf) for r in rises)
        ok = None if (not fb or not rising) else bool(all(abs(z) < Z for z in fb))
        row("h = α √x describes the rise (Savage & Lun; the paper: 'not particularly "
            "convincing')", "Fig. 4", "; ".join(parts) + "; fits: sqrt law and free power "
            "law a x^b to the rise above h(0), up to 0.9 of the plateau, pooled over runs, "
            "bootstrap errors", ok,
            f"for the largest β ({', '.join(f'{b:g}' for b in data['fit_betas'])}): "
            f"reproduced if the free exponent is within {Z:g} errors of 1/2, not reproduced "
            "if not; inconclusive if the large grains do not rise significantly")
    # rotation
    rm = data.get("rotation_m")
    if rm is not None:
        groups = group_index(data["rotation"], "rotation")
        keys = {bool(k): v for k, v in groups.items()}
        if True in keys and False in keys:
            r, n = keys[True], keys[False]
            fr = np.isfinite(rm["t90"][n]).mean()
            ok_rise = msem(rm["rise"][n])
            row("Without rotation segregation still completes", "Fig. 7",
                f"without rotation: runs reaching {REACH_FRACTION:g}·surface {fr:.0%}, "
                f"t90 {fmt(*msem(rm['t90'][n])[:2])}, rise {fmt(*ok_rise[:2])}; with "
                f"rotation: {np.isfinite(rm['t90'][r]).mean():.0%}, t90 "
                f"{fmt(*msem(rm['t90'][r])[:2])}, rise {fmt(*msem(rm['rise'][r])[:2])}",
                bool(fr >= 0.5) if fr >= 0.5 or np.isfinite(rm["t90"][r]).mean() >= 0.5
                else None,
                "reproduced if at least half the runs without rotation reach the surface; "
                "inconclusive if neither case does")
            vr, vn = msem(rm["v_final"][r]), msem(rm["v_final"][n])
            ratio = vn[0] / vr[0]
            rerr = ratio * math.hypot(vn[1] / vn[0], vr[1] / vr[0]) if all(
                np.isfinite([vn[1], vr[1]])) else math.nan
            row("Without rotation the flow is (substantially) faster", "Fig. 8",
                f"limiting speed with rotation {fmt(*vr[:2])}, without {fmt(*vn[:2])}; ratio "
                f"without/with {fmt(ratio, rerr)}",
                None if not np.isfinite(rerr) else bool(ratio - 1 > Z * rerr) if ratio > 1
                else False,
                f"reproduced if the ratio exceeds 1 by more than {Z:g} errors")
            # Fig. 9 overlap: flow speed at equal large-grain height, up to the rotating
            # case's saturation
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                hr, vr_t = np.nanmean(rm["h"][r], 0), np.nanmean(rm["v"][r], 0)
                hn, vn_t = np.nanmean(rm["h"][n], 0), np.nanmean(rm["v"][n], 0)
            tsat = np.nanmean(rm["t_sat"][r])
            sel = rm["t"] <= tsat
            dv = vn_t[sel] - vr_t[sel]
            scale = np.nanmean(vr["0"] if False else rm["v_final"][r])
            rel_dv = float(np.nanmean(np.abs(dv)) / scale) if scale else math.nan
            after = rm["t"] > tsat
            rel_after = float(np.nanmean(np.abs(vn_t[after] - vr_t[after])) / scale) \
                if after.any() else math.nan
            row("Fig. 9: speed-vs-height curves overlap until the rotating case reaches its "
                "final speed", "Fig. 9",
                f"mean |v_without - v_with| / v_final(with) before its saturation (t <= "
                f"{tsat:.3g}): {rel_dv:.3g}; after: {rel_after:.3g}; large-grain height "
                f"range before saturation {np.nanmin(hr[sel]):.3g}..{np.nanmax(hr[sel]):.3g} "
                f"(with), {np.nanmin(hn[sel]):.3g}..{np.nanmax(hn[sel]):.3g} (without)",
                None if not np.isfinite(rel_dv) else bool(rel_dv < 0.15 and
                                                          (not np.isfinite(rel_after) or
                                                           rel_after > rel_dv)),
                "reproduced if, before the rotating case saturates, the two speeds differ by "
                "< 15 % of its final speed on average (the heights barely move then) and "
                "differ more afterwards")
    pm = data.get("polydisperse_m")
    if pm is not None:
        groups = group_index(data["polydisperse"], "d_small_min")
        if len(groups) == 2:
            mono, poly = groups[max(groups)], groups[min(groups)]
            a, b = msem(pm["rate"][mono]), msem(pm["rate"][poly])
            d, e = b[0] - a[0], math.hypot(*(x if np.isfinite(x) else 0 for x in (a[1], b[1])))
            row("Polydisperse small grains segregate slightly faster", "Fig. 10",
                f"initial rise rate monodisperse {fmt(*a[:2])}, polydisperse {fmt(*b[:2])}; "
                f"t90 mono {fmt(*msem(pm['t90'][mono])[:2])}, poly "
                f"{fmt(*msem(pm['t90'][poly])[:2])}; surface mono "
                f"{fmt(*msem(pm['surf_final'][mono])[:2])}, poly "
                f"{fmt(*msem(pm['surf_final'][poly])[:2])}",
                (bool(d > Z * e) if d > 0 else (False if -d > Z * e else None)) if e > 0
                else None,
                f"reproduced if the polydisperse rate is larger by > {Z:g} errors, not "
                f"reproduced if smaller by > {Z:g}, else inconclusive")
    sm = data.get("single_m")
    if sm is not None:
        groups = group_index(data["single"], "d_large")
        t = sm["t"]
        r2 = {}
        for D, idx in groups.items():
            vals = []
            for i in idx:
                h = sm["h"][i]
                ok = np.isfinite(h)
                hit = np.flatnonzero(h >= REACH_FRACTION * sm["surf"][i])
                end = hit[0] + 1 if hit.size else len(h)
                ok[end:] = False
                if ok.sum() < 4:
                    vals.append(np.nan)
                    continue
                c = np.polyfit(t[ok], h[ok], 1)
                res = h[ok] - np.polyval(c, t[ok])
                vals.append(1 - res.var() / h[ok].var() if h[ok].var() > 0 else np.nan)
            r2[D] = (msem(vals), msem(sm["rate"][idx]), np.isfinite(sm["t90"][idx]).mean())
        Ds = sorted(r2)
        steady = [D for D in Ds if np.isfinite(r2[D][0][0]) and r2[D][0][0] >= STEADY_R2]
        cross = steady[0] if steady else None
        ok = None
        if len(Ds) >= 2:
            ok = bool(cross is not None and Ds[0] <= 2 < cross <= 3 + 1e-9
                      and all(D in steady for D in Ds if D >= cross))
        row("A single large grain's climb turns from fluctuating to steady between D = 2 "
            "and 3", "Fig. 11",
            "; ".join(f"D={D:g}: R² of a straight climb {fmt(*r2[D][0][:2])}, rate "
                      f"{fmt(*r2[D][1][:2])}, reaching the surface {r2[D][2]:.0%}"
                      for D in Ds) + f"; first steady D: {cross if cross is not None else 'none'}",
            ok, f"steady: mean R² >= {STEADY_R2:g} for a line fitted to h(t) up to the first "
                "arrival at 0.9 x surface; reproduced if D = 2 is not steady, D = 3 is, and "
                "every larger D is")
    if data.get("profiles") and data["profiles"]["vx_layer"]:
        parts, oks = [], []
        for b, (z, m, s) in sorted(data["profiles"]["vx_layer"].items()):
            if len(z) < 6:
                continue
            vmax = np.nanmax(m)
            inner = slice(0, len(z) - 2)  # leave out the dilute top two layers
            g = np.gradient(m[inner], z[inner])
            k = len(g) // 2
            lo, hi = g[:k], g[k:]
            base_frac = m[0] / vmax if vmax else math.nan
            falls = lo.mean() > hi.mean()
            oks.append(bool(base_frac < 0.15 and falls))
            parts.append(f"β={b:g}°: v(base layer)/v(top) {base_frac:.3g}, mean shear rate "
                         f"lower half {lo.mean():.3g}, upper half {hi.mean():.3g}")
        row("Flow speed near zero at the base; the shear rate falls with height", "Fig. 12",
            "; ".join(parts), bool(all(oks)) if oks else None,
            "reproduced if for every β the lowest occupied layer moves at < 15 % of the top "
            "speed and the mean dv/dh of the lower half of the layer exceeds that of the "
            "upper half (top two layers left out)")
    if data.get("profiles") and data["profiles"]["omega_layer"]:
        parts, oks = [], []
        for b, (z, m, s) in sorted(data["profiles"]["omega_layer"].items()):
            if len(z) < 6:
                continue
            w = -m  # flow to +x over a fixed base: grains roll clockwise (omega < 0)
            n = len(w)
            base, top = w[:2].mean(), w[-2:].max()
            mid_i = slice(2, n - 2)
            mid = w[mid_i].min()
            es = max(float(np.nanmax(s)), 1e-12)
            ok = bool(base > mid + Z * es and top > mid + Z * es)
            oks.append(ok)
            parts.append(f"β={b:g}°: -ω base {base:.3g}, middle minimum {mid:.3g}, top "
                         f"{top:.3g} (largest layer error {es:.2g})")
        row("Angular velocity large near the base, drops, rises again at the surface",
            "Fig. 13", "; ".join(parts), bool(all(oks)) if oks else None,
            f"with -ω (clockwise rolling positive): reproduced if the mean of the two lowest "
            f"layers and the larger of the two top layers both exceed the minimum in between "
            f"by {Z:g} x the largest layer error, for every β")
    snap = data.get("snapshots")
    if snap is not None:
        sm_ = per_run_metrics(snap)
        f = np.isfinite(sm_["t90"]).mean()
        row("Figs. 5/6: large grains starting at the base have all risen (some to the top) "
            "later in the run", "Figs. 5, 6",
            f"mean height {fmt(*msem(sm_['h0'])[:2])} -> {fmt(*msem(sm_['h_final'])[:2])}, "
            f"minimum {fmt(*msem(sm_['hmin'][:, 0])[:2])} -> "
            f"{fmt(*msem(sm_['hmin_final'])[:2])}, surface {fmt(*msem(sm_['surf_final'])[:2])}; "
            f"runs reaching 0.9·surface {f:.0%}",
            bool(msem(sm_["hmin_final"] - sm_["hmin"][:, 0])[0] > 0.25 *
                 msem(sm_["surf_final"])[0]),
            "reproduced if the lowest large grain rises by more than a quarter of the surface "
            "height on average")
    return rows


def conventions_table(data: dict) -> str:
    lines = ["| sweep | variant | runs | surface height | final mean large h | rise of mean h | "
             "final min large h | rise of min h | limiting speed | t_end |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    any_rows = False
    for name in ("conventions", "conventions_more"):
        ds, m = data.get(name), data.get(name + "_m")
        if ds is None:
            continue
        any_rows = True
        import re
        # the label of a run is <variant>_s<seed> (its file name)
        variants = np.array([re.sub(r"_s\d+$", "", Path(str(p)).stem)
                             for p in ds["path"].to_numpy()])
        for v in dict.fromkeys(variants):
            idx = np.flatnonzero(variants == v)
            t_end = max(float(m["t"][np.isfinite(m["h"][i])].max()) for i in idx)
            lines.append(
                f"| {name} | {v} | {len(idx)} | {fmt(*msem(m['surf_final'][idx])[:2])} | "
                f"{fmt(*msem(m['h_final'][idx])[:2])} | {fmt(*msem(m['rise'][idx])[:2])} | "
                f"{fmt(*msem(m['hmin_final'][idx])[:2])} | "
                f"{fmt(*msem((m['hmin_final'] - m['hmin'][:, 0])[idx])[:2])} | "
                f"{fmt(*msem(m['v_final'][idx])[:2])} | {t_end:.4g} |")
    return ("\n".join(lines) + "\n") if any_rows else "_no conventions runs_\n"


def cost_table(out: Path) -> tuple[str, float]:
    lines = ["| sweep | runs | run wall time per run [s] (mean) | total [core-s] |",
             "|---|---|---|---|"]
    total = 0.0
    for name in SPECS:
        p = out / name / "sweep_status.json"
        if not p.exists():
            continue
        runs = json.loads(p.read_text())["runs"]
        walls = [r["wall_s"] for r in runs if r.get("wall_s") and r["status"] in
                 ("completed", "skipped")]
        linked = sum(r["status"] == "linked" for r in runs)
        s = float(np.sum(walls)) if walls else 0.0
        total += s
        lines.append(f"| {name} | {len(runs)} ({linked} shared) | "
                     f"{np.mean(walls) if walls else float('nan'):.1f} | {s:.0f} |")
    return "\n".join(lines) + "\n", total


def write_report(path: Path, data: dict, rows: list[dict], made: dict, out: Path,
                 run_info: dict | None, started: float):
    cost, core_s = cost_table(out)
    lines = [f"# Reproduction report: Hirshfeld & Rapaport (1997), {data['mode']} mode", "",
             f"Runs: `{out}`; figures: {', '.join(made[k] for k in sorted(made))}.", "",
             "Every number is a mean over the runs of an ensemble (± standard error of the "
             "mean over runs, n runs per group as given in the figures); every verdict is "
             "computed by the rule in the last column.", ""]
    if data["mode"] == "quick":
        lines += ["> **Quick mode**: small scenes (about 400 grains, L = 25) and short runs "
                  "(t = 20): the pipeline is exercised, the physics is not converged; the "
                  "verdicts below say nothing about the paper.", ""]
    lines += ["## The paper's claims", "",
              "| # | claim | figure | measured | verdict | rule |", "|---|---|---|---|---|---|"]
    for k, r in enumerate(rows, 1):
        lines.append(f"| {k} | {r['claim']} | {r['figures']} | {r['numbers']} | "
                     f"**{r['verdict']}** | {r['rule']} |")
    counts = {v: sum(r["verdict"] == v for r in rows) for v in
              ("reproduced", "not reproduced", "inconclusive")}
    lines += ["", "Summary: " + ", ".join(f"{n} {v}" for v, n in counts.items()), "",
              "## Conventions (issue item 5)", "",
              "β = 20; `sigma1` lengths are in units of σ_small (d_small = 2^(1/6)), the "
              "others in units of d_small; times in each variant's own unit.", "",
              conventions_table(data), "## Cost", "", cost,
              f"Sum of run wall times: {core_s:.0f} core-seconds "
              f"(≈ {core_s / 3600:.2f} h on one core, ≈ {core_s / 7200:.2f} h on 2 workers)."]
    if run_info:
        lines += ["", f"This call: sweeps {run_info['wall_s']:.0f} s wall on "
                      f"{run_info['workers']} workers ({run_info['counts']}); failed: "
                      f"{len(run_info['failed'])}"] + [f"- {f}" for f in run_info["failed"]]
    lines += ["", f"Report written in {time.perf_counter() - started:.0f} s "
                  f"({time.strftime('%Y-%m-%d %H:%M:%S')})."]
    for note in data.get("notes", []):
        lines.append(f"- note: {note}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    (path.with_suffix(".json")).write_text(json.dumps(rows, indent=1))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small scenes and short runs")
    p.add_argument("--runs", type=Path, help="run folder (default runs/paper or runs/quick)")
    p.add_argument("--figures", type=Path, default=ROOT / "figures")
    p.add_argument("--report", type=Path, default=None,
                   help="report path (default results/report.md, results/report_quick.md)")
    p.add_argument("--scheduler", help="dask scheduler address (default: a LocalCluster)")
    p.add_argument("--workers", type=int, help="LocalCluster workers (default: one per core)")
    p.add_argument("--no-run", action="store_true", help="use finished runs only")
    p.add_argument("--only", nargs="+", choices=list(SPECS), default=list(SPECS),
                   help="sweeps to run (all by default)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a scene value in every run (smoke "
                   "tests: e.g. --set protocol.steps=3000)")
    p.add_argument("--seeds", type=int, help="seeds per point, replacing the specs' counts")
    args = p.parse_args(argv)
    from sim.sweep_cli import parse_overrides
    extra = parse_overrides(args.overrides)
    mode = "quick" if args.quick else "full"
    out = args.runs or ROOT / "runs" / ("quick" if args.quick else "paper")
    report = args.report or ROOT / "results" / ("report_quick.md" if args.quick else
                                                "report.md")
    started = time.perf_counter()
    os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))
    run_info = None
    if not args.no_run:
        run_info = run_all(out, mode, args.scheduler, args.workers, args.only, extra,
                           args.seeds)
    data = analyse(out, mode)
    made = figures(out, args.figures, data)
    rows = claims(data)
    write_report(report, data, rows, made, out, run_info, started)
    print(f"reproduce_paper: {len(made)} figures in {args.figures}, report {report} "
          f"({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    return 0 if len(made) == 13 else 1


if __name__ == "__main__":
    sys.exit(main())
