#!/usr/bin/env python
"""Which ingredient sets the onset slope: run sweeps/onset.toml, bracket each ingredient's
onset, and write the table, the figure and the findings.

    python scripts/onset_study.py                            # runs/onset_study, results/onset/
    python scripts/onset_study.py --out docs/reproduction    # the committed study
    python scripts/onset_study.py --no-run                   # from finished runs only

The base case (monodisperse small grains, the paper's parameters) and one ingredient
changed at a time run at beta = 20, 22, 24 with 2 seeds (`sweeps/onset.toml`). Then, in up
to `--rounds` more rounds: where the seeds of a point disagree (some rose, some did not)
two more seeds run there; where an ingredient's large grains rise at no slope tested, the
next two slopes up (2 and 4 degrees steeper) run, and where they rise at the smallest, the
next one down. If the polydisperse small grains move the onset (or the rise at a common
slope, beyond 2 standard errors), `sweeps/onset_polydispersity.toml` separates the size
ratio from the broken layering the same way. The decisions and every number come from
`analysis.onset` (rules printed in the output); the script only orchestrates.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "sweeps"
sys.path.insert(0, str(Path(__file__).resolve().parent))

#: The main spec and the polydispersity split, run when polydispersity matters.
MAIN, POLY = "onset.toml", "onset_polydispersity.toml"
#: The slope at which the paper's base case is judged (its Figs. 2, 7-10).
PAPER_BETA = 20.0
#: Seeds a point gets when its first seeds disagree.
MORE_SEEDS = 4
#: The steepest and the shallowest slope the bracket may be extended to.
BETA_MAX, BETA_MIN = 28.0, 16.0
STEP = 2.0


def variant_files(out: Path, sweep: str, variant: str) -> list[str]:
    return sorted(str(p) for p in (out / sweep).glob(f"{variant}_beta_deg*_s*.nc"))


def open_files(files):
    from reproduce_paper import open_completed  # scripts/ is on sys.path (above)

    return open_completed(files)


def ingredient_of(out: Path, sweep: str, variant: str):
    """The points of one variant alone (`analysis.onset.onset_table` on its runs)."""
    from analysis import onset

    ds = open_files(variant_files(out, sweep, variant))
    if ds is None:
        return None
    try:
        return onset.onset_table(ds)[0]
    finally:
        ds.close()


def additions(ing) -> list[tuple[list[float], list[int]]]:
    """What to run next for one variant: [(slopes, seeds)]."""
    todo = []
    for p in ing.points:
        if 0 < p.n_rose < p.n_runs and p.n_runs < MORE_SEEDS:
            todo.append(([p.beta], list(range(p.n_runs + 1, MORE_SEEDS + 1))))
    betas = sorted(ing.betas)
    if ing.onset is None and betas[-1] < BETA_MAX:
        todo.append(([b for b in (betas[-1] + STEP, betas[-1] + 2 * STEP) if b <= BETA_MAX],
                     [1, 2]))
    elif ing.onset == betas[0] and betas[0] > BETA_MIN:
        todo.append(([betas[0] - STEP], [1, 2]))
    return todo


def spec_for(data: dict, variant: dict, betas: list[float], seeds: list[int]) -> dict:
    out = {k: v for k, v in data.items() if k != "quick"}
    out.update(variants=[variant], grid={"protocol": {"beta_deg": betas}}, seeds=seeds)
    if "quick" in data:
        quick = {k: v for k, v in data["quick"].items() if k not in ("grid", "seeds")}
        out["quick"] = quick
    return out


def run_round(sweeps, out: Path, scheduler, workers, cost: list, stage: str):
    from sim.sweep import run_sweeps

    if not sweeps:
        return
    rep = run_sweeps(sweeps, scheduler=scheduler, n_workers=workers, progress=True,
                     out_root=out)
    done = [o for o in rep.outcomes if o.status == "completed"]
    row = {"stage": stage, "wall_s": rep.wall_s, "workers": rep.n_workers,
           "computed": sum(getattr(o.run, "role", "run") != "pile" for o in done),
           "piles": sum(getattr(o.run, "role", "run") == "pile" for o in done),
           "core_s": float(sum(o.wall_s for o in done if o.wall_s == o.wall_s)),
           "steps": int(sum(o.run.steps_computed() for o in done)),
           "failed": [f"{o.run.label}: {(o.reason or '?').splitlines()[-1]}"
                      for o in rep.failed],
           "date": time.strftime("%Y-%m-%d %H:%M")}
    cost.append(row)
    log_cost(out, row)


#: Every stage that computed runs into a run folder, in the order they ran: the cost of the
#: runs there, for a later call that only reads them (`--no-run`).
COST_LOG = "onset_cost.json"


def log_cost(out: Path, row: dict) -> None:
    from reproduce_paper import log_cost as append  # the one log format of both scripts

    append(out, [row], COST_LOG)


def logged_cost(out: Path) -> list[dict]:
    from reproduce_paper import logged_cost as read

    return read(out, COST_LOG)


def study(spec_name: str, out: Path, mode: str, variants: list[str] | None, rounds: int,
          scheduler, workers, cost: list, run: bool):
    """Run one spec and its follow-up rounds; returns the spec's variant names."""
    from sim.sweep import load_spec_data, load_sweep

    data = load_spec_data(SWEEPS / spec_name)
    vs = [v for v in data["variants"] if variants is None or v["name"] in variants]
    data = {**data, "variants": vs}
    sweep = load_sweep(data, out, mode=mode, base_dir=SWEEPS)
    if run:
        run_round([sweep], out, scheduler, workers, cost, f"{data['name']}: first round")
    for k in range(rounds):
        extra = []
        for v in vs:
            ing = ingredient_of(out, data["name"], v["name"])
            if ing is None:
                continue
            for betas, seeds in additions(ing):
                extra.append(load_sweep(spec_for(data, v, betas, seeds), out, mode=mode,
                                        base_dir=SWEEPS))
        if not extra or not run:
            break
        run_round(extra, out, scheduler, workers, cost, f"{data['name']}: round {k + 2} "
                                                        f"({len(extra)} additions)")
    return data["name"], [v["name"] for v in vs]


def polydispersity_matters(table) -> tuple[bool, str]:
    """Whether the polydisperse small grains move the onset, or the rise at a common slope
    by more than `analysis.windows.Z_DIFFERENCE` standard errors."""
    import math

    from analysis import windows

    base = next((i for i in table if i.name == "base case"), None)
    poly = next((i for i in table if i.params and set(i.params) == {"d_small_min"}), None)
    if base is None or poly is None:
        return False, "no polydisperse runs"
    if base.onset != poly.onset:
        return True, f"onset {poly.onset_text} against {base.onset_text}"
    for p in poly.points:
        q = base.at(p.beta)
        if q is None:
            continue
        e = math.hypot(p.rise_se, q.rise_se)
        if math.isfinite(e) and abs(p.rise - q.rise) > windows.Z_DIFFERENCE * e:
            return True, (f"rise at β = {p.beta:g}: {p.rise:.3g} ± {p.rise_se:.2g} against "
                          f"{q.rise:.3g} ± {q.rise_se:.2g}")
    return False, "same onset and no rise differs by more than 2 standard errors"


# ---------------------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------------------

def _pm(v, e, digits=3):
    import math

    if not math.isfinite(v):
        return "n/a"
    return f"{v:.{digits}g} ± {e:.2g}" if math.isfinite(e) else f"{v:.{digits}g}"


def table_lines(table, betas) -> list[str]:
    head = ("| ingredient | onset slope | " + " | ".join(f"rose at {b:g}°" for b in betas)
            + f" | rise at {PAPER_BETA:g}° [d] | climb rate at {PAPER_BETA:g}° [d/t] | "
              f"surface at {PAPER_BETA:g}° [d] | layering at {PAPER_BETA:g}° |")
    lines = [head, "|---|---|" + "---|" * len(betas) + "---|---|---|---|"]
    for ing in table:
        cells = []
        for b in betas:
            p = ing.at(b)
            cells.append(f"{p.n_rose}/{p.n_runs}" if p else "")
        p = ing.at(PAPER_BETA)
        tail = [_pm(p.rise, p.rise_se), _pm(p.rate, p.rate_se, 2), _pm(p.surface, p.surface_se),
                _pm(p.layering, p.layering_se, 2)] if p else ["", "", "", ""]
        lines.append(f"| {ing.name} | {ing.onset_text} | " + " | ".join(cells) + " | "
                     + " | ".join(tail) + " |")
    return lines


def findings(table, corr: dict, poly_matters: bool, poly_note: str, split_table) -> list[str]:
    from analysis import claims, onset

    base = next(i for i in table if i.name == "base case")
    lines = [f"- Base case (monodisperse small grains, the paper's parameters): onset "
             f"{base.onset_text}."]
    lower = [i for i in table if i is not base and i.onset is not None and
             (base.onset is None or i.onset < base.onset)]
    higher = [i for i in table if i is not base and base.onset is not None and
              (i.onset is None or i.onset > base.onset)]
    same = [i for i in table if i is not base and i not in lower and i not in higher]
    lines.append("- Onset lower than the base case's: "
                 + (", ".join(f"{i.name} ({i.onset_text})" for i in lower) or "none") + ".")
    lines.append("- Onset higher: " + (", ".join(f"{i.name} ({i.onset_text})"
                                                for i in higher) or "none") + ".")
    lines.append("- Onset unchanged: " + (", ".join(i.name for i in same) or "none") + ".")
    at20 = [i for i in table if i.at(PAPER_BETA) and i.at(PAPER_BETA).rose]
    lines.append(f"- The paper's β = {PAPER_BETA:g} result (the large grains rise at "
                 f"{PAPER_BETA:g}) is restored by: "
                 + (", ".join(i.name for i in at20) or "none of these ingredients") + ".")
    tol = claims.SURFACE_TOLERANCE * claims.PAPER_SURFACE
    layer30 = [i for i in table if i.at(PAPER_BETA) and
               abs(i.at(PAPER_BETA).surface - claims.PAPER_SURFACE) <= tol]
    lines.append(f"- The ~{claims.PAPER_SURFACE:g}-high layer (surface within "
                 f"{claims.SURFACE_TOLERANCE:.0%} of {claims.PAPER_SURFACE:g} at "
                 f"β = {PAPER_BETA:g}) is restored by: "
                 + (", ".join(i.name for i in layer30) or "none of these ingredients") + "; "
                 f"surface heights at β = {PAPER_BETA:g} range "
                 f"{min(i.at(PAPER_BETA).surface for i in table if i.at(PAPER_BETA)):.3g} to "
                 f"{max(i.at(PAPER_BETA).surface for i in table if i.at(PAPER_BETA)):.3g}.")
    both = [i for i in at20 if i in layer30]
    lines.append("- Both at once: " + (", ".join(i.name for i in both) or "none") + ".")
    for name, key in (("the onset slope", "onset"), (f"the rise at β = {PAPER_BETA:g}",
                                                      "rise")):
        c = corr[key]
        lines.append(f"- Layering at β = {PAPER_BETA:g} against {name} over the "
                     f"{corr['n']} ingredients: Spearman ρ = {c['rho']:.2f} (p = {c['p']:.2g}); "
                     + ("the onset follows the layering (more layering, later onset)"
                        if key == "onset" and c["rho"] > 0 and c["p"] < 0.05 else
                        "more layering, less rise" if key == "rise" and c["rho"] < 0 and
                        c["p"] < 0.05 else "no significant rank correlation (p ≥ 0.05 or "
                                           "the other sign)") + ".")
    lines.append(f"- Polydispersity {'matters' if poly_matters else 'does not matter'}: "
                 f"{poly_note}.")
    if split_table:
        parts = []
        for i in split_table:
            p = i.at(PAPER_BETA)
            lay = _pm(p.layering, p.layering_se, 2) if p else "n/a"
            parts.append(f"{i.name}: onset {i.onset_text}, layering {lay}")
        lines.append("- Size ratio against broken layering: " + "; ".join(parts) + ".")
    lines += ["", f"Rules: {onset.ONSET_RULE}. {onset.LAYERING_RULE}. Climb rate: slope of the "
                  f"mean large-grain height against time over the run (to 0.9 of the surface "
                  f"height); surface: steady-tail mean."]
    return lines


def draw(table, runs, path: Path):
    """The onset figure: the rise against β per ingredient, and the density profiles at the
    paper's slope of the base case and of the polydisperse small grains (the layering)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from analysis import onset, plots, profiles

    fig, axes = plt.subplots(1, 2, figsize=(14, 7.6), layout="constrained",
                             gridspec_kw={"width_ratios": [1.5, 1]})
    onset.plot_onset(table, ax=axes[0])
    # below the axes: with a dozen ingredients and more a legend inside hides the points
    axes[0].legend(fontsize="x-small", ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    ids = [str(v) for v in runs["run_id"].to_numpy()]
    shown = [i for i in table if i.name == "base case" or i.params == {"d_small_min": 0.75}]
    for ing in shown:
        p = ing.at(PAPER_BETA)
        if p is None:
            continue
        sel = runs.isel(run=[ids.index(r) for r in p.run_ids])
        prof = profiles.layer_profile(sel, "area_fraction_layer", skip_spinup=True).compute()
        z, v = prof["layer"].to_numpy(), prof["avg"].to_numpy()
        ok = np.isfinite(v) & (z < p.surface + 1.0)
        axes[1].plot(v[ok], z[ok], linewidth=1.0,
                     label=f"{plots.group_label(ing.name, p.n_runs)}, layering "
                           f"{p.layering:.2f}")
    axes[1].set_xlabel("grain area centred in a layer / layer area (layers 0.25 d thick)")
    axes[1].set_ylabel(plots.LABELS["layer"])
    axes[1].set_title(f"β = {PAPER_BETA:g}°, after the spin-up", fontsize="medium")
    axes[1].legend(fontsize="x-small")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small scenes, short runs, 1 seed")
    p.add_argument("--runs", type=Path, default=None, help="run folder (runs/onset_study)")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "onset",
                   help="folder for onset.md, onset.json, onset.png")
    p.add_argument("--workers", type=int, help="LocalCluster workers (default: one per core)")
    p.add_argument("--scheduler", help="dask scheduler address (default: a LocalCluster)")
    p.add_argument("--rounds", type=int, default=2, help="follow-up rounds (default 2)")
    p.add_argument("--variants", nargs="+", help="only these variants of the specs")
    p.add_argument("--no-run", action="store_true", help="use finished runs only")
    p.add_argument("--no-split", action="store_true",
                   help="do not run the polydispersity split")
    args = p.parse_args(argv)
    os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))
    started = time.perf_counter()
    mode = "quick" if args.quick else "full"
    out = args.runs or ROOT / "runs" / ("onset_quick" if args.quick else "onset_study")
    cost: list[dict] = []
    from analysis import onset

    name, _ = study(MAIN, out, mode, args.variants, args.rounds, args.scheduler, args.workers,
                    cost, not args.no_run)
    files = sorted(str(p) for p in (out / name).glob("*.nc"))
    main_runs = open_files(files)
    table = onset.onset_table(main_runs)
    matters, poly_note = polydispersity_matters(table)
    split_table, split_name = [], "onset_poly"
    if matters and not args.no_split:
        split_name, _ = study(POLY, out, mode, None, args.rounds, args.scheduler,
                              args.workers, cost, not args.no_run)
    split_files = sorted(str(p) for p in (out / split_name).glob("*.nc"))
    if split_files:
        main_runs.close()
        main_runs = open_files(files + split_files)
        table = onset.onset_table(main_runs)
        split_table = [i for i in table if i.params and set(i.params) <= {"d_small_min",
                                                                          "d_large"}]
    betas = sorted({p.beta for ing in table for p in ing.points})
    corr = onset.follows(table, PAPER_BETA)
    args.out.mkdir(parents=True, exist_ok=True)
    draw(table, main_runs, args.out / "onset.png")
    logged = args.no_run and not cost
    if logged:  # this call computed nothing: the cost of the runs as recorded when they ran
        cost = logged_cost(out)
    core = sum(c["core_s"] for c in cost)
    wall = sum(c["wall_s"] for c in cost)
    lines = ["# Which ingredient sets the onset slope", "",
             f"Written {time.strftime('%Y-%m-%d %H:%M')} by `python scripts/onset_study.py"
             f"{''.join(' ' + a for a in (argv if argv is not None else sys.argv[1:]))}` "
             f"(specs `sweeps/{MAIN}`, `sweeps/{POLY}`).", ""]
    if args.quick:
        lines += ["> **Quick mode**: small scenes and very short runs; the numbers say "
                  "nothing about the model.", ""]
    base = next((i for i in table if i.name == "base case"), None)
    lines += ["The table brackets the smallest slope at which the large grains rise, for "
              "the paper's base case (monodisperse small grains" +
              (f": onset {base.onset_text}" if base is not None else "") +
              ") and for one ingredient changed at a time; rose k/n: in k of n runs the "
              "large grains rose significantly." +
              ("" if args.variants is None else
               f" Only these variants of the spec were run: {', '.join(args.variants)}."),
              ""]
    lines += table_lines(table, betas)
    lines += ["", "![onset](onset.png)", "", "## Findings", ""]
    lines += findings(table, corr, matters, poly_note, split_table)
    lines += ["", "## Runs and cost", "",
              "Runs: t = 501 after the tilt (334,000 steps of dt = 1.5e-3; g = 5 and 20: the "
              "same number of units sqrt(d/g); γ_n = 300 at dt = 8e-4 and the widest mixture at 9e-4, below the time-step check), "
              "profiles in layers 0.25 d thick, 2 seeds a point" +
              (f", then {args.rounds} follow-up round(s): 4 seeds where the first two "
               "disagree, the bracket extended by 2° steps where it is open"
               if args.rounds else ", no follow-up rounds (`--rounds 0`): brackets that "
               "are open stay open") +
              ("; the polydispersity split was not run (`--no-split`)" if args.no_split
               else "") + " (see `scripts/onset_study.py`).", "",
              ]
    if logged:
        lines += [("This call ran nothing (`--no-run`); the cost below is that of the "
                   f"stages that computed the runs in `{out.name}`, as recorded when they ran "
                   f"(`{COST_LOG}` there)." if cost else
                   "This call ran nothing (`--no-run`), and the run folder has no record of "
                   "what computing its runs cost."), ""]
    if cost:
        lines += ["| stage | ran | runs (piles) | steps | core-seconds | µs a step | wall [s] |",
                  "|---|---|---|---|---|---|---|"]
        for c in cost:
            us = 1e6 * c["core_s"] / c["steps"] if c["steps"] else float("nan")
            lines.append(f"| {c['stage']} | {c.get('date', '')} | {c['computed']} "
                         f"({c['piles']}) | {c['steps']:.3g} | {c['core_s']:.0f} | {us:.1f} | "
                         f"{c['wall_s']:.0f} |")
        lines += ["", f"Total: {wall:.0f} s wall ({wall / 60:.1f} min), {core:.0f} "
                      f"core-seconds; this call {time.perf_counter() - started:.0f} s.", ""]
    else:
        lines += [f"This call: {time.perf_counter() - started:.0f} s.", ""]
    failed = [f for c in cost for f in c["failed"]]
    if failed:
        lines += ["Failed runs:", ""] + [f"- {f}" for f in failed] + [""]
    (args.out / "onset.md").write_text("\n".join(lines) + "\n")
    (args.out / "onset.json").write_text(json.dumps({
        "ingredients": [i.to_json() for i in table], "correlation": corr,
        "polydispersity_matters": {"value": matters, "why": poly_note},
        "split": [i.name for i in split_table], "cost": cost,
        "rules": {"onset": onset.ONSET_RULE, "layering": onset.LAYERING_RULE}},
        indent=1, default=str))
    main_runs.close()
    print(f"onset_study: {args.out / 'onset.md'} ({time.perf_counter() - started:.0f} s)",
          file=sys.stderr)
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
