"""Scenes: every parameter of a run, validated whole, with the paper's values as defaults.

A scene is a frozen dataclass tree (`Scene` -> `Grains`, `Contact`, `Chute`, `Protocol`,
`Output`, `Neighbor`), built from a TOML file or a plain dict. Validation collects every
problem and raises one `ConfigError` whose lines name the key and the allowed range, before
any work starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datasets.schema import GRAIN_FIELDS, current_scene

SIGMA_PER_DIAMETER = 2.0 ** (-1.0 / 6.0)  # docs/model.md: d = 2**(1/6) sigma
DAMPING_VELOCITIES = ("predicted", "half_step")


class ConfigError(ValueError):
    """A scene that cannot run. The message has one line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class Problems(list):
    """Problem lines, and the scene keys they are about (`keys`): the checks that combine
    several keys run only when none of theirs is bad, so every problem of every kind is
    reported at once without a consequence reported as a cause."""

    def __init__(self, lines=()):
        super().__init__(lines)
        self.keys: set[str] = set()

    def add(self, key: str, message: str) -> None:
        self.append(message)
        self.keys.add(key)

    def bad(self, *keys: str) -> bool:
        """Whether any of `keys` (a section name covers its keys) has a problem."""
        return any(k == p or k.startswith(p + ".") or k.startswith(p + "[")
                   for k in self.keys for p in keys)


@dataclass(frozen=True, kw_only=True)
class ExplicitGrain:
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    omega: float = 0.0
    diameter: float = 1.0


@dataclass(frozen=True, kw_only=True)
class Grains:
    n_small: int = 2000            # small grains (d = d_small, or uniform in [d_small_min, d_small])
    n_large: int = 20              # large grains of diameter d_large
    d_small: float = 1.0           # the length unit: keep 1 unless you know why
    d_large: float = 2.0           # the size ratio D
    d_small_min: float = 1.0       # < d_small: polydisperse small grains (paper Fig. 10: 0.75)
    large_placement: str = "random"  # "random" among the small ones, or "base" (Figs. 5/6)
    fill_fraction: float = 0.35    # area fraction of the random initial placement
    explicit: tuple[ExplicitGrain, ...] = ()  # if given, replaces the random placement

    @property
    def polydisperse(self) -> bool:
        return self.d_small_min < self.d_small


@dataclass(frozen=True, kw_only=True)
class Contact:
    mu: float = 0.5          # Coulomb limit of the transverse force
    gamma_n: float = 100.0   # normal damping, not mass-scaled
    gamma_s: float = 100.0   # transverse damping
    rotation: bool = True    # False: no transverse force and no angular degrees of freedom
    # "double", or "mixed": the force loop reads the partners' displacements since the pair
    # list's build and damping velocities as float32 (sim.kernels.partners; docs/performance.md)
    precision: str = "double"

    @property
    def frictional(self) -> bool:
        """True when the transverse force exists, so grains carry spin (docs/model.md)."""
        return self.rotation and self.mu > 0.0 and self.gamma_s > 0.0


@dataclass(frozen=True, kw_only=True)
class Chute:
    length: float = 75.0          # periodic length along the flow
    height: float = 100.0         # the reflecting top wall (far above the ~30 high layer)
    base: bool = True             # the rough base of fixed disks
    top_wall: bool = True
    base_diameter: float = 2.0 / 3.0   # small grain diameter reduced by a third
    base_spacing_ratio: float = 1.1    # centre spacing over base diameter (rounded to fit)

    @property
    def n_base(self) -> int:
        if not self.base:
            return 0
        return max(1, round(self.length / (self.base_spacing_ratio * self.base_diameter)))

    @property
    def base_pitch(self) -> float:
        """The centre spacing actually used: a whole number of base disks per period."""
        return self.length / self.n_base if self.base else 0.0


@dataclass(frozen=True, kw_only=True)
class Protocol:
    beta_deg: float = 20.0    # chute inclination after the tilt
    g: float = 10.0
    gravity: bool = True
    dt: float = 1e-3
    settle_steps: int = 20_000   # with vertical gravity, before the tilt
    steps: int = 200_000         # measured steps after the tilt (t = 200)
    # velocity the damping forces see: "half_step" v(t+dt/2), the two-part leapfrog as it is
    # (first order in an isolated damped contact, stable to gamma dt / m < 2: at dt = 1e-3 the
    # base flow matches a dt = 1e-4 run), or "predicted" v(t+dt/2) + dt/2 a(t) (second order
    # in isolated contacts, but stable only to gamma dt / m < 1: 13 % off at dt = 1e-3)
    damping_velocity: str = "half_step"


@dataclass(frozen=True, kw_only=True)
class Output:
    interval: int = 1000         # steps between records
    layer_width: float = 1.0     # height of a profile layer
    # accumulate layer profiles every this many steps, at most `interval` apart (so that a
    # record always holds a sample): every 10th step costs 0.93 of every step and moves a
    # record's vx profile by 2e-4 of itself (scripts/bench_accuracy.py, README)
    profile_stride: int = 10
    grain_fields: tuple[str, ...] = GRAIN_FIELDS  # per-grain series to write
    # layer stresses and the force on the base (sim.kernels.stress), sampled every
    # stress_stride steps; off, a run computes and writes none of it
    stress: bool = False
    stress_stride: int = 20

    def __post_init__(self):
        # a stride longer than the record interval would leave records without a profile
        # sample; the stride written to the run file is the one used
        if (isinstance(self.profile_stride, int) and isinstance(self.interval, int)
                and self.interval >= 1 and self.profile_stride > self.interval):
            object.__setattr__(self, "profile_stride", self.interval)


REBUILD_CRITERIA = ("local", "global")
PRECISIONS = ("double", "mixed")


@dataclass(frozen=True, kw_only=True)
class Neighbor:
    skin: float = 0.3            # Verlet skin; rebuilt when the displacements' half range
                                 # exceeds skin/2 (sim.kernels.neighbors)
    sort_interval: int = 1000    # steps between re-sorting the grains into cell order in
                                 # memory (sim.engine: keeps long chutes cache-friendly); 0: never
    # when to rebuild: "local", when grains within a few neighbouring height bands have
    # moved apart by skin/2 (sim.kernels.integrate.rebuild_range), or "global", by the
    # spread of all displacements (the classic criterion: rebuilds twice as often in the
    # base flow)
    rebuild_criterion: str = "local"


@dataclass(frozen=True, kw_only=True)
class Parallel:
    threads: int = 1             # 1: the serial kernels. n > 1: every pass split into n
                                 # fixed parts run on up to n threads (sim.kernels.parallel);
                                 # results depend on n (summation order), not on the machine


@dataclass(frozen=True, kw_only=True)
class Scene:
    name: str = "base"
    seed: int = 1
    grains: Grains = field(default_factory=Grains)
    contact: Contact = field(default_factory=Contact)
    chute: Chute = field(default_factory=Chute)
    protocol: Protocol = field(default_factory=Protocol)
    output: Output = field(default_factory=Output)
    neighbor: Neighbor = field(default_factory=Neighbor)
    parallel: Parallel = field(default_factory=Parallel)

    @property
    def rotating(self) -> bool:
        return self.contact.frictional

    @property
    def grain_fields(self) -> tuple[str, ...]:
        return tuple(f for f in self.output.grain_fields if f != "omega" or self.rotating)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def flat_params(self) -> dict[str, Any]:
        """Scalar parameters as {"section_key": value}, for typed dataset attributes."""
        out: dict[str, Any] = {"seed": self.seed}
        for sec in _SECTIONS:
            for f in dataclasses.fields(getattr(self, sec)):
                v = getattr(getattr(self, sec), f.name)
                if isinstance(v, (bool, int, float, str)):
                    out[f"{sec}_{f.name}"] = v
        return out


_SECTIONS = {"grains": Grains, "contact": Contact, "chute": Chute, "protocol": Protocol,
             "output": Output, "neighbor": Neighbor, "parallel": Parallel}
_TOP_KEYS = {"name", "seed", *_SECTIONS}
_EXPLICIT_KEYS = {f.name for f in dataclasses.fields(ExplicitGrain)}


# ---------------------------------------------------------------------------------------
# building a scene from plain data
# ---------------------------------------------------------------------------------------

def _suggest(key: str, allowed, prefix: str = "") -> str:
    close = difflib.get_close_matches(key, list(allowed), n=1)
    if close:
        return f'; did you mean "{prefix}{close[0]}"?'
    return f"; allowed: {', '.join(prefix + a for a in sorted(allowed))}"


def _coerce(path: str, value, typ, problems: Problems):
    """Coerce a TOML/CLI value to the field's type, or record why not."""
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        problems.add(path, f"{path} = {value!r} must be true or false")
        return None
    if typ is int:
        if isinstance(value, bool):
            problems.add(path, f"{path} = {value!r} must be an integer")
            return None
        if isinstance(value, float) and value.is_integer() and math.isfinite(value):
            return int(value)
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                f = float(value)
                if f.is_integer():
                    return int(f)
            except ValueError:
                pass
        problems.add(path, f"{path} = {value!r} must be an integer")
        return None
    if typ is float:
        if isinstance(value, bool):
            problems.add(path, f"{path} = {value!r} must be a number")
            return None
        try:
            if isinstance(value, (int, float, str)):
                return float(value)
        except ValueError:
            pass
        except OverflowError:  # an integer beyond the float range (~1.8e308)
            text = str(value)
            problems.add(path, f"{path} = {text[:12]}... ({len(text)} digits) is too large for "
                                 f"a number")
            return None
        problems.add(path, f"{path} = {value!r} must be a number")
        return None
    if typ is str:
        if isinstance(value, str):
            return value
        problems.add(path, f"{path} = {value!r} must be a string")
        return None
    return value


def _field_type(cls, name):
    hint = {f.name: f.type for f in dataclasses.fields(cls)}[name]
    return {"int": int, "float": float, "bool": bool, "str": str}.get(hint, hint)


def _build_section(sec: str, data, problems: Problems):
    cls = _SECTIONS[sec]
    if not isinstance(data, dict):
        problems.add(sec, f"{sec} must be a table of keys, got {data!r}")
        return cls()
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        path = f"{sec}.{key}"
        if key not in names:
            problems.add(path, f'unknown key "{path}"' + _suggest(key, names, f"{sec}."))
            continue
        if sec == "grains" and key == "explicit":
            kwargs[key] = _build_explicit(value, problems)
            continue
        if sec == "output" and key == "grain_fields":
            if isinstance(value, str):
                value = [v.strip() for v in value.split(",") if v.strip()]
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                problems.add(path, f"{path} = {value!r} must be a list of names from "
                                   f"{list(GRAIN_FIELDS)}")
                continue
            bad = [v for v in value if v not in GRAIN_FIELDS]
            if bad:
                problems.add(path, f"{path} has unknown field(s) {bad}; allowed: "
                                   f"{list(GRAIN_FIELDS)}")
                continue
            kwargs[key] = tuple(dict.fromkeys(value))
            continue
        v = _coerce(path, value, _field_type(cls, key), problems)
        if v is not None:
            kwargs[key] = v
    return cls(**kwargs)


def _build_explicit(value, problems: Problems) -> tuple[ExplicitGrain, ...]:
    if not isinstance(value, (list, tuple)):
        problems.add("grains.explicit", f"grains.explicit must be a list of grain tables, got "
                                        f"{value!r}")
        return ()
    grains = []
    for k, g in enumerate(value):
        path = f"grains.explicit[{k}]"
        if not isinstance(g, dict):
            problems.add(path, f"{path} must be a table with keys {sorted(_EXPLICIT_KEYS)}")
            continue
        kw = {}
        for key, v in g.items():
            if key not in _EXPLICIT_KEYS:
                problems.add(f"{path}.{key}", f'unknown key "{path}.{key}"'
                             + _suggest(key, _EXPLICIT_KEYS, f"{path}."))
                continue
            c = _coerce(f"{path}.{key}", v, float, problems)
            if c is not None:
                kw[key] = c
        if "x" not in kw or "y" not in kw:
            problems.add(path, f"{path} needs x and y")
            continue
        grains.append(ExplicitGrain(**kw))
    return tuple(grains)


def scene_from_dict(data: dict, *, validate: bool = True, problems: Problems | None = None,
                    load=None) -> Scene:
    """Build (and by default validate) a scene from nested plain data, as read from TOML.

    Every problem is reported in one ConfigError: keys that cannot be read keep their
    defaults while the rest is validated. `problems` adds earlier ones (e.g. from
    ``--set``); `load` is passed to `validate_scene`."""
    problems = problems if problems is not None else Problems()
    if not isinstance(data, dict):
        raise ConfigError([f"a scene must be a table of sections, got {type(data).__name__}"])
    data = current_scene(data)  # keys renamed since (files written before keep them)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in _TOP_KEYS:
            problems.add(key, f'unknown key "{key}"' + _suggest(key, _TOP_KEYS))
        elif key == "seed":
            v = _coerce("seed", value, int, problems)
            if v is not None:
                kwargs["seed"] = v
        elif key == "name":
            v = _coerce("name", value, str, problems)
            if v is not None:
                kwargs["name"] = v
        else:
            kwargs[key] = _build_section(key, value, problems)
    scene = Scene(**kwargs)
    if validate:
        validate_scene(scene, problems, load=load)
    elif problems:
        raise ConfigError(problems)
    return scene


def merge(base: dict, override: dict) -> dict:
    """Deep-merge plain scene data (override wins)."""
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


# Short names the paper uses, accepted by --set.
ALIASES = {"beta": "protocol.beta_deg", "D": "grains.d_large", "dt": "protocol.dt",
           "g": "protocol.g", "steps": "protocol.steps", "threads": "parallel.threads"}


def _unknown_bare_key(key: str) -> str:
    """The message for a bare key no section has: the closest key, alias or section.key,
    with what it stands for."""
    bare = {f.name: f"{s}.{f.name}" for s, c in _SECTIONS.items() for f in dataclasses.fields(c)}
    paths = {v: v for v in bare.values()}
    names = {**bare, **ALIASES, **paths, **{k: k for k in _TOP_KEYS - set(_SECTIONS)}}
    close = difflib.get_close_matches(key, list(names), n=1, cutoff=0.6)
    if close:
        what = names[close[0]]
        meaning = f" ({what})" if what != close[0] else ""
        return f'unknown key "{key}"; did you mean "{close[0]}"{meaning}?'
    return (f'unknown key "{key}": give section.key (e.g. protocol.beta_deg; sim-run '
            f'--show-scene lists them), a key that only one section has, or an alias '
            f'({", ".join(ALIASES)})')


def parse_assignment(text: str) -> dict:
    """``"protocol.beta_deg=17"`` (or ``beta_deg=17``, or an alias ``beta=17``) -> nested dict."""
    if "=" not in text:
        raise ConfigError([f'--set "{text}" must look like section.key=value (e.g. protocol.beta_deg=17)'])
    key, raw = (s.strip() for s in text.split("=", 1))
    key = ALIASES.get(key, key)
    parts = key.split(".")
    if len(parts) == 1 and key not in _TOP_KEYS:
        owners = [s for s, cls in _SECTIONS.items() if key in {f.name for f in dataclasses.fields(cls)}]
        if len(owners) == 1:
            parts = [owners[0], key]
        elif owners:
            raise ConfigError([f'key "{key}" is in several sections '
                               f'({", ".join(f"{o}.{key}" for o in owners)}): give one'])
        else:
            raise ConfigError([_unknown_bare_key(key)])
    value: Any = raw
    try:  # TOML literal syntax for numbers, booleans, strings, lists
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    nested: dict = {}
    cur = nested
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return nested


def scene_toml(scene: Scene) -> str:
    """The scene as a TOML file that `load_scene_data` (sim-run --scene) reads back as the
    same scene."""
    import tomli_w

    data = json.loads(scene.to_json())
    head = {k: data.pop(k) for k in ("name", "seed")}
    return tomli_w.dumps({**head, **data})


def load_toml(path: str | Path, what: str = "scene file") -> dict:
    """Read a TOML file; ConfigError with one line saying why it cannot be read."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError([f"{what} {path} does not exist"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{what} {path} is not valid TOML: {exc}"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{what} {path} cannot be read: {exc}"]) from None


def load_scene_data(path: str | Path) -> dict:
    return load_toml(path, "scene file")


# ---------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------

def _range(problems: Problems, path, value, lo=None, hi=None, *, lo_open=False, hi_open=False):
    if isinstance(value, float) and not math.isfinite(value):
        problems.add(path, f"{path} = {value} must be finite")
        return
    bad = (lo is not None and (value < lo or (lo_open and value == lo))) or \
          (hi is not None and (value > hi or (hi_open and value == hi)))
    if bad:
        left = "(" if lo_open or lo is None else "["
        right = ")" if hi_open or hi is None else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        problems.add(path, f"{path} = {value!r} is out of range {left}{lo_s}, {hi_s}{right}")


def stability_dt_limit(scene: Scene, load=None) -> tuple[float, str]:
    """Largest dt the scene is expected to run at, and what sets it (`sim.stability`:
    damping, the speeds of the start, and the contact stiffness at the overlaps the load
    produces). `load` (`sim.stability.Load`) replaces the fall from the placement."""
    from sim.stability import dt_limit

    dt_max, why, _ = dt_limit(scene, load)
    return dt_max, why


# Keys the checks that combine several keys read (a problem with any of them skips the
# check: its verdict would rest on a value that is not the one asked for).
_DT_KEYS = ("grains", "chute", "contact.gamma_n", "contact.gamma_s", "contact.rotation",
            "protocol.dt", "protocol.g", "protocol.gravity", "protocol.damping_velocity")
_CELL_KEYS = ("grains", "chute.length", "chute.base", "chute.base_diameter", "neighbor.skin")


def validate_scene(scene: Scene, problems: Problems | None = None, *, load=None) -> None:
    """Raise ConfigError listing every problem of the scene (and those in `problems`,
    found while building it), or return None. `load`: see `stability_dt_limit`."""
    p = problems if problems is not None else Problems()
    g, c, ch, pr, o, nb = scene.grains, scene.contact, scene.chute, scene.protocol, scene.output, scene.neighbor
    _range(p, "seed", scene.seed, 0, 2**63 - 1)
    _range(p, "grains.n_small", g.n_small, 0, 10_000_000)
    _range(p, "grains.n_large", g.n_large, 0, 10_000_000)
    _range(p, "grains.d_small", g.d_small, 0.05, 100.0)
    _range(p, "grains.d_large", g.d_large, 0.05, 100.0)
    _range(p, "grains.d_small_min", g.d_small_min, 0.05, g.d_small if math.isfinite(g.d_small) else None)
    _range(p, "grains.fill_fraction", g.fill_fraction, 0.01, 0.6)
    if pr.damping_velocity not in DAMPING_VELOCITIES:
        p.add("protocol.damping_velocity",
              f'protocol.damping_velocity = "{pr.damping_velocity}" must be one of '
              f'{", ".join(DAMPING_VELOCITIES)}')
    if g.large_placement not in ("random", "base"):
        p.add("grains.large_placement",
              f'grains.large_placement = "{g.large_placement}" must be "random" or "base"')
    if not g.explicit and g.n_small + g.n_large == 0:
        p.add("grains", "grains: the scene has no grains (n_small + n_large = 0 and no "
                        "explicit grains)")
    _range(p, "contact.mu", c.mu, 0.0, 100.0)
    _range(p, "contact.gamma_n", c.gamma_n, 0.0, 1e6)
    _range(p, "contact.gamma_s", c.gamma_s, 0.0, 1e6)
    if c.precision not in PRECISIONS:
        p.add("contact.precision",
              f'contact.precision = "{c.precision}" must be one of {", ".join(PRECISIONS)}')
    _range(p, "chute.length", ch.length, 1.0, 1e7)
    _range(p, "chute.height", ch.height, 1.0, 1e6)
    _range(p, "chute.base_diameter", ch.base_diameter, 0.05, 10.0)
    _range(p, "chute.base_spacing_ratio", ch.base_spacing_ratio, 1.0, 1.5)
    _range(p, "protocol.beta_deg", pr.beta_deg, -90.0, 90.0)
    _range(p, "protocol.g", pr.g, 0.0, 1e4)
    _range(p, "protocol.dt", pr.dt, 0.0, 0.1, lo_open=True)
    _range(p, "protocol.settle_steps", pr.settle_steps, 0, 10**12)
    _range(p, "protocol.steps", pr.steps, 0, 10**12)
    _range(p, "output.interval", o.interval, 1, 10**12)
    _range(p, "output.layer_width", o.layer_width, 0.01, 1000.0)
    _range(p, "output.profile_stride", o.profile_stride, 1, 10**9)
    _range(p, "output.stress_stride", o.stress_stride, 1, 10**9)
    _range(p, "neighbor.skin", nb.skin, 0.01, 5.0)
    _range(p, "neighbor.sort_interval", nb.sort_interval, 0, 10**12)
    if nb.rebuild_criterion not in REBUILD_CRITERIA:
        p.add("neighbor.rebuild_criterion",
              f'neighbor.rebuild_criterion = "{nb.rebuild_criterion}" must be one of '
              f'{", ".join(REBUILD_CRITERIA)}')
    _range(p, "parallel.threads", scene.parallel.threads, 1, 256)
    for k, e in enumerate(g.explicit):
        _range(p, f"grains.explicit[{k}].diameter", e.diameter, 0.05, 100.0)
        if not p.bad("chute.length"):
            _range(p, f"grains.explicit[{k}].x", e.x, 0.0, ch.length, hi_open=True)
        if not p.bad("chute.height"):
            lo_y = 0.0 if ch.base else None
            # a grain whose disk reaches through the top wall starts where no step could
            # have put it (the wall reflects a centre at height - R)
            hi_y = ch.height - 0.5 * e.diameter if ch.top_wall else None
            _range(p, f"grains.explicit[{k}].y", e.y, lo_y, hi_y)
        for key in ("vx", "vy", "omega"):
            v = getattr(e, key)
            if not math.isfinite(v):
                p.add(f"grains.explicit[{k}].{key}",
                      f"grains.explicit[{k}].{key} = {v} must be finite")

    # checks that combine keys: each only when the keys it reads are sound
    if not p.bad(*_CELL_KEYS):
        d_max = max([g.d_small, g.d_large if g.n_large else 0.0] + [e.diameter for e in g.explicit]
                    + ([ch.base_diameter] if ch.base else []))  # the base disks are in the cells too
        if d_max + nb.skin > ch.length / 3:
            p.add("chute.length",
                  f"chute.length = {ch.length:g} must be at least 3 x (largest diameter + "
                  f"neighbor.skin) = {3 * (d_max + nb.skin):g} for the periodic neighbour cells")
    if not p.bad("chute") and ch.base and ch.base_pitch < ch.base_diameter:
        p.add("chute.base_spacing_ratio",
              f"chute.base_spacing_ratio = {ch.base_spacing_ratio:g} makes the base disks "
              f"overlap")
    if not p.bad("grains", "chute"):
        _check_explicit_overlaps(scene, p)
    if not p.bad(*_DT_KEYS):
        from sim.stability import dt_limit

        dt_max, why, infeasible = dt_limit(scene, load)
        if infeasible:
            p.add("protocol.g", infeasible)
        elif pr.dt > dt_max:
            p.add("protocol.dt", f"protocol.dt = {pr.dt:g} is too large: it must be at most "
                                 f"{dt_max:.3g}, set by {why}")
    if p:
        raise ConfigError(p)


def _check_explicit_overlaps(scene: Scene, p: Problems) -> None:
    """Explicit grains may touch but not overlap each other or the base by more than 2%."""
    g, ch = scene.grains, scene.chute
    if not g.explicit:
        return
    import numpy as np  # local: config stays importable without the numeric stack's cost

    x = np.array([e.x for e in g.explicit])
    y = np.array([e.y for e in g.explicit])
    d = np.array([e.diameter for e in g.explicit])
    L = ch.length
    for i in range(len(x)):
        dx = x[i + 1:] - x[i]
        dx -= L * np.round(dx / L)
        r = np.hypot(dx, y[i + 1:] - y[i])
        contact = 0.5 * (d[i] + d[i + 1:])
        bad = np.nonzero(r < 0.98 * contact)[0]
        for j in bad[:3]:
            p.add(f"grains.explicit[{i}]",
                  f"grains.explicit[{i}] and grains.explicit[{i + 1 + j}] overlap: distance "
                  f"{r[j]:.4g} < contact distance {contact[j]:.4g}")
    if ch.base:
        for i in range(len(x)):
            k = np.arange(ch.n_base)
            bx = (k + 0.5) * ch.base_pitch
            dx = bx - x[i]
            dx -= L * np.round(dx / L)
            r = np.hypot(dx, y[i]).min()
            contact = 0.5 * (d[i] + ch.base_diameter)
            if r < 0.98 * contact:
                p.add(f"grains.explicit[{i}]",
                      f"grains.explicit[{i}] overlaps the base: distance {r:.4g} to the nearest "
                      f"base disk < contact distance {contact:.4g}; raise y")
