"""The paper's claims as rules: each function measures one claim on a set of runs and says
whether the runs reproduce it.

Every function takes runs opened with `analysis.open_runs` (the ensemble a claim is about:
a sweep over β, runs with and without rotation, ...) and returns a `Claim`: the claim in
words, the figures it rests on, the numbers measured (as text and as a dict), the rule, and
the verdict the rule gives: `REPRODUCED`, `NOT_REPRODUCED` or `INCONCLUSIVE`. The numbers
come from `analysis.segregation`, `analysis.fits`, `analysis.profiles` and
`analysis.ensemble`; windows and thresholds from `analysis.windows` (its ``RULES`` text is
part of each rule), plus the few tolerances of the claims themselves, defined here.

Common ground of the rules:

- a group (one scene, one value of the parameter compared) needs at least
  `analysis.windows.MIN_RUNS` runs for a verdict; fewer give `INCONCLUSIVE`;
- "X exceeds Y" claims compare ensemble means: `REPRODUCED` beyond
  `analysis.windows.Z_DIFFERENCE` standard errors in the claimed direction,
  `NOT_REPRODUCED` beyond it in the other, else `INCONCLUSIVE`;
- "reached the surface", "rose", "steady", "the early rate" are the windows of
  `analysis.windows` (`RULES["reached"]`, `RULES["rise"]`, `RULES["steady"]`,
  `RULES["early"]`), per run; a fraction of runs is reported as k/n.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import fits, profiles, segregation, windows
from datasets import schema

TIME, RUN, GROUP = schema.TIME, schema.RUN, ens.GROUP

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
VERDICTS = (REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE)

#: The paper's surface height of the base case ("approximately 30 units") ...
PAPER_SURFACE = 30.0
#: ... matched when within this fraction of it.
SURFACE_TOLERANCE = 0.15
#: Fig. 12: the lowest occupied layer moves at less than this fraction of the top speed.
BASE_SPEED_FRACTION = 0.15
#: Figs. 5/6: the lowest large grain rises by more than this fraction of the surface height.
SNAPSHOT_RISE_FRACTION = 0.25
#: Fig. 9: the heights at equal speed are compared at these fractions of the rotating
#: case's final speed (all within its spin-up).
OVERLAP_LEVELS = (0.2, 0.4, 0.6, 0.8)
#: ... and heights closer than this [small-grain diameters] count as equal whatever their
#: errors (half a diameter: less than the bed dilates when it starts to flow).
OVERLAP_TOLERANCE = 0.5
#: Fig. 12/13: dilute layers at the top left out of the shear rates.
TOP_LAYERS_LEFT_OUT = 2
#: Fewest occupied layers a profile needs for its shape to be judged.
MIN_LAYERS = 6
#: Fig. 4: the sqrt law is judged on the groups with the largest values of β.
SQRT_LARGEST = 2


@dataclass
class Claim:
    """One claim of the paper measured on one set of runs."""

    key: str            # short identifier (stable: scripts may rely on it)
    claim: str          # the claim in words
    figures: str        # the figures it rests on
    verdict: str        # REPRODUCED, NOT_REPRODUCED or INCONCLUSIVE
    measured: str       # the numbers, in words
    rule: str           # the rule that gave the verdict
    numbers: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)


def _verdict(ok: bool | None) -> str:
    return {True: REPRODUCED, False: NOT_REPRODUCED, None: INCONCLUSIVE}[ok]


def _pm(v, e=None, digits: int = 3) -> str:
    if v is None or not np.isfinite(v):
        return "n/a"
    if e is None or not np.isfinite(e):
        return f"{v:.{digits}g}"
    return f"{v:.{digits}g} ± {e:.2g}"


def _f(v) -> float:
    return float(np.asarray(v).item())


# --- per-group tables ----------------------------------------------------------------------------


@dataclass
class Row:
    """One group of a comparison: the value compared, its label, mean, error, runs."""

    value: object
    label: str
    avg: float
    sem: float
    n: int        # runs with a finite value
    n_runs: int   # runs in the group


def per_group(da: xr.DataArray, by: str | None) -> list[Row]:
    """Mean and standard error over the runs of each group of a per-run quantity
    (`analysis.ensemble.over_runs`), sorted by the value of `by`."""
    res = ens.over_runs(da.compute(), by=by).compute()
    if GROUP not in res.dims:
        return [Row(None, "", _f(res["avg"]), _f(res["sem"]), int(res["n"]),
                    int(res["n_runs"]) if "n_runs" in res.coords else int(res["n"]))]
    name = res.attrs.get("grouped_by")
    values = res[name].to_numpy() if name else res[GROUP].to_numpy()
    return [Row(v.item() if hasattr(v, "item") else v, str(lab), float(a), float(s), int(n),
                int(nr))
            for v, lab, a, s, n, nr in zip(values, res[GROUP].to_numpy(), res["avg"].to_numpy(),
                                           res["sem"].to_numpy(), res["n"].to_numpy(),
                                           res["n_runs"].to_numpy())]


def _enough(rows: list[Row]) -> bool:
    return bool(rows) and all(r.n_runs >= windows.MIN_RUNS for r in rows)


def _short(row: Row, by: str | None) -> str:
    """The group's label as far as the compared value goes (``β = 20°``)."""
    if by is None or row.value is None:
        return row.label or "all runs"
    return row.label.split(", ")[0]


def _difference(a: Row, b: Row) -> tuple[float, float]:
    """b - a and its standard error (run-to-run errors in quadrature; NaN errors count as
    unknown)."""
    return b.avg - a.avg, math.hypot(a.sem, b.sem)


def _larger(a: Row, b: Row) -> bool | None:
    """True if b exceeds a significantly, False if it is significantly smaller, else None."""
    d, e = _difference(a, b)
    if not (np.isfinite(d) and np.isfinite(e)):
        return None
    if d > windows.Z_DIFFERENCE * e:
        return True
    if d < -windows.Z_DIFFERENCE * e:
        return False
    return None


# --- per-run measures -------------------------------------------------------------------------


def reached(runs: xr.Dataset, stat: str = "mean") -> xr.DataArray:
    """Per run: 1 if the large grains reached the surface (`RULES["reached"]`; the lowest
    one: `RULES["reached_lowest"]`), else 0."""
    fraction = windows.REACH_FRACTION if stat == "mean" else windows.REACH_FRACTION_LOWEST
    t = segregation.completion_time(runs, fraction=fraction, stat=stat)
    return t.notnull().astype(float).assign_attrs(rule=t.attrs["rule"])


def reach_time(runs: xr.Dataset) -> xr.DataArray:
    """Per run: the time the mean large-grain height first reaches `REACH_FRACTION` of the
    surface height (NaN: never)."""
    return segregation.completion_time(runs, fraction=windows.REACH_FRACTION)


def final(runs: xr.Dataset, var: str) -> xr.DataArray:
    """Per run: the steady-tail mean of a per-record variable (`RULES["steady_tail"]`)."""
    r = ens.as_runs(runs)
    return windows.tail_mean(ens.series(windows.after_tilt(r)[var]))


def early_rate(runs: xr.Dataset) -> xr.DataArray:
    """Per run: the early climb rate of the mean large-grain height (`RULES["early"]`),
    over the early window of all of `runs`."""
    r = ens.as_runs(runs)
    return _on_runs(fits.rise_rate(r, t_max=windows.early_end(r))["rate"], r)


def climb_straightness(runs: xr.Dataset) -> xr.DataArray:
    """Per run: R² of a straight climb from the tilt to the first arrival at the surface
    (`RULES["steady"]`)."""
    r = ens.as_runs(runs)
    return _on_runs(fits.rise_rate(r)["r2"], r)


def _on_runs(da: xr.DataArray, runs: xr.Dataset) -> xr.DataArray:
    """A per-run result with the run coordinates of `runs` (a merged per-run and per-group
    result renames the ones its groups share)."""
    da = da.drop_vars([c for c in da.coords if c != RUN])
    return da.assign_coords({c: runs[c] for c in ens.run_coords(runs)})


def _fraction_text(row: Row) -> str:
    k = int(round(row.avg * row.n)) if np.isfinite(row.avg) else 0
    return f"{k}/{row.n_runs}"


# --- Figs. 1-4 --------------------------------------------------------------------------------


def layer_height(runs: xr.Dataset) -> Claim:
    """The steady flowing layer is about 30 high (the base case; the paper's text)."""
    rows = per_group(final(runs, "surface_height"), None)
    row = rows[0] if len(rows) == 1 else None
    rule = (f"surface height: {windows.RULES['steady_tail']}, mean over the runs; reproduced "
            f"if within {SURFACE_TOLERANCE:.0%} of {PAPER_SURFACE:g}")
    ok = None
    if row is not None and row.n_runs >= windows.MIN_RUNS and np.isfinite(row.avg):
        ok = bool(abs(row.avg - PAPER_SURFACE) <= SURFACE_TOLERANCE * PAPER_SURFACE)
    measured = (f"surface height {_pm(row.avg, row.sem)} (n = {row.n_runs})" if row else
                "the runs hold several scenes: " + "; ".join(
                    f"{r.label}: {_pm(r.avg, r.sem)}" for r in rows))
    return Claim("layer_height", "The steady flowing layer is about 30 high", "text",
                 _verdict(ok), measured, rule,
                 {"surface": row.avg if row else None, "surface_se": row.sem if row else None})


def rise_to_surface(runs: xr.Dataset, by: str = "beta") -> Claim:
    """Large grains rise to (close to) the surface for all but the smallest β (Figs. 1, 2)."""
    got = per_group(reached(runs), by)
    rel = per_group(final(runs, "mean_height_large") / final(runs, "surface_height"), by)
    ok = None
    if len(got) >= 2 and _enough(got):
        ok = all(r.avg >= 0.5 for r in got[1:])
    t_end = _f(windows.last_time(ens.as_runs(runs)["mean_vx"]).min())
    measured = "; ".join(f"{_short(g, by)}: {_fraction_text(g)} runs reached, final "
                         f"h/surface {_pm(r.avg, r.sem)}" for g, r in zip(got, rel))
    return Claim(
        "rise_to_surface", "Large grains rise to (close to) the surface for all but the "
        "smallest β", "Figs. 1, 2", _verdict(ok), measured,
        f"reproduced if, for every β above the smallest, at least half the runs reach the "
        f"surface within the run (t ≤ {t_end:.4g}); reached: {windows.RULES['reached']}",
        {"fraction_reached": {str(g.value): g.avg for g in got},
         "final_relative_height": {str(r.value): r.avg for r in rel}})


def smallest_unfinished(runs: xr.Dataset, by: str = "beta") -> Claim:
    """... while the smallest β does not finish segregating (Fig. 1)."""
    got = per_group(reached(runs), by)
    ok = None
    if len(got) >= 2 and _enough(got):
        larger_do = all(r.avg >= 0.5 for r in got[1:])
        if larger_do:
            ok = bool(got[0].avg < 0.5)
    measured = "; ".join(f"{_short(g, by)}: {_fraction_text(g)} reached" for g in got)
    return Claim(
        "smallest_unfinished", "… while the smallest β does not finish segregating", "Fig. 1",
        _verdict(ok), measured,
        "reproduced if fewer than half the runs at the smallest β reach the surface while "
        "at least half do at every larger β; inconclusive when the larger β do not; reached: "
        + windows.RULES["reached"], {"fraction_reached": {str(g.value): g.avg for g in got}})


def lowest_reaches_top(runs: xr.Dataset) -> Claim:
    """All large grains, the lowest too, eventually climb to the top (Fig. 2; one scene)."""
    got = per_group(reached(runs, "min"), None)
    low = per_group(final(runs, "min_height_large") / final(runs, "surface_height"), None)
    ok = None
    if len(got) == 1 and _enough(got):
        ok = bool(got[0].avg >= 0.5)
    g = got[0]
    measured = (f"{_fraction_text(g)} runs: lowest large grain reached the top; final "
                f"minimum height / surface {_pm(low[0].avg, low[0].sem)}")
    return Claim(
        "lowest_reaches_top", "All large grains, the lowest too, climb to (close to) the "
        "surface", "Fig. 2", _verdict(ok), measured,
        f"reproduced if in at least half the runs {windows.RULES['reached_lowest']} within "
        f"the run", {"fraction_reached": g.avg, "final_min_relative": low[0].avg})


def faster_for_larger(runs: xr.Dataset, by: str = "beta", *, key: str = "faster_for_larger",
                      claim: str = "Segregation is faster for larger β",
                      figures: str = "Figs. 1, 4") -> Claim:
    """The early climb rate grows with the parameter `by` (β: Figs. 1, 4; D: Fig. 11)."""
    rows = per_group(early_rate(runs), by)
    ok = None
    if len(rows) >= 2 and _enough(rows):
        steps = [_larger(a, b) for a, b in zip(rows, rows[1:])]
        overall = _larger(rows[0], rows[-1])
        if overall is False or any(s is False for s in steps):
            ok = False
        elif overall is True:
            ok = True
    t_early = windows.early_end(ens.as_runs(runs))
    measured = "early climb rate dh/dt: " + ", ".join(
        f"{_short(r, by)}: {_pm(r.avg, r.sem)}" for r in rows)
    return Claim(
        key, claim, figures, _verdict(ok), measured,
        f"early rate: slope of the mean large-grain height against time, "
        f"{windows.RULES['early']} (here t ≤ {t_early:.4g}); reproduced if the rate at the "
        f"largest value exceeds the smallest's and no step to a larger value lowers it, "
        f"each judged as: {windows.RULES['difference']}; not reproduced if the rate falls "
        f"significantly anywhere", {"rate": {str(r.value): r.avg for r in rows},
                                    "rate_se": {str(r.value): r.sem for r in rows}})


def saturates_first(runs: xr.Dataset, by: str = "beta") -> Claim:
    """The flow speed saturates well before segregation completes (Figs. 1, 3)."""
    r = ens.as_runs(runs)
    spin = per_group(windows.spinup_end(r), by)
    reach = per_group(reach_time(r), by)
    got = per_group(reached(r), by)
    vfin = per_group(final(r, "mean_vx"), by)
    done = [(s, t) for s, t, g in zip(spin, reach, got) if g.avg >= 0.5]
    ok = None
    if _enough(got) and done:
        ok = all(s.avg < 0.5 * t.avg for s, t in done)
    measured = "; ".join(f"{_short(s, by)}: limiting speed {_pm(v.avg, v.sem)}, speed "
                         f"saturated at t = {_pm(s.avg, s.sem)}, surface reached at t = "
                         f"{_pm(t.avg, t.sem)} ({_fraction_text(g)})"
                         for s, t, g, v in zip(spin, reach, got, vfin))
    return Claim(
        "saturates_first", "The flow speed saturates well before segregation completes",
        "Figs. 1, 3", _verdict(ok), measured,
        f"saturated: {windows.RULES['spinup']}; limiting speed: mean over the steady tail; "
        f"reproduced if the mean saturation time is below half the mean time of reaching "
        f"the surface (over the runs that reach it) for every β where at least half the runs "
        f"reach it; inconclusive if none does",
        {"t_spinup": {str(s.value): s.avg for s in spin},
         "t_reached": {str(t.value): t.avg for t in reach}})


def sqrt_law(runs: xr.Dataset, by: str = "beta", *, n_boot: int = 300, seed: int = 0
             ) -> Claim:
    """h = alpha sqrt(x) describes the rise at large β (Fig. 4; the paper: "not a
    particularly convincing result")."""
    pw = fits.power_law(runs, by=by, n_boot=n_boot, seed=seed).compute()
    sq = fits.sqrt_law(runs, by=by, n_boot=n_boot, seed=seed).compute()
    words = fits.verdict(pw)
    labels = [str(v) for v in np.atleast_1d(pw[GROUP].to_numpy())] if GROUP in pw.dims \
        else [""]
    name = pw.attrs.get("grouped_by")
    values = np.atleast_1d(pw[name].to_numpy()) if name else np.zeros(1)
    gv = np.atleast_1d(words["group_verdict"].to_numpy())
    order = np.argsort(values)
    top = order[-SQRT_LARGEST:]
    judged = [str(gv[i]) for i in top]
    n_runs = np.atleast_1d(pw["n_runs"].to_numpy()) if "n_runs" in pw.coords else np.ones(1)
    ok = None
    if np.all(n_runs[top] >= windows.MIN_RUNS):
        if any(v == fits.REJECTED for v in judged):
            ok = False
        elif all(v == fits.CONSISTENT for v in judged):
            ok = True
    flat = (lambda ds, v: np.atleast_1d(ds[v].to_numpy()))  # noqa: E731
    parts = []
    for i in order:
        parts.append(f"{labels[i].split(', ')[0] or 'all'}: α = "
                     f"{_pm(flat(sq, 'alpha_pooled')[i], flat(sq, 'alpha_pooled_se')[i])}, b = "
                     f"{_pm(flat(pw, 'b_pooled')[i], flat(pw, 'b_pooled_se')[i])} "
                     f"({int(flat(pw, 'n_rose')[i])} of {int(n_runs[i])} rose): {gv[i]}")
    return Claim(
        "sqrt_law", "h = α √x describes the rise at large β (the paper: 'not a particularly "
        "convincing result')", "Fig. 4", _verdict(ok), "; ".join(parts),
        f"fits to the rise of the mean large-grain height against the mean downstream "
        f"distance, pooled over the runs that rose ({pw.attrs.get('fit_range')}); verdict per "
        f"group: {windows.RULES['sqrt_verdict']}; reproduced if the {SQRT_LARGEST} largest β "
        f"are all consistent with the sqrt law, not reproduced if one rejects it, else "
        f"inconclusive",
        {"b": {labels[i]: float(flat(pw, "b_pooled")[i]) for i in order},
         "verdict": {labels[i]: str(gv[i]) for i in order}})


# --- Figs. 5/6 --------------------------------------------------------------------------------


def snapshots_rise(runs: xr.Dataset) -> Claim:
    """Large grains starting at the base have all risen later in the run, some to the top
    (Figs. 5, 6)."""
    test = segregation.rise_test(runs, "min").compute()
    rise = per_group(test["rise"], None)
    rose = per_group(test["rose"].astype(float), None)
    surf = per_group(final(runs, "surface_height"), None)
    top = per_group(reached(runs), None)
    ok = None
    if _enough(rise):
        ok = bool(rise[0].avg > SNAPSHOT_RISE_FRACTION * surf[0].avg and rose[0].avg >= 0.5)
    measured = (f"rise of the lowest large grain {_pm(rise[0].avg, rise[0].sem)} (it rose "
                f"significantly in {_fraction_text(rose[0])} runs), surface height "
                f"{_pm(surf[0].avg, surf[0].sem)}; mean height reached the surface in "
                f"{_fraction_text(top[0])}")
    return Claim(
        "snapshots_rise", "Large grains starting at the base have all risen later in the run "
        "(some to the top)", "Figs. 5, 6", _verdict(ok), measured,
        f"reproduced if the lowest large grain rises by more than {SNAPSHOT_RISE_FRACTION:g} "
        f"of the surface height on average and rose significantly in at least half the runs "
        f"(rise: {windows.RULES['rise']}, for the minimum height)",
        {"min_rise": rise[0].avg, "surface": surf[0].avg})


# --- Figs. 7-9: rotation ----------------------------------------------------------------------


def _two(rows: list[Row]) -> tuple[Row | None, Row | None]:
    """(without, with) rotation from rows grouped by rotation."""
    off = [r for r in rows if not bool(r.value)]
    on = [r for r in rows if bool(r.value)]
    return (off[0] if len(off) == 1 else None), (on[0] if len(on) == 1 else None)


def norotation_completes(runs: xr.Dataset, by: str = "rotation") -> Claim:
    """Without rotation segregation still completes (Fig. 7)."""
    off, on = _two(per_group(reached(runs), by))
    ok = None
    if off and on and _enough([off, on]):
        if off.avg >= 0.5:
            ok = True
        elif on.avg >= 0.5:
            ok = False
    measured = (f"reached the surface: without rotation {_fraction_text(off) if off else 'n/a'}"
                f", with rotation {_fraction_text(on) if on else 'n/a'}")
    return Claim(
        "norotation_completes", "Without rotation segregation still completes", "Fig. 7",
        _verdict(ok), measured,
        "reproduced if at least half the runs without rotation reach the surface; not "
        "reproduced if they do not while the runs with rotation do; inconclusive if neither "
        "does; reached: " + windows.RULES["reached"],
        {"without": off.avg if off else None, "with": on.avg if on else None})


def norotation_faster_rise(runs: xr.Dataset, by: str = "rotation") -> Claim:
    """At first sight segregation is even faster without rotation (Fig. 7)."""
    off, on = _two(per_group(early_rate(runs), by))
    ok = _larger(on, off) if off and on and _enough([off, on]) else None
    measured = (f"early climb rate without rotation {_pm(off.avg, off.sem) if off else 'n/a'}"
                f", with {_pm(on.avg, on.sem) if on else 'n/a'}")
    return Claim(
        "norotation_faster_rise", "At first sight segregation is faster without rotation",
        "Fig. 7", _verdict(ok), measured,
        f"early rate: {windows.RULES['early']}; reproduced if the rate without rotation "
        f"exceeds the rate with it, not reproduced if it is smaller "
        f"({windows.RULES['difference']})",
        {"without": off.avg if off else None, "with": on.avg if on else None})


def norotation_faster_flow(runs: xr.Dataset, by: str = "rotation") -> Claim:
    """Without rotation the final flow speed is substantially higher (Fig. 8)."""
    off, on = _two(per_group(final(runs, "mean_vx"), by))
    ok = _larger(on, off) if off and on and _enough([off, on]) else None
    ratio = off.avg / on.avg if off and on and on.avg else math.nan
    measured = (f"limiting speed with rotation {_pm(on.avg, on.sem) if on else 'n/a'}, without "
                f"{_pm(off.avg, off.sem) if off else 'n/a'} (ratio {_pm(ratio)})")
    return Claim(
        "norotation_faster_flow", "Without rotation the flow is substantially faster",
        "Fig. 8", _verdict(ok), measured,
        f"limiting speed: mean flow speed over the steady tail; reproduced if the speed "
        f"without rotation exceeds the speed with it ({windows.RULES['difference']}), not "
        f"reproduced if it is smaller", {"without": off.avg if off else None,
                                         "with": on.avg if on else None, "ratio": ratio})


def _height_at_speed(runs: xr.Dataset, levels: np.ndarray) -> xr.DataArray:
    """Per run and level: the mean large-grain height at the first record where the flow
    speed reaches the level (NaN: never)."""
    r = ens.as_runs(runs)
    win = windows.after_tilt(r)
    v, h = ens.series(win["mean_vx"]), ens.series(win["mean_height_large"])
    lev = xr.DataArray(levels, dims="level")
    first = ens.first_finite_time(v >= lev)
    return h.where(h[TIME] == first).max(TIME)


def fig9_overlap(runs: xr.Dataset, by: str = "rotation") -> Claim:
    """The speed-height curves with and without rotation overlap until the rotating case
    reaches its final speed (Fig. 9)."""
    r = ens.as_runs(runs)
    found = ens.groups(r, by)
    name = ens.resolve_param(r, by)
    off = [g for g in found if not bool(g.value)]
    on = [g for g in found if bool(g.value)]
    claim = ("Speed against large-grain height: the curves with and without rotation "
             "overlap until the rotating case reaches its final speed")
    rule = (f"at the speeds {', '.join(f'{f:g}' for f in OVERLAP_LEVELS)} x the final speed "
            f"with rotation (within its spin-up), the mean large-grain height at the first "
            f"record reaching that speed, with against without rotation: reproduced if they "
            f"agree at every level (within {OVERLAP_TOLERANCE:g} d, or within the "
            f"significance of: {windows.RULES['difference']}) and the limiting speed without "
            f"rotation then exceeds the one with it significantly; not reproduced if the "
            f"heights differ at a level or the speeds do not separate")
    if len(off) != 1 or len(on) != 1 or min(off[0].index.size, on[0].index.size) < \
            windows.MIN_RUNS:
        return Claim("fig9_overlap", claim, "Fig. 9", INCONCLUSIVE,
                     f"groups by {name}: " + ", ".join(f"{g.label} ({g.index.size})"
                                                      for g in found), rule)
    v_on = final(r.isel({RUN: on[0].index}), "mean_vx")
    levels = np.asarray(OVERLAP_LEVELS) * float(v_on.mean())
    rows = {}
    for side, g in (("off", off[0]), ("on", on[0])):
        h = _height_at_speed(r.isel({RUN: g.index}), levels).compute()
        stats = ens.mean_and_sem(h, RUN)
        rows[side] = [Row(f, side, float(stats["avg"][k]), float(stats["sem"][k]),
                          int(stats["n"][k]), g.index.size)
                      for k, f in enumerate(OVERLAP_LEVELS)]
    agree = []
    for a, b in zip(rows["on"], rows["off"]):
        d, e = _difference(a, b)
        agree.append(bool(np.isfinite(d) and abs(d) <= max(
            OVERLAP_TOLERANCE, windows.Z_DIFFERENCE * e if np.isfinite(e) else 0.0)))
    speeds = per_group(final(r, "mean_vx"), by)
    s_off, s_on = _two(speeds)
    separate = _larger(s_on, s_off) if s_off and s_on else None
    ok = bool(all(agree) and separate is True)
    measured = ("height at equal speed (with / without rotation): " + "; ".join(
        f"{a.value:g} v_final: {_pm(a.avg, a.sem)} / {_pm(b.avg, b.sem)}"
        for a, b in zip(rows["on"], rows["off"])) + f"; limiting speeds {_pm(s_on.avg, s_on.sem)}"
        f" / {_pm(s_off.avg, s_off.sem)}")
    return Claim("fig9_overlap", claim, "Fig. 9", _verdict(ok), measured, rule,
                 {"height_with": [a.avg for a in rows["on"]],
                  "height_without": [b.avg for b in rows["off"]], "agree": agree,
                  "separate": separate})


# --- Fig. 10: polydisperse small grains --------------------------------------------------------


def _mono_poly(rows: list[Row]) -> tuple[Row | None, Row | None]:
    mono = [r for r in rows if r.value is not None and float(r.value) >= 1.0]
    poly = [r for r in rows if r.value is not None and float(r.value) < 1.0]
    return (mono[0] if len(mono) == 1 else None), (poly[0] if len(poly) == 1 else None)


def polydisperse_faster(runs: xr.Dataset, by: str = "d_small_min") -> Claim:
    """Polydisperse small grains segregate slightly faster (Fig. 10, initial gradients)."""
    mono, poly = _mono_poly(per_group(early_rate(runs), by))
    ok = _larger(mono, poly) if mono and poly and _enough([mono, poly]) else None
    measured = (f"early climb rate monodisperse {_pm(mono.avg, mono.sem) if mono else 'n/a'}, "
                f"polydisperse {_pm(poly.avg, poly.sem) if poly else 'n/a'}")
    return Claim(
        "polydisperse_faster", "Polydisperse small grains segregate slightly faster",
        "Fig. 10", _verdict(ok), measured,
        f"early rate ('the initial gradients'): {windows.RULES['early']}; reproduced if the "
        f"polydisperse rate exceeds the monodisperse one, not reproduced if it is smaller "
        f"({windows.RULES['difference']}), else inconclusive",
        {"mono": mono.avg if mono else None, "poly": poly.avg if poly else None})


def polydisperse_lower_surface(runs: xr.Dataset, by: str = "d_small_min") -> Claim:
    """The surface is lower with polydisperse small grains (smaller mean size; Fig. 10)."""
    mono, poly = _mono_poly(per_group(final(runs, "surface_height"), by))
    smaller = _larger(poly, mono) if mono and poly and _enough([mono, poly]) else None
    measured = (f"surface height monodisperse {_pm(mono.avg, mono.sem) if mono else 'n/a'}, "
                f"polydisperse {_pm(poly.avg, poly.sem) if poly else 'n/a'}")
    return Claim(
        "polydisperse_lower_surface", "With polydisperse small grains the surface is lower",
        "Fig. 10", _verdict(smaller), measured,
        f"surface height: mean over the steady tail; reproduced if the polydisperse surface "
        f"is lower ({windows.RULES['difference']}), not reproduced if higher",
        {"mono": mono.avg if mono else None, "poly": poly.avg if poly else None})


# --- Fig. 11: a single large grain -------------------------------------------------------------


def single_grain_steady(runs: xr.Dataset, by: str = "D") -> Claim:
    """A single large grain's climb turns from fluctuating to steady between D = 2 and 3
    (Fig. 11)."""
    rows = per_group(climb_straightness(runs), by)
    steady = {float(r.value): bool(np.isfinite(r.avg) and r.avg >= windows.STEADY_R2)
              for r in rows}
    ok = None
    if _enough(rows) and 2.0 in steady and 3.0 in steady:
        ok = bool(not steady[2.0] and all(s for d, s in steady.items() if d >= 3.0))
    first = next((d for d in sorted(steady) if steady[d]), None)
    measured = "; ".join(f"{_short(r, by)}: R² of a straight climb {_pm(r.avg, r.sem)}"
                         for r in rows) + f"; first steady D: {first if first else 'none'}"
    return Claim(
        "single_grain_steady", "A single large grain's climb turns from fluctuating to steady "
        "between D = 2 and 3", "Fig. 11", _verdict(ok), measured,
        f"steady: {windows.RULES['steady']}, mean over the runs; reproduced if D = 2 is not "
        f"steady and D = 3 and every larger D are; inconclusive without runs at D = 2 and 3",
        {"r2": {str(r.value): r.avg for r in rows}, "first_steady": first})


def single_grain_faster(runs: xr.Dataset, by: str = "D") -> Claim:
    """The single grain climbs faster for larger D (Fig. 11)."""
    return faster_for_larger(runs, by, key="single_grain_faster",
                             claim="A single large grain climbs faster for larger D",
                             figures="Fig. 11")


# --- Figs. 12, 13: profiles ----------------------------------------------------------------------


def _occupied(sub: xr.Dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = sub["layer"].to_numpy().astype(float)
    m, s = sub["avg"].to_numpy(), sub["sem"].to_numpy()
    ok = np.isfinite(m) & (sub["count"].to_numpy() >= 1.0)
    return z[ok], m[ok], s[ok]


def velocity_profile_shape(runs: xr.Dataset, by: str = "beta") -> Claim:
    """Flow speed near zero at the base; the shear rate falls with height (Fig. 12)."""
    res = profiles.velocity_profile(runs, by=by, skip_spinup=True).compute()
    oks, parts, nums = [], [], {}
    for label, n, sub in ens.group_rows(res):
        z, v, e = _occupied(sub)
        if z.size < MIN_LAYERS or n < windows.MIN_RUNS:
            oks.append(None)
            parts.append(f"{label.split(', ')[0]}: too few layers or runs")
            continue
        z, v, e = z[:-TOP_LAYERS_LEFT_OUT], v[:-TOP_LAYERS_LEFT_OUT], e[:-TOP_LAYERS_LEFT_OUT]
        k = z.size // 2
        lo = (v[k] - v[0]) / (z[k] - z[0])
        hi = (v[-1] - v[k]) / (z[-1] - z[k])
        lo_e = math.hypot(e[k], e[0]) / (z[k] - z[0])
        hi_e = math.hypot(e[-1], e[k]) / (z[-1] - z[k])
        base = v[0] / np.nanmax(v)
        falls = _larger(Row(None, "", hi, hi_e, n, n), Row(None, "", lo, lo_e, n, n))
        oks.append(bool(base < BASE_SPEED_FRACTION and falls is True))
        parts.append(f"{label.split(', ')[0]}: v(lowest layer)/v(top) {base:.3g}, shear rate "
                     f"lower half {_pm(lo, lo_e)}, upper half {_pm(hi, hi_e)}")
        nums[label] = {"base_fraction": float(base), "shear_lower": float(lo),
                       "shear_upper": float(hi)}
    ok = None if not oks or any(o is None for o in oks) else all(oks)
    return Claim(
        "velocity_profile_shape", "Flow speed near zero at the base; the shear rate falls "
        "with height", "Fig. 12", _verdict(ok), "; ".join(parts),
        f"profile after the spin-up ({windows.RULES['spinup']}), occupied layers, the top "
        f"{TOP_LAYERS_LEFT_OUT} left out; reproduced if for every β the lowest layer moves at "
        f"less than {BASE_SPEED_FRACTION:.0%} of the top speed and the mean shear rate of "
        f"the lower half exceeds that of the upper half ({windows.RULES['difference']})",
        nums)


def spin_profile_shape(runs: xr.Dataset, by: str = "beta") -> Claim:
    """Angular velocity large near the base, drops, and rises again at the surface
    (Fig. 13)."""
    claim = "Angular velocity large near the base, drops, rises again at the surface"
    rule = (f"profile of -ω (clockwise rolling positive) after the spin-up, occupied layers; "
            f"reproduced if for every β the mean of the two lowest layers and the larger of "
            f"the two top layers both exceed the mean of the middle third of the layers by "
            f"more than {windows.Z_DIFFERENCE:g} x the largest layer error")
    if "omega_layer" not in runs:
        return Claim("spin_profile_shape", claim, "Fig. 13", INCONCLUSIVE,
                     "the runs hold no angular velocity (no rotation)", rule)
    res = profiles.spin_profile(runs, by=by, skip_spinup=True).compute()
    oks, parts, nums = [], [], {}
    for label, n, sub in ens.group_rows(res):
        z, w, e = _occupied(sub)
        if z.size < MIN_LAYERS or n < windows.MIN_RUNS:
            oks.append(None)
            parts.append(f"{label.split(', ')[0]}: too few layers or runs")
            continue
        w = -w
        base, top = float(w[:2].mean()), float(w[-2:].max())
        third = z.size // 3
        mid = float(w[third:z.size - third].mean())
        err = float(np.nanmax(e)) if np.isfinite(e).any() else math.nan
        ok = bool(np.isfinite(err) and base > mid + windows.Z_DIFFERENCE * err
                  and top > mid + windows.Z_DIFFERENCE * err)
        oks.append(ok)
        parts.append(f"{label.split(', ')[0]}: -ω lowest layers {base:.3g}, middle third "
                     f"{mid:.3g}, top {top:.3g} (largest layer error {err:.2g})")
        nums[label] = {"base": base, "middle": mid, "top": top, "error": err}
    ok = None if not oks or any(o is None for o in oks) else all(oks)
    return Claim("spin_profile_shape", claim, "Fig. 13", _verdict(ok), "; ".join(parts), rule,
                 nums)


#: The claims on each kind of ensemble, in the order of the paper.
ON_BETA_SWEEP = (rise_to_surface, smallest_unfinished, faster_for_larger,
                 saturates_first, sqrt_law, velocity_profile_shape, spin_profile_shape)
ON_BASE_SLOPE = (layer_height, lowest_reaches_top)
ON_SNAPSHOTS = (snapshots_rise,)
ON_ROTATION = (norotation_completes, norotation_faster_rise, norotation_faster_flow,
               fig9_overlap)
ON_POLYDISPERSE = (polydisperse_faster, polydisperse_lower_surface)
ON_SINGLE = (single_grain_steady, single_grain_faster)
