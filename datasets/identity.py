"""What makes two runs comparable: the scene key and the trajectory key.

A run's *scene key* is a hash of its physical scene: everything that can change what the
grains do, and nothing else. Left out are the seed (it picks one realisation of the
scene), the run length (``protocol.steps``: a longer run of the same scene is the same
experiment, observed for longer), and the bookkeeping that changes how a run is computed
or stored but not its physics (the scene's ``name``, every ``output.*`` setting, the
neighbour list's ``neighbor.*`` settings, ``parallel.*``, the force loop's
``contact.precision``). Averages over runs are taken only within one scene key.

A run's *trajectory key* names one realisation: its scene key and its seed, or, for a run
started from another run's state, its scene key and that parent state (parent run and
time). Two files with the same trajectory key hold the same trajectory (a rerun, a copy, a
longer version of the same run) and count once in an ensemble.

Both keys are computed from the scene as recorded in the run file (``scene_json``), so
they exist for files written before the keys were stored (schema 1.0) as well.
Plain Python: no numpy, netCDF or xarray.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping

from datasets.schema import PARAM_PREFIX, current_attrs, current_scene

#: Scene entries that are not physics, as (section, key) with key None for a whole
#: section; ("name", None) and ("seed", None) are top-level keys.
NON_PHYSICAL = (
    ("name", None),
    ("seed", None),
    ("protocol", "steps"),
    ("output", None),
    ("neighbor", None),
    ("parallel", None),
    # double or mixed: how the force loop reads the partners' data, whose errors are within
    # the integrator's (scripts/bench_accuracy.py); a scene recorded before the key existed
    # keeps its key
    ("contact", "precision"),
)

KEY_LENGTH = 16  # hex digits of the sha256 kept: 64 bits


def without(scene: Mapping, entries) -> dict:
    """A copy of plain scene data without `entries`: (section, key), or (name, None) for
    a whole section or top-level entry."""
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in scene.items()}
    for section, key in entries:
        if key is None:
            out.pop(section, None)
        elif isinstance(out.get(section), dict):
            out[section].pop(key, None)
    return out


def physical_scene(scene: Mapping) -> dict:
    """The scene without its non-physical entries (`NON_PHYSICAL`), as nested dicts, its
    keys under their current names (a scene recorded under an older name of a key has the
    same key as today's)."""
    return without(current_scene(dict(scene)), NON_PHYSICAL)


def _digest(value) -> str:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:KEY_LENGTH]


def scene_key(scene: Mapping | str) -> str:
    """Hash of the physical scene (16 hex digits); `scene` as a dict or its JSON text."""
    if isinstance(scene, str):
        scene = json.loads(scene)
    return _digest(physical_scene(scene))


def derived_scene_key(scene: Mapping | str, parent_key: str, parent_time: float) -> str:
    """The scene key of a run started from another run's state: its own scene's key with
    the parent's scene key and the parent time (not the parent's path: children of piles
    of one scene that differ only in their seed form one ensemble)."""
    return _digest([scene_key(scene), parent_key, float(parent_time)])


def trajectory_key(scene_key_: str, *, seed=None, parent_run_id: str = "",
                   parent_time=None) -> str:
    """Name of one realisation of a scene: ``<scene key>/seed=<seed>``, or
    ``<scene key>/from=<parent run id>@<parent time>`` for a run started from another
    run's state (its seed then plays no part)."""
    if parent_run_id:
        return f"{scene_key_}/from={parent_run_id}@{float(parent_time):.17g}"
    return f"{scene_key_}/seed={seed}"


def flat_scene(scene: Mapping, prefix: str = "") -> dict:
    """Scalar entries of a (nested) scene as ``{"section.key": value}``; lists and tables
    of grains are left out."""
    out: dict = {}
    for key, value in scene.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flat_scene(value, f"{path}."))
        elif isinstance(value, (bool, int, float, str)):
            out[path] = value
    return out


def differing_entries(scenes: list[Mapping]) -> list[str]:
    """Entries (``section.key``) of the physical scenes whose values are not all equal,
    sorted; an entry some scenes lack counts as differing."""
    flats = [flat_scene(physical_scene(s)) for s in scenes]
    keys = sorted(set().union(*flats)) if flats else []
    out = []
    for k in keys:
        values = [f.get(k, _MISSING) for f in flats]
        if any(v != values[0] or v is _MISSING for v in values):
            out.append(k)
    # grains.explicit (a list) is not flattened: compare it as a whole
    explicit = [json.dumps(physical_scene(s).get("grains", {}).get("explicit", []),
                           sort_keys=True) for s in scenes]
    if len(set(explicit)) > 1:
        out.append("grains.explicit")
    return sorted(out)


_MISSING = object()


# --- per-run identity as the readers expose it ------------------------------------------------


def run_identity(attrs: Mapping) -> dict:
    """``run_id``, ``scene_key``, ``trajectory`` and ``parent_run_id`` of a run file, from
    its global attributes (``scene_key`` computed from ``scene_json`` for schema 1.0
    files, which do not store it)."""
    key = attrs.get("scene_key")
    if not key:
        text = attrs.get("scene_json")
        try:
            key = scene_key(text) if isinstance(text, str) else ""
        except ValueError:
            key = ""
    parent = str(attrs.get("parent_run_id", "") or "")
    seed = attrs.get("seed")
    seed = seed.item() if hasattr(seed, "item") else seed
    # Only a run that starts from its parent's state (parent_time set) is a realisation
    # of that state; a rerun of a parent's scene (--from) is one of its seed.
    from_state = parent and "parent_time" in attrs
    return {
        "run_id": str(attrs.get("run_id", "")),
        "scene_key": str(key),
        "trajectory": trajectory_key(str(key), seed=seed,
                                     parent_run_id=parent if from_state else "",
                                     parent_time=attrs.get("parent_time")),
        "parent_run_id": parent,
    }


def scene_parameters(attrs: Mapping) -> dict:
    """Every scalar scene parameter of a run file, ``{"section.key": value}``, from its
    ``param_<section>_<key>`` attributes (section names hold no underscore; booleans are
    stored as 0/1)."""
    out = {}
    for name, value in current_attrs(dict(attrs)).items():
        if name.startswith(PARAM_PREFIX):
            path = name[len(PARAM_PREFIX):].replace("_", ".", 1)
            out[path] = value.item() if hasattr(value, "item") else value
    return out
