"""Sweep specs: a base scene, a parameter grid and a number of seeds, expanded into runs.

A sweep spec is a TOML file::

    name = "beta"                      # output folder OUT/<name>/
    description = "Figs. 1-4: several inclinations"
    preset = "base"                    # built-in scene (sim-run --list-presets) ...
    scene = "my_scene.toml"            # ... and/or a scene file (relative to the spec)
    seeds = 4                          # 1..4, or an explicit list [1, 5, 9]
    settle_once = true                 # the default: see below

    [set]                              # overrides for every run (TOML dotted keys work)
    protocol.steps = 1_000_000
    output.interval = 2000

    [grid]                             # every combination of these lists is one point
    protocol.beta_deg = [16, 18, 20, 22, 24]

    [[variants]]                       # optional named variants, crossed with the grid
    name = "rot"
    set = { contact.rotation = true }

    [quick]                            # merged over the spec when run with mode="quick"
    seeds = 2
    set.protocol.steps = 20_000

Keys are those of `sim-run --set` (``section.key``, a bare unique key, or the aliases
``beta``, ``D``, ``dt``, ``g``, ``steps``). Every scene of the sweep is built and validated
before anything runs, so a typo fails at once and names the run.

Settle once: runs whose scenes differ only in what settling does not see (the slope
``protocol.beta_deg``, the length, the per-grain fields written: `sim.initial_state.
SETTLE_FREE`) share one settled pile a seed, run first as ``OUT/<sweep>/piles/<label>.nc``
(the chute horizontal, no measured steps); every slope then starts from its exact saved
state (`sim.initial_state.PileStart`) and is bit for bit the run that settles itself.
``settle_once = false`` turns it off.
"""

from __future__ import annotations

import itertools
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from sim.config import ConfigError, merge, parse_assignment, scene_from_dict
from sim.presets import preset_data

SPEC_KEYS = {"name", "description", "figures", "preset", "scene", "seeds", "set", "grid",
             "variants", "quick", "settle_once"}
PILES = "piles"  # folder of a sweep's settled piles
VARIANT_KEYS = {"name", "set"}
MODES = ("full", "quick")


class SweepError(ValueError):
    """A sweep spec that cannot run; one line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


# ---------------------------------------------------------------------------------------
# the spec
# ---------------------------------------------------------------------------------------

RUN, PILE = "run", "pile"  # roles of a RunSpec


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: plain, picklable data for the task."""

    sweep: str
    label: str
    seed: int
    params: dict              # the grid values and variant of this run, for tables
    scene: dict               # plain scene data (validated)
    key: str                  # what a finished file must match to be reused (sweep.state)
    path: str                 # final output file
    role: str = RUN           # "run", or "pile": a settled pile shared by runs
    pile: str | None = None   # path of the pile this run starts from (settle once)

    def steps_computed(self, from_pile: bool | None = None) -> int:
        """Integration steps this run computes: a pile settles only; a run started from a
        settled pile (``from_pile``; by default, whether it names one) does not settle
        again."""
        p = self.scene["protocol"]
        if self.role == PILE:
            return int(p["settle_steps"])
        if from_pile is None:
            from_pile = bool(self.pile)
        return int(p["steps"]) + (0 if from_pile else int(p["settle_steps"]))

    def to_json(self) -> dict:
        out = {"sweep": self.sweep, "label": self.label, "seed": self.seed,
               "params": self.params, "key": self.key, "path": self.path}
        if self.role != RUN:
            out["role"] = self.role
        if self.pile:
            out["pile"] = self.pile
        return out


@dataclass
class Sweep:
    name: str
    description: str
    spec_path: str
    mode: str
    out_dir: Path
    runs: list[RunSpec] = field(default_factory=list)
    figures: list = field(default_factory=list)
    piles: list[RunSpec] = field(default_factory=list)
    settle_once: bool = True


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    """Nested tables -> {"a.b.c": leaf}; a leaf is anything that is not a table."""
    if not isinstance(data, dict):
        return {prefix: data}
    out: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _nested(key: str, value: Any) -> dict:
    """A ``--set`` key (dotted, bare or alias) and a value -> nested scene data."""
    if key in ("name", "seed"):
        return {key: value}
    shape = parse_assignment(f"{key}=0")  # resolves aliases and bare keys, or raises
    cur, path = shape, []
    while isinstance(cur, dict):
        (k, cur), = cur.items()
        path.append(k)
    out: dict = {}
    node = out
    for k in path[:-1]:
        node = node.setdefault(k, {})
    node[path[-1]] = value
    if path[0] != "grains" or path[-1] != "explicit":
        scene_from_dict(out, validate=False)  # unknown keys and wrong types raise here
    return out


def _overrides(table: Any, where: str, problems: list[str]) -> dict:
    if table is None:
        return {}
    if not isinstance(table, dict):
        problems.append(f"{where} must be a table of scene keys, got {table!r}")
        return {}
    data: dict = {}
    for key, value in _flatten(table).items():
        try:
            data = merge(data, _nested(key, value))
        except ConfigError as exc:
            problems += [f"{where}: {p}" for p in exc.problems]
    return data


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v).replace("/", "-").replace(" ", "")


def _seeds(value: Any, problems: list[str]) -> list[int]:
    if isinstance(value, bool):
        problems.append(f"seeds = {value!r} must be a count or a list of integers")
        return []
    if isinstance(value, int):
        if value < 1:
            problems.append(f"seeds = {value} must be at least 1")
        return list(range(1, value + 1))
    if isinstance(value, list) and value and all(isinstance(s, int) and not isinstance(s, bool)
                                                 and s >= 0 for s in value):
        if len(set(value)) != len(value):
            problems.append(f"seeds = {value} repeats a seed")
        return list(value)
    problems.append(f"seeds = {value!r} must be a count or a non-empty list of integers >= 0")
    return []


def load_spec_data(path: str | os.PathLike) -> dict:
    from sim.config import ConfigError, load_toml

    try:
        return load_toml(path, "sweep spec")
    except ConfigError as exc:
        raise SweepError(exc.problems) from None


def load_sweep(spec: str | os.PathLike | dict, out: str | os.PathLike, *, mode: str = "full",
               base_dir: str | os.PathLike | None = None, extra_set: dict | None = None,
               seeds: int | list[int] | None = None, settle_once: bool | None = None) -> Sweep:
    """Expand a spec (file or plain data) into its runs (and the settled piles they
    share); every scene validated.

    `extra_set` ({"section.key": value}, applied last to every run) and `seeds` replace
    what the spec says (for smoke tests of whole pipelines); `settle_once` replaces the
    spec's ``settle_once``.

    Raises
    ------
    SweepError
        Listing every problem (unknown keys, bad grid, scenes that do not validate).
    """
    if seeds is not None or extra_set or settle_once is not None:
        data = dict(spec) if isinstance(spec, dict) else load_spec_data(spec)
        if base_dir is None and not isinstance(spec, dict):
            base_dir = Path(spec).parent
        if mode == "quick" and isinstance(data.get("quick"), dict):
            data = merge({k: v for k, v in data.items() if k != "quick"}, data["quick"])
            mode_label = "quick"
        else:
            mode_label = mode
        if seeds is not None:
            data["seeds"] = seeds
        if extra_set:
            data["set"] = merge(data.get("set") or {}, {k: v for k, v in extra_set.items()})
        if settle_once is not None:
            data["settle_once"] = settle_once
        sw = load_sweep(data, out, mode="full", base_dir=base_dir)
        sw.mode = mode_label + ("+overrides" if seeds is not None or extra_set else "")
        sw.spec_path = "" if isinstance(spec, dict) else os.fspath(spec)
        return sw
    if mode not in MODES:
        raise SweepError([f'mode = "{mode}" must be one of {", ".join(MODES)}'])
    spec_path = ""
    if isinstance(spec, dict):
        data = dict(spec)
        base_dir = Path(base_dir or ".")
    else:
        spec_path = os.fspath(spec)
        data = load_spec_data(spec)
        base_dir = Path(base_dir or Path(spec).parent)
    problems: list[str] = []
    for key in data:
        if key not in SPEC_KEYS:
            import difflib
            close = difflib.get_close_matches(key, sorted(SPEC_KEYS), n=1)
            problems.append(f'unknown sweep key "{key}"'
                            + (f'; did you mean "{close[0]}"?' if close else
                               f"; allowed: {', '.join(sorted(SPEC_KEYS))}"))
    if mode == "quick" and isinstance(data.get("quick"), dict):
        quick = data["quick"]
        bad = [k for k in quick if k not in SPEC_KEYS - {"quick", "name"}]
        problems += [f'unknown key "quick.{k}"' for k in bad]
        data = merge({k: v for k, v in data.items() if k != "quick"}, quick)
    once = data.get("settle_once", True)
    if not isinstance(once, bool):
        problems.append(f"settle_once = {once!r} must be true or false")
        once = True
    name = data.get("name")
    if not isinstance(name, str) or not name or "/" in name:
        problems.append(f"name = {name!r} must be a non-empty string without '/'")
        name = "sweep"
    # the base scene
    base: dict = {}
    try:
        if data.get("preset") or not data.get("scene"):
            base = preset_data(data.get("preset", "base"))
        if data.get("scene"):
            from sim.config import load_scene_data
            base = merge(base, load_scene_data(base_dir / data["scene"]))
    except ConfigError as exc:
        problems += exc.problems
    common = _overrides(data.get("set"), "set", problems)
    seeds = _seeds(data.get("seeds", 1), problems)
    # grid axes
    axes: list[tuple[str, str, list]] = []  # (key, short name, values)
    grid = data.get("grid") or {}
    if not isinstance(grid, dict):
        problems.append(f"grid must be a table of lists, got {grid!r}")
        grid = {}
    for key, values in _flatten(grid).items():
        if not isinstance(values, list) or not values:
            problems.append(f"grid.{key} must be a non-empty list of values, got {values!r}")
            continue
        try:
            _nested(key, values[0])
        except ConfigError as exc:
            problems += [f"grid: {p}" for p in exc.problems]
            continue
        axes.append((key, key.split(".")[-1], values, _settle_free(key, values[0])))
    variants = data.get("variants") or [{"name": "", "set": {}}]
    if not isinstance(variants, list):
        problems.append("variants must be an array of tables [[variants]]")
        variants = [{"name": "", "set": {}}]
    vdata = []
    for k, v in enumerate(variants):
        if not isinstance(v, dict):
            problems.append(f"variants[{k}] must be a table with name and set")
            continue
        for bad in set(v) - VARIANT_KEYS:
            problems.append(f'unknown key "variants[{k}].{bad}"; allowed: name, set')
        vname = str(v.get("name", f"v{k}"))
        vdata.append((vname, _overrides(v.get("set"), f"variants[{k}].set", problems)))
    names = [n for n, _ in vdata]
    if len(set(names)) != len(names):
        problems.append(f"variant names {names} must be distinct")
    if problems:
        raise SweepError(problems)

    out_dir = Path(out) / name
    sweep = Sweep(name=name, description=str(data.get("description", "")),
                  spec_path=spec_path, mode=mode, out_dir=out_dir,
                  figures=list(data.get("figures", [])), settle_once=once)
    from sim.sweep.state import reuse_key

    labels: set[str] = set()
    parts_of: dict[str, list[tuple[bool, str]]] = {}  # label -> (settle-free?, part)
    for (vname, vset), point in itertools.product(vdata, itertools.product(*[a[2] for a in axes])):
        for seed in seeds:
            scene = merge(merge(base, common), vset)
            params: dict[str, Any] = {"variant": vname} if vname else {}
            for (key, short, _, _), value in zip(axes, point):
                scene = merge(scene, _nested(key, value))
                params[short] = value
            scene = merge(scene, {"seed": seed})
            parts = ([(False, vname)] if vname else []) + [
                (free, f"{s}{_fmt(v)}") for (_, s, _, free), v in zip(axes, point)] + [
                (False, f"s{seed}")]
            label = "_".join(p for _, p in parts)
            if label in labels:
                problems.append(f"two runs would share the label {label}")
            labels.add(label)
            try:
                sc = scene_from_dict(scene)
            except ConfigError as exc:
                problems += [f"run {label}: {p}" for p in exc.problems]
                continue
            parts_of[label] = parts
            sweep.runs.append(RunSpec(sweep=name, label=label, seed=seed, params=params,
                                      scene=sc.to_dict(), key=reuse_key(sc),
                                      path=os.fspath(out_dir / f"{label}.nc")))
    if problems:
        raise SweepError(problems)
    if once:
        _share_piles(sweep, parts_of, problems)
    if problems:
        raise SweepError(problems)
    return sweep


def _settle_free(key: str, value: Any) -> bool:
    """Whether a grid axis changes only what settling does not see."""
    from sim.initial_state import SETTLE_FREE

    flat = _flatten(_nested(key, value))
    return all(tuple(k.split(".", 1)) in SETTLE_FREE or (k, None) in SETTLE_FREE for k in flat)


def _share_piles(sweep: Sweep, parts_of: dict, problems: list[str]) -> None:
    """Group the runs that settle identically; two or more of a group share a pile."""
    from sim.initial_state import pile_scene, settle_scene
    from sim.sweep.state import reuse_key

    groups: dict[str, list[RunSpec]] = {}
    for run in sweep.runs:
        if run.scene["protocol"]["settle_steps"] > 0:
            groups.setdefault(json.dumps(settle_scene(run.scene), sort_keys=True),
                              []).append(run)
    by_path = {r.path: k for k, r in enumerate(sweep.runs)}
    for members in groups.values():
        if len(members) < 2:
            continue
        first = parts_of[members[0].label]
        common = [p for k, (free, p) in enumerate(first) if not free
                  and all(k < len(parts_of[m.label]) and parts_of[m.label][k][1] == p
                          for m in members)]
        label = "_".join(["pile", *common])
        if any(p.label == label for p in sweep.piles):  # two groups alike in their labels
            label = f"{label}_{len(sweep.piles)}"
        try:
            sc = scene_from_dict(pile_scene(members[0].scene))
        except ConfigError as exc:
            problems += [f"pile {label}: {p}" for p in exc.problems]
            continue
        pile = RunSpec(sweep=sweep.name, label=label, seed=members[0].seed,
                       params={k: v for k, v in members[0].params.items()
                               if all(m.params.get(k) == v for m in members)},
                       scene=sc.to_dict(), key=reuse_key(sc), role=PILE,
                       path=os.fspath(sweep.out_dir / PILES / f"{label}.nc"))
        sweep.piles.append(pile)
        for m in members:
            sweep.runs[by_path[m.path]] = replace(m, pile=pile.path)
