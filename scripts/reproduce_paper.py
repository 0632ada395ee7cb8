#!/usr/bin/env python
"""Reproduce Hirshfeld & Rapaport (1997): run the sweeps, draw Figs. 1-13, write the report.

    python scripts/reproduce_paper.py                 # runs/paper, figures/, results/report.md
    python scripts/reproduce_paper.py --quick         # small scenes: 2 min the first time, 30 s after
    python scripts/reproduce_paper.py --no-run        # figures + report from finished runs
    python scripts/reproduce_paper.py --figures docs/reproduction \\
        --report docs/reproduction/report.md          # the committed reproduction

Every figure and claim is run twice: at the paper's own parameters (its slopes: Figs. 2 and
7-11 at beta = 20, Figs. 5/6 at 17, the beta sweep around 20), and at slopes shifted up by
8 degrees, where this model's large grains rise (`sweeps/*_shifted.toml`). The script only
orchestrates: the sweeps (`sim.sweep`, one local cluster for all of them; finished runs are
reused, so an interrupted call picks up where it stopped), then the figures
(`analysis.figures`), then the claims (`analysis.claims`: each verdict computed by the rule
printed beside it), then the report (markdown and JSON) with the cost of each sweep.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "sweeps"

#: The two settings every figure is run at, and the specs of each figure group.
SETTINGS = ("paper", "shifted")
GROUPS = {
    "beta": ("fig01-04_12-13_beta.toml", "fig01-04_12-13_beta_shifted.toml"),
    "snapshots": ("fig05-06_snapshots.toml", "fig05-06_snapshots_shifted.toml"),
    "rotation": ("fig07-09_rotation.toml", "fig07-09_rotation_shifted.toml"),
    "polydisperse": ("fig10_polydisperse.toml", "fig10_polydisperse_shifted.toml"),
    "single": ("fig11_single_large.toml", "fig11_single_large_shifted.toml"),
}
#: The paper's base-case slope, and where the shifted sweeps put it (Fig. 2, the layer).
BASE_BETA = {"paper": 20.0, "shifted": 28.0}
# The largest sweep `open_completed` reads into memory at once (larger ones stay lazy).
IN_MEMORY_BYTES = 64 * 2**20
SETTING_TEXT = {"paper": "the paper's parameters", "shifted": "slopes shifted by +8°"}
#: Which figures each group draws.
FIGS_OF = {"beta": (1, 2, 3, 4, 12, 13), "snapshots": (5, 6), "rotation": (7, 8, 9),
           "polydisperse": (10,), "single": (11,)}

#: The claims, in the paper's order, with the ensemble each is measured on.
CLAIMS = (("layer_height", "base"), ("rise_to_surface", "beta"),
          ("smallest_unfinished", "beta"), ("lowest_reaches_top", "base"),
          ("faster_for_larger", "beta"), ("saturates_first", "beta"), ("sqrt_law", "beta"),
          ("snapshots_rise", "snapshots"), ("norotation_completes", "rotation"),
          ("norotation_faster_rise", "rotation"), ("norotation_faster_flow", "rotation"),
          ("fig9_overlap", "rotation"), ("polydisperse_faster", "polydisperse"),
          ("polydisperse_lower_surface", "polydisperse"), ("single_grain_steady", "single"),
          ("single_grain_faster", "single"), ("velocity_profile_shape", "beta"),
          ("spin_profile_shape", "beta"))

#: The figure group whose runs each claim is measured on (the base case: the beta sweep's).
GROUP_OF_CLAIM = {k: ("beta" if on == "base" else on) for k, on in CLAIMS}

#: The first reproduction's claims (its report.json had no keys): claim text -> key.
FIRST_REPRODUCTION = {
    "Steady flowing layer about 30 high (base case)": "layer_height",
    "Large grains rise to (close to) the surface for all but the smallest β":
        "rise_to_surface",
    "… while the smallest β does not finish segregating": "smallest_unfinished",
    "Segregation is faster for larger β": "faster_for_larger",
    "The flow speed saturates well before segregation completes": "saturates_first",
    "h = α √x describes the rise (Savage & Lun; the paper: 'not particularly convincing')":
        "sqrt_law",
    "Without rotation segregation still completes": "norotation_completes",
    "Without rotation the flow is (substantially) faster": "norotation_faster_flow",
    "Fig. 9: speed-vs-height curves overlap until the rotating case reaches its final speed":
        "fig9_overlap",
    "Polydisperse small grains segregate slightly faster": "polydisperse_faster",
    "A single large grain's climb turns from fluctuating to steady between D = 2 and 3":
        "single_grain_steady",
    "Flow speed near zero at the base; the shear rate falls with height":
        "velocity_profile_shape",
    "Angular velocity large near the base, drops, rises again at the surface":
        "spin_profile_shape",
    "Figs. 5/6: large grains starting at the base have all risen (some to the top) later "
    "in the run": "snapshots_rise",
}
FIRST_SLOPES = "β = 20-28 sweep, Figs. 7-11 at β = 28, Figs. 5/6 at 25; dt = 1e-3"


# ---------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------

def load(names, settings, out: Path, mode: str, extra_set=None, seeds=None):
    """The sweeps to run, as {(group, setting): Sweep}."""
    from sim.sweep import load_sweep

    return {(g, s): load_sweep(SWEEPS / GROUPS[g][SETTINGS.index(s)], out, mode=mode,
                               extra_set=extra_set, seeds=seeds)
            for s in settings for g in names}


def run_all(sweeps: dict, out: Path, scheduler: str | None, workers: int | None,
            setting: str = "") -> list[dict]:
    """Run the sweeps in one pass on one cluster (the workers go from one sweep's runs to
    the next's with no idle tail between sweeps); the cost of each sweep. ``wall_s`` of a
    row is the wall time of the whole pass, named by ``pass``."""
    from sim.sweep import dask_client, run_sweeps
    from sim.sweep.runner import DONE

    started = time.strftime("%Y-%m-%d %H:%M")
    with dask_client(scheduler, workers) as client:
        address = client.scheduler.address
        n_workers = len(client.scheduler_info().get("workers", {}))
        rep = run_sweeps(list(sweeps.values()), scheduler=address, progress=True,
                         out_root=out)
    rows = []
    for (group, setting_), sw in sweeps.items():
        mine = [o for o in rep.outcomes if o.run.sweep == sw.name]
        done = [o for o in mine if o.status == "completed"]
        rows.append({
            "sweep": sw.name, "group": group, "setting": setting_,
            "pass": f"{setting or setting_}, {started}", "wall_s": rep.wall_s,
            "workers": n_workers, "cpu": machine_cpu(), "cores": os.cpu_count(),
            "computed": sum(getattr(o.run, "role", "run") != "pile" for o in done),
            "piles": sum(getattr(o.run, "role", "run") == "pile" for o in done),
            "linked": sum(o.status == "linked" for o in mine),
            "skipped": sum(o.status == "skipped" for o in mine),
            "failed": [f"{o.run.label}: {o.reason.splitlines()[-1] if o.reason else '?'}"
                       for o in mine if o.status not in DONE],
            "core_s": float(sum(o.wall_s for o in done if o.wall_s == o.wall_s)),
            "steps": int(sum(o.run.steps_computed() for o in done)),
            "date": started,
        })
    log_cost(out, rows)
    return rows


def machine_cpu() -> str:
    """The CPU the kernels were compiled for (LLVM's name for it): a step's cost is a
    property of the machine as much as of the code."""
    from sim.provenance import machine

    return machine()["cpu"]


#: Every pass that ran sweeps into a run folder, its cost rows in the order they ran: what
#: the runs there cost, for a later call that only reads them (`--no-run`).
COST_LOG = "reproduce_cost.json"


def log_cost(out: Path, rows: list[dict], name: str = COST_LOG) -> None:
    """Append cost rows to the log `name` in run folder `out` (also scripts/onset_study.py,
    under a name of its own)."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (name + ".tmp")
    tmp.write_text(json.dumps(logged_cost(out, name) + rows, indent=1,
                              default=_json_default))
    tmp.replace(out / name)


def logged_cost(out: Path, name: str = COST_LOG) -> list[dict]:
    """The rows of the log `name` in `out` ([] when there is none or it is unreadable)."""
    try:
        rows = json.loads((out / name).read_text())
    except (OSError, ValueError):
        return []
    return rows if isinstance(rows, list) else []


def pass_walls(cost: list[dict]) -> dict[str, float]:
    """Wall time of each pass (one per setting; a row of an older report without passes
    is its own)."""
    walls: dict[str, float] = {}
    for k, r in enumerate(cost):
        walls[r.get("pass", f"row {k}")] = r["wall_s"]
    return walls


# ---------------------------------------------------------------------------------------
# runs, figures, claims
# ---------------------------------------------------------------------------------------

def open_group(out: Path, sweep_name: str):
    """The completed runs of a sweep (its folder; the settled piles left out), or None."""
    return open_completed(sorted(str(p) for p in (out / sweep_name).glob("*.nc")))


def open_completed(files: list[str]):
    """The completed runs among `files`, opened as one ensemble (read into memory when it
    holds at most IN_MEMORY_BYTES), or None (also used by scripts/onset_study.py)."""
    import numpy as np

    import analysis

    if not files:
        return None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = analysis.open_runs(files, skip_bad=True)
    # what the open said (files skipped, duplicates counted once), once each, in one line
    for text in dict.fromkeys(" ".join(str(w.message).split()) for w in caught):
        print(f"{Path(sys.argv[0]).stem}: opening {len(files)} runs: {text}", file=sys.stderr)
    keep = np.flatnonzero(ds["run_status"].to_numpy() == "completed")
    if keep.size == 0:
        ds.close()
        return None
    ds = ds.isel(run=keep) if keep.size < ds.sizes["run"] else ds
    # A sweep this small is read once: the figures and claims compute a few hundred
    # results from the same runs, each through a dask graph of its own, whose overhead
    # then outweighs the arithmetic (quick mode, 26 figures and 36 claims: 32 -> 12 s).
    # Larger sweeps stay lazy.
    return ds.load() if ds.nbytes <= IN_MEMORY_BYTES else ds


def base_runs(beta_runs, setting: str):
    """The runs of the beta sweep at the base-case slope (or the slope nearest to it)."""
    import numpy as np

    b = beta_runs["beta_deg"].to_numpy().astype(float)
    target = b[np.argmin(np.abs(b - BASE_BETA[setting]))]
    return beta_runs.isel(run=np.flatnonzero(b == target))


def draw(runs: dict, figdir: Path, setting: str, notes: list[str]) -> dict:
    """Every figure of one setting; {number: file name}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from analysis import figures

    made = {}
    suffix = "" if setting == "paper" else "_shifted"
    for group, numbers in FIGS_OF.items():
        ds = runs.get(group)
        if ds is None:
            continue
        for n in numbers:
            data_in = base_runs(ds, setting) if n == 2 else ds
            try:
                size = (10, 4.2) if n in (5, 6) else (5.6, 5.6) if n in (12, 13) else (6.6, 4.6)
                fig, ax = plt.subplots(figsize=size, layout="constrained")
                figures.figure(n, data_in, ax=ax)
                name = f"fig{n:02d}{suffix}.png"
                figdir.mkdir(parents=True, exist_ok=True)
                fig.savefig(figdir / name, dpi=110)
                made[n] = name
            except Exception as exc:  # noqa: BLE001 - reported in the report
                notes.append(f"Fig. {n} ({SETTING_TEXT[setting]}): {type(exc).__name__}: {exc}")
            finally:
                plt.close("all")
    return made


def measure(runs: dict, setting: str, notes: list[str]) -> list:
    """Every claim of one setting (`analysis.claims`), in the paper's order."""
    from analysis import claims

    out = []
    for key, on in CLAIMS:
        ds = runs.get("beta") if on == "base" else runs.get(on)
        if ds is None:
            continue
        if on == "base":
            ds = base_runs(ds, setting)
        try:
            out.append(getattr(claims, key)(ds))
        except Exception as exc:  # noqa: BLE001 - reported as inconclusive with the reason
            notes.append(f"claim {key} ({SETTING_TEXT[setting]}): {type(exc).__name__}: {exc}")
    return out


def needed_groups(paper_claims: list, groups) -> dict[str, list[str]]:
    """The figure groups the shifted slopes are needed for: those with a claim not
    reproduced at the paper's parameters (not reproduced or inconclusive), each with the
    keys of those claims. A group whose claims all hold at the paper's slopes is not rerun
    at shifted ones (`--shifted all` reruns it)."""
    out: dict[str, list[str]] = {}
    for c in paper_claims:
        g = GROUP_OF_CLAIM.get(c.key)
        if g in groups and c.verdict != "reproduced":
            out.setdefault(g, []).append(c.key)
    return {g: out[g] for g in groups if g in out}


# ---------------------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------------------

def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def parameters_text(runs: dict, setting: str) -> str:
    """The slopes of one setting, read from its runs."""
    import numpy as np

    parts = []
    for group, label in (("beta", "β sweep"), ("rotation", "Figs. 7-9"),
                         ("polydisperse", "Fig. 10"), ("single", "Fig. 11"),
                         ("snapshots", "Figs. 5/6")):
        ds = runs.get(group)
        if ds is None:
            continue
        b = sorted(set(np.round(ds["beta_deg"].to_numpy().astype(float), 6)))
        parts.append(f"{label} at β = {', '.join(f'{v:g}' for v in b)}")
    return "; ".join(parts)


def previous_verdicts(path: Path) -> dict:
    """The verdicts of a report already at `path`, setting by setting: {"_source": what it
    was, column label: {key: verdict}} (this script's JSON, or the first reproduction's
    list of rows); {} when there is none."""
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if isinstance(data, list):  # the first reproduction
        return {"_source": f"the first reproduction ({FIRST_SLOPES})",
                "previous, shifted slopes": {FIRST_REPRODUCTION[r["claim"]]: r["verdict"]
                                             for r in data if r.get("claim") in
                                             FIRST_REPRODUCTION}}
    out = {"_source": f"commit {str(data.get('commit', '?'))[:7]}, runs computed at "
                      f"{data.get('run_commits', 'commits it does not name')}"}
    for setting in SETTINGS:
        rows = {c["key"]: c["verdict"] for c in data.get("claims", [])
                if c.get("setting") == setting}
        if rows:
            out[f"previous, {SETTING_TEXT[setting]}"] = rows
    return out if len(out) > 1 else {}


def cost_table(cost: list[dict], analysis_s: float, total_s: float,
               logged: bool = False) -> list[str]:
    lines = ["| sweep | runs computed (piles) | linked / skipped | steps | core-seconds | "
             "µs a step | wall of its pass [s] |", "|---|---|---|---|---|---|---|"]
    for r in cost:
        us = 1e6 * r["core_s"] / r["steps"] if r["steps"] else float("nan")
        lines.append(f"| {r['sweep']} | {r['computed']} ({r['piles']}) | {r['linked']} / "
                     f"{r['skipped']} | {r['steps']:.3g} | {r['core_s']:.0f} | "
                     f"{us:.1f} | {r['wall_s']:.0f} ({r.get('pass', 'alone')}) |")
    core = sum(r["core_s"] for r in cost)
    steps = sum(r["steps"] for r in cost)
    walls = pass_walls(cost)
    wall = sum(walls.values())
    workers = max((r["workers"] for r in cost), default=0)
    us = 1e6 * core / steps if steps else float("nan")
    lines.append(f"| **all sweeps** | {sum(r['computed'] for r in cost)} "
                 f"({sum(r['piles'] for r in cost)}) | {sum(r['linked'] for r in cost)} / "
                 f"{sum(r['skipped'] for r in cost)} | {steps:.3g} | {core:.0f} | {us:.1f} | "
                 f"**{wall:.0f}** |")
    eff = core / (workers * wall) if workers and wall else float("nan")
    machines = sorted({f"{r['cores']} cores, CPU {r['cpu']}" for r in cost if r.get("cpu")})
    where = (f" of a machine of {' / '.join(machines)}" if machines else
             " (the machine was not logged by this version of the script)")
    passes = [k for k in walls if not k.startswith("row ")]
    how = (f"The sweeps of a setting run in one pass (a worker goes from one sweep's runs "
           f"to the next's): {', '.join(f'{k}: {walls[k]:.0f} s' for k in passes)}. "
           if passes else "Each sweep ran as a pass of its own (the logged runs predate "
                          "one pass a setting). ")
    total = (f"figures, claims and report from the finished runs (this call): "
             f"{analysis_s:.0f} s; **sweeps {wall / 60:.1f} min**" if logged else
             f"figures, claims and report: {analysis_s:.0f} s; **total {total_s:.0f} s = "
             f"{total_s / 60:.1f} min**")
    return lines + [
        "", how +
            f"Sweeps: {wall:.0f} s wall ({wall / 60:.1f} min) on {workers} worker"
            f"{'s' if workers != 1 else ''}{where} (single-threaded processes, one a "
            f"core), "
            f"{core:.0f} core-seconds of runs "
            f"(workers busy {eff:.0%} of the wall time); {total}. "
            f"Steps: settling and measured integration steps computed (a run started from a "
            f"settled pile does not settle again); µs a step: core-seconds over steps, the "
            f"machine's cost of one step of these scenes in the sweep (2000-odd grains)."]


def run_commits(runs: dict) -> str:
    """The commits the runs were computed at (each file's ``software_commit``)."""
    commits = set()
    for groups in runs.values():
        for ds in groups.values():
            if ds is not None:
                commits.add(str(ds.attrs.get("software_commit", "")) or "?")
    if "?" in commits or not commits:  # a group whose runs differ (or record none)
        return "several commits (each file's `software_commit`)"
    names = sorted(c[:7] + ("-dirty" if c.endswith("-dirty") else "") for c in commits)
    return ("commit " if len(names) == 1 else "commits ") + ", ".join(names)


def write_report(path: Path, mode: str, out: Path, runs: dict, made: dict, measured: dict,
                 cost: list[dict], notes: list[str], previous: dict, started: float,
                 analysis_s: float, skipped: list[str], logged: bool = False):
    from analysis import claims as cl
    from analysis import windows

    params = {s: parameters_text(runs[s], s) for s in measured}
    total_s = time.perf_counter() - started
    lines = [f"# Reproduction report: Hirshfeld & Rapaport (1997), {mode} mode", "",
             f"Written at commit {_commit()} {time.strftime('%Y-%m-%d %H:%M')} by `python "
             f"scripts/reproduce_paper.py{' --quick' if mode == 'quick' else ''}"
             f"{' --no-run' if logged else ''}`; runs in `{out.name}/`, computed at "
             f"{run_commits(runs)}.", ""]
    if mode == "quick":
        lines += ["> **Quick mode**: small scenes (about 400 grains, L = 25) and short runs: "
                  "the pipeline is exercised, the physics is not converged; the verdicts "
                  "below say nothing about the paper.", ""]
    shifted = ("at **slopes shifted by +8°** (the paper's base case β = 20 at 28, its "
               "Figs. 5/6 slope 17 at 25), where this model's large grains rise")
    if skipped:
        why = (f"; the figure groups whose claims were all reproduced at the paper's "
               f"parameters ({', '.join(skipped)}) were not rerun there (`--shifted all` "
               f"reruns them)")
    if "shifted" in measured and not skipped:
        intro = ("Every claim of the paper is measured twice: at **the paper's parameters** "
                 f"and {shifted}.")
    elif "shifted" in measured:
        intro = (f"Every claim of the paper is measured at **the paper's parameters**, and "
                 f"{shifted}, for the claims not reproduced at the paper's parameters{why}.")
    elif skipped:
        intro = (f"Every claim of the paper is measured at **the paper's parameters**; the "
                 f"second setting, {shifted}, was not needed{why}.")
    else:
        intro = ("Every claim of the paper is measured at **the paper's parameters**; the "
                 f"second setting, {shifted}, was not run for this report "
                 "(`--settings shifted`).")
    lines += [intro
              + " Numbers are means over the runs of an ensemble ± the standard error of "
              "the mean over runs; every verdict is computed from the runs by the rule given "
              "for it (`analysis.claims`), with the windows and thresholds of "
              "`analysis.windows` listed at the end.", ""]
    for s in measured:
        lines.append(f"- {SETTING_TEXT[s]}: {params[s]}")
    lines += ["", "## Verdicts", "", "| claim | figure | " + " | ".join(
        SETTING_TEXT[s] for s in measured) + " |", "|---|---|" + "---|" * len(measured)]
    by_key = {s: {c.key: c for c in measured[s]} for s in measured}
    keys = [k for k, _ in CLAIMS if any(k in by_key[s] for s in measured)]
    for k in keys:
        first = next(by_key[s][k] for s in measured if k in by_key[s])
        lines.append(f"| {_cell(first.claim)} | {first.figures} | " + " | ".join(
            f"**{by_key[s][k].verdict}**" if k in by_key[s] else
            "not needed" if GROUP_OF_CLAIM[k] in skipped else "not run" for s in measured) + " |")
    lines.append("")
    for s in measured:
        counts = {v: sum(c.verdict == v for c in measured[s]) for v in cl.VERDICTS}
        lines.append(f"Summary, {SETTING_TEXT[s]}: " + ", ".join(
            f"{n} {v}" for v, n in counts.items()))
    lines += ["", "## Measured numbers and rules", ""]
    for i, k in enumerate(keys, 1):
        first = next(by_key[s][k] for s in measured if k in by_key[s])
        lines += [f"**{i}. {first.claim}** ({first.figures})", ""]
        for s in measured:
            c = by_key[s].get(k)
            if c is not None:
                lines.append(f"- {SETTING_TEXT[s]}: **{c.verdict}**. {c.measured}")
        lines += ["", f"  Rule: {first.rule}", ""]
    if previous:
        before = [c for c in previous if c != "_source"]
        lines += ["## What changed since the previous report", "",
                  f"The previous report at this path ({previous['_source']}) against this "
                  "one:", "", "| claim | " + " | ".join(before) + " | "
                  + " | ".join(SETTING_TEXT[s] for s in measured) + " |",
                  "|---|" + "---|" * (len(before) + len(measured))]
        for k in keys:
            first = next(by_key[s][k] for s in measured if k in by_key[s])
            lines.append(f"| {_cell(first.claim)} | "
                         + " | ".join(previous[c].get(k, "not measured") for c in before)
                         + " | " + " | ".join(by_key[s][k].verdict if k in by_key[s]
                                              else "not run" for s in measured) + " |")
        lines.append("")
    lines += ["## Figures", "", "| figure | " + " | ".join(SETTING_TEXT[s] for s in measured)
              + " |", "|---|" + "---|" * len(measured)]
    for n in range(1, 14):
        cells = [f"![Fig. {n}, {SETTING_TEXT[s]}]({made[s][n]})" if n in made.get(s, {})
                 else "not drawn" for s in measured]
        lines.append(f"| Fig. {n} | " + " | ".join(cells) + " |")
    lines += ["", "Each figure is `analysis.figures.figNN` (also `chute-analyze figure N "
              "RUNS`) on the runs of its sweep.", "", "## Cost", ""]
    if logged:
        lines += [("This call ran no sweep (`--no-run`); the cost below is that of the passes "
                   f"that computed the runs in `{out.name}/`, as logged there (`{COST_LOG}`)." if cost else
                   "No sweep was run by this call (`--no-run`), and the run folder has no "
                   "log of what its runs cost."), ""]
    if cost:
        lines += cost_table(cost, analysis_s, total_s, logged)
    lines += ["", "## Windows and thresholds", ""]
    lines += [f"- {name}: {text}" for name, text in windows.RULES.items()]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    doc = {"mode": mode, "commit": _commit(), "run_commits": run_commits(runs),
           "cost_logged": logged, "parameters": params,
           "claims": [{**c.to_json(), "setting": s} for s in measured for c in measured[s]],
           "figures": made, "cost": cost, "analysis_s": analysis_s, "total_s": total_s,
           "notes": notes, "rules": windows.RULES}
    path.with_suffix(".json").write_text(json.dumps(doc, indent=1, default=_json_default))


def _json_default(v):
    import numpy as np

    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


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
    p.add_argument("--only", nargs="+", choices=list(GROUPS), default=list(GROUPS),
                   help="figure groups (all by default)")
    p.add_argument("--settings", nargs="+", choices=SETTINGS, default=list(SETTINGS),
                   help="the paper's parameters, the shifted slopes, or both (default)")
    p.add_argument("--shifted", choices=("needed", "all"), default="needed",
                   help="run the shifted slopes only for the figure groups with a claim not "
                   "reproduced at the paper's parameters (default), or for all of them")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a scene value in every run (smoke "
                   "tests: e.g. --set protocol.steps=3000)")
    p.add_argument("--seeds", type=int, help="seeds per point, replacing the specs' counts")
    args = p.parse_args(argv)
    from sim.sweep_cli import parse_overrides

    started = time.perf_counter()
    os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))
    mode = "quick" if args.quick else "full"
    out = args.runs or ROOT / "runs" / ("quick" if args.quick else "paper")
    report = args.report or ROOT / "results" / ("report_quick.md" if args.quick else
                                                "report.md")
    overrides = parse_overrides(args.overrides)
    cost: list[dict] = []
    notes: list[str] = []
    runs, made, measured, groups = {}, {}, {}, {}
    names: set[str] = set()  # the sweeps of this call
    analysis_s = 0.0
    # The paper's parameters first; the shifted slopes then for the groups that need them,
    # on one local cluster for both (unless a scheduler is given or nothing is run).
    with contextlib.ExitStack() as stack:
        scheduler = args.scheduler
        if not args.no_run and not scheduler:
            from sim.sweep import dask_client

            scheduler = stack.enter_context(dask_client(None, args.workers)).scheduler.address
        for s in SETTINGS:
            if s not in args.settings:
                continue
            groups[s] = list(args.only)
            if s == "shifted" and args.shifted == "needed" and "paper" in measured:
                groups[s] = list(needed_groups(measured["paper"], args.only))
                if not groups[s]:
                    continue
            sweeps = load(groups[s], [s], out, mode, overrides, args.seeds)
            names |= {sw.name for sw in sweeps.values()}
            if sweeps and not args.no_run:
                rows = run_all(sweeps, out, scheduler, args.workers, s)
                cost += rows
                notes += [f"{r['sweep']}: {len(r['failed'])} runs failed: "
                          + "; ".join(r["failed"]) for r in rows if r["failed"]]
            t0 = time.perf_counter()
            runs[s] = {g: open_group(out, sweeps[(g, s)].name) for g in groups[s]}
            made[s] = draw(runs[s], args.figures, s, notes)
            measured[s] = measure(runs[s], s, notes)
            analysis_s += time.perf_counter() - t0
    logged = args.no_run and not cost
    if logged:  # this call computed nothing: what computing these sweeps cost, as logged
        cost = [r for r in logged_cost(out) if r.get("sweep") in names]
    skipped = [g for g in args.only if "shifted" in groups and g not in groups["shifted"]]
    previous = previous_verdicts(report.with_suffix(".json"))
    write_report(report, mode, out, runs, made, measured, cost, notes, previous, started,
                 analysis_s, skipped, logged)
    for s in runs:
        for ds in runs[s].values():
            if ds is not None:
                ds.close()
    n_made = sum(len(m) for m in made.values())
    print(f"reproduce_paper: {n_made} figures in {args.figures}, report {report} "
          f"({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    drawn_all = all(len(made[s]) == sum(len(FIGS_OF[g]) for g in groups[s]) for s in made)
    return 0 if drawn_all and not notes else 1


if __name__ == "__main__":
    sys.exit(main())
