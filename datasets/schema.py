"""The run-dataset contract (schema version 1.2): dimensions, variables and attributes.

One table drives the writer, the validator and the reader, so the three cannot drift apart.
Everything is in reduced units (docs/model.md): length = small-grain diameter, mass = mass of a
unit-diameter grain, energy = LJ epsilon; CF wants ``units = "1"`` for such quantities and the
scales are stated in the global ``comment``.

Layout of one run file::

    dimensions  time (unlimited), grain, layer, nv = 2, base, event (unlimited)
    coords      time(time), step(time), grain(grain), layer(layer), layer_bounds(layer, nv)
    static      diameter, mass, species (grain); base_x (base)
    records     per grain (time, grain): x, y, vx, vy, omega         -- opt-in per scene
                per sample (time): mean_vx, mean_height_large, ...
                profiles (time, layer): vx_layer, omega_layer, count_layer, ...
                stresses (time, layer): stress_yx_layer, ...; base_traction_x, ... (time)
                                                                  -- opt-in per scene
    events      event_time, event_step, event_kind, event_message (event)

Versions (readers accept every 1.x file):

- 1.0: ``event_message`` is a variable-length string.
- 1.1: ``event_message`` is a fixed-length UTF-8 character array ``(event, event_chars)``
  (netCDF-C/HDF5 crash when a file with variable-length strings is opened again while
  another handle of it is open, closed and reopened; fixed-length text does not trigger
  it); the global attribute ``scene_key`` (`datasets.identity`) is required. A run
  derived from another run file names it in ``parent_run_id`` and ``parent_path``; one
  that starts from that file's state at a time also has ``parent_time`` (a rerun of the
  parent's scene from scratch has none). A run whose settling was shared with other runs
  (a settle-once sweep) names the settled pile it started from in ``pile_run_id`` and
  ``pile_path`` (provenance only: it is the same trajectory as the run that settles
  itself). A run continued (extended) from a state saved by other software or on another
  machine says how in ``inexact_continuation``. Event kind ``extend``: the run was
  continued for more measured steps in the same file.
- 1.2: a scene with ``output.stress = true`` adds the layer stresses
  (``stress_xx_layer`` .. ``kinetic_stress_yy_layer``), ``stress_steps``, the base
  traction (``base_traction_x``, ``base_traction_y``) and the energy budget
  (``elastic_energy``, ``gravity_potential_energy``, ``dissipated_normal``,
  ``dissipated_viscous``, ``dissipated_coulomb``); files without them are as in 1.1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

SCHEMA_NAME = "chute-run"
SCHEMA_VERSION = "1.2"
SCHEMA_MAJOR = 1
CONVENTIONS = "CF-1.11"

# Dimension names: the only place they are spelled.
TIME, GRAIN, LAYER, NV, BASE, EVENT = "time", "grain", "layer", "nv", "base", "event"
# Characters of one event message in the file (schema 1.1: fixed-length text; longer
# messages are cut at a character boundary and end in TRUNCATION_MARK).
EVENT_CHARS, EVENT_MESSAGE_BYTES, TRUNCATION_MARK = "event_chars", 512, " [...]"
RUN = "run"  # added by the multi-run reader, never stored in a file

# Species codes of the `species` variable.
SMALL, LARGE = 0, 1

# Event kinds of the `event_kind` variable (flag_values / flag_meanings).
EVENT_KINDS = {
    "run_start": 0,
    "settle_start": 1,
    "settle_end": 2,
    "tilt": 3,
    "flush": 4,
    "restart": 5,
    "run_end": 6,
    "warning": 7,
    "extend": 8,
}

# Values of the global `run_status` attribute. A failed run is "failed: <reason>".
RUN_STATUS_RUNNING = "running"
RUN_STATUS_COMPLETED = "completed"
RUN_STATUS_INTERRUPTED = "interrupted"
RUN_STATUS_FAILED_PREFIX = "failed"

# When a variable is present. None: always. "rotation": only for scenes with the transverse
# force (rotating grains). "grain_field": per-grain series the scene asked for in
# output.grain_fields (and, for omega, only when rotating). "stress": only for scenes with
# output.stress = true (since 1.2).
ALWAYS, ROTATION, GRAIN_FIELD, STRESS = None, "rotation", "grain_field", "stress"

# Role of a variable: "coord" and "static" are written once (or per record for the time
# coordinates), "record" is appended every sample, "event" every event.
COORD, STATIC, RECORD, EVENT_ROLE = "coord", "static", "record", "event"


@dataclass(frozen=True)
class Var:
    name: str
    dims: tuple[str, ...]
    dtype: str  # numpy dtype string; "str" for text (fixed-length UTF-8 since 1.1)
    long_name: str
    role: str
    units: str | None = "1"
    when: str | None = ALWAYS
    attrs: dict = field(default_factory=dict)


_PROFILE_CELLS = "time: mean layer: mean"
_PROFILE_COMMENT = (
    "accumulated over every profile_stride-th integration step (by default every 10th, "
    "at most the record interval apart) of the sample interval ending at this time "
    "(profile_steps of them), averaged "
    "horizontally over the whole chute length; a grain belongs to the layer that holds its "
    "centre"
)

_STRESS_CELLS = "time: mean layer: mean"
_STRESS_COMMENT = (
    "Cauchy stress in reduced units (force per unit length), tension positive: sigma_ab is "
    "the b component of the force per unit length across a plane whose normal is a, so "
    "the pile's weight makes stress_yy negative; kinetic part (velocity fluctuations about "
    "the layer's mass-weighted mean over the interval) plus contact part (sum of r_a f_b "
    "over the contacts, each branch vector split over the layers it crosses by the share "
    "of its height range inside each), over the layer area; sampled every stress_stride-th "
    "integration step of the interval ending at this time (stress_steps of them)"
)
_KINETIC_COMMENT = (
    "minus the sum of m (v_a - <v_a>)(v_b - <v_b>) over the grains whose centre lies in the "
    "layer, over the layer area; <v> the layer's mass-weighted mean velocity over the "
    "interval; sampled as stress_yy_layer is"
)
_DISSIPATION_COMMENT = (
    "the power the contact forces dissipate (gamma_n (v . rhat)**2; |F_t| |v_s| with the "
    "transverse force below or at its Coulomb limit mu |f_n|), sampled every stress_stride-th "
    "step and counted for stress_stride steps each; with the change of kinetic, rotational "
    "and elastic energy it balances the work of gravity"
)
_BASE_COMMENT = (
    "sum of the contact forces on the fixed base disks over the chute length, mean over the "
    "stress samples of the interval ending at this time; in steady flow it balances the "
    "weight of the grains: x = M g sin(beta) / L, y = -M g cos(beta) / L"
)

VARIABLES: tuple[Var, ...] = (
    # --- coordinates -------------------------------------------------------------------
    Var("time", (TIME,), "f8", "time since the tilt", COORD,
        attrs={"comment": "reduced time units; t = 0 at the tilt, negative during settling"}),
    Var("step", (TIME,), "i8", "integration step since the start of the run", COORD, units=None),
    Var("grain", (GRAIN,), "i4", "grain index", COORD, units=None),
    Var("layer", (LAYER,), "f8", "height of the layer centre above the base line", COORD,
        attrs={"axis": "Z", "positive": "up", "bounds": "layer_bounds"}),
    Var("layer_bounds", (LAYER, NV), "f8", "layer lower and upper height", COORD),
    # --- static per grain / base --------------------------------------------------------
    Var("diameter", (GRAIN,), "f8", "grain diameter", STATIC),
    Var("mass", (GRAIN,), "f8", "grain mass", STATIC),
    Var("species", (GRAIN,), "i1", "grain species", STATIC, units=None,
        attrs={"flag_values": [SMALL, LARGE], "flag_meanings": "small large"}),
    Var("base_x", (BASE,), "f8", "downstream position of the fixed base disks", STATIC,
        attrs={"comment": "base disk centres lie on the line y = 0"}),
    # --- per-grain series (opt-in) --------------------------------------------------------
    Var("x", (TIME, GRAIN), "f8", "downstream position of the grain centre, unwrapped",
        RECORD, when=GRAIN_FIELD,
        attrs={"comment": "periodic images are unwrapped: x - x(time=0) is the distance travelled"}),
    Var("y", (TIME, GRAIN), "f8", "height of the grain centre above the base line", RECORD,
        when=GRAIN_FIELD),
    Var("vx", (TIME, GRAIN), "f8", "downstream velocity", RECORD, when=GRAIN_FIELD),
    Var("vy", (TIME, GRAIN), "f8", "cross-flow (upward) velocity", RECORD, when=GRAIN_FIELD),
    Var("omega", (TIME, GRAIN), "f8", "angular velocity, counter-clockwise positive", RECORD,
        when=GRAIN_FIELD),
    # --- per-sample scalars ---------------------------------------------------------------
    Var("mean_vx", (TIME,), "f8", "mean downstream velocity of all grains (flow speed)", RECORD),
    Var("mean_height_large", (TIME,), "f8", "mean height of the large grains", RECORD,
        attrs={"comment": "NaN when the run has no large grains"}),
    Var("min_height_large", (TIME,), "f8", "minimum height of the large grains", RECORD,
        attrs={"comment": "NaN when the run has no large grains"}),
    Var("mean_height_small", (TIME,), "f8", "mean height of the small grains", RECORD),
    Var("mean_downstream_distance", (TIME,), "f8",
        "mean downstream distance travelled by all grains since the tilt", RECORD),
    Var("surface_height", (TIME,), "f8", "height of the free surface", RECORD,
        attrs={"comment": "mean over columns of width 2 of the highest grain top (y + d/2) in "
                          "each column"}),
    Var("kinetic_energy", (TIME,), "f8", "translational kinetic energy of all grains", RECORD),
    Var("rotational_energy", (TIME,), "f8", "rotational kinetic energy of all grains", RECORD,
        when=ROTATION),
    Var("max_overlap", (TIME,), "f8",
        "largest overlap (d_i + d_j)/2 - r_ij among contacts at the sample, over the pair "
        "contact distance", RECORD),
    Var("neighbor_rebuilds", (TIME,), "i8", "neighbour-list rebuilds since the previous sample",
        RECORD, units=None),
    # --- layer profiles -------------------------------------------------------------------
    Var("profile_steps", (TIME,), "i8", "integration steps accumulated in the layer profiles",
        RECORD, units=None),
    Var("vx_layer", (TIME, LAYER), "f8", "layer-mean downstream velocity", RECORD,
        attrs={"cell_methods": _PROFILE_CELLS, "comment": _PROFILE_COMMENT}),
    Var("omega_layer", (TIME, LAYER), "f8", "layer-mean angular velocity, counter-clockwise "
        "positive", RECORD, when=ROTATION,
        attrs={"cell_methods": _PROFILE_CELLS, "comment": _PROFILE_COMMENT}),
    Var("count_layer", (TIME, LAYER), "f8", "mean number of grains in the layer", RECORD,
        attrs={"cell_methods": _PROFILE_CELLS, "comment": _PROFILE_COMMENT}),
    Var("count_large_layer", (TIME, LAYER), "f8", "mean number of large grains in the layer",
        RECORD, attrs={"cell_methods": _PROFILE_CELLS, "comment": _PROFILE_COMMENT}),
    Var("area_fraction_layer", (TIME, LAYER), "f8",
        "area of the grains whose centre lies in the layer over the layer area", RECORD,
        attrs={"cell_methods": _PROFILE_CELLS, "comment": _PROFILE_COMMENT}),
    # --- stresses and the base (output.stress; since 1.2) ---------------------------------
    Var("stress_steps", (TIME,), "i8", "integration steps sampled in the stresses and the base "
        "traction", RECORD, units=None, when=STRESS),
    Var("stress_xx_layer", (TIME, LAYER), "f8", "layer stress, xx component", RECORD,
        when=STRESS, attrs={"cell_methods": _STRESS_CELLS, "comment": _STRESS_COMMENT}),
    Var("stress_xy_layer", (TIME, LAYER), "f8",
        "layer stress, x-normal plane, y (upward) force component", RECORD, when=STRESS,
        attrs={"cell_methods": _STRESS_CELLS, "comment": _STRESS_COMMENT}),
    Var("stress_yx_layer", (TIME, LAYER), "f8",
        "layer shear stress: y-normal (horizontal) plane, x (downstream) force component",
        RECORD, when=STRESS, attrs={"cell_methods": _STRESS_CELLS, "comment": _STRESS_COMMENT}),
    Var("stress_yy_layer", (TIME, LAYER), "f8",
        "layer normal stress on horizontal planes (minus the pressure they carry)", RECORD,
        when=STRESS, attrs={"cell_methods": _STRESS_CELLS, "comment": _STRESS_COMMENT}),
    Var("kinetic_stress_xx_layer", (TIME, LAYER), "f8",
        "kinetic part of the layer stress, xx component", RECORD, when=STRESS,
        attrs={"cell_methods": _STRESS_CELLS, "comment": _KINETIC_COMMENT}),
    Var("kinetic_stress_xy_layer", (TIME, LAYER), "f8",
        "kinetic part of the layer stress, xy (= yx) component", RECORD, when=STRESS,
        attrs={"cell_methods": _STRESS_CELLS, "comment": _KINETIC_COMMENT}),
    Var("kinetic_stress_yy_layer", (TIME, LAYER), "f8",
        "kinetic part of the layer stress, yy component", RECORD, when=STRESS,
        attrs={"cell_methods": _STRESS_CELLS, "comment": _KINETIC_COMMENT}),
    Var("base_traction_x", (TIME,), "f8",
        "downstream force of the grains on the base per unit chute length", RECORD,
        when=STRESS, attrs={"cell_methods": "time: mean", "comment": _BASE_COMMENT}),
    Var("base_traction_y", (TIME,), "f8",
        "upward force of the grains on the base per unit chute length", RECORD,
        when=STRESS, attrs={"cell_methods": "time: mean", "comment": _BASE_COMMENT}),
    Var("elastic_energy", (TIME,), "f8", "elastic energy of all contacts", RECORD,
        when=STRESS, attrs={"comment": "sum over the contacts of the contact law's potential "
                                       "(zero at the contact distance), at the record"}),
    Var("gravity_potential_energy", (TIME,), "f8",
        "potential energy of the grains in the current gravity", RECORD, when=STRESS,
        attrs={"comment": "-sum m g . r over the grains, r with x unwrapped, at the record; "
                          "its decrease between records is the work of gravity"}),
    Var("dissipated_normal", (TIME,), "f8",
        "energy dissipated by the normal damping since the previous record", RECORD,
        when=STRESS, attrs={"comment": _DISSIPATION_COMMENT}),
    Var("dissipated_viscous", (TIME,), "f8",
        "energy dissipated by the transverse force below its Coulomb limit since the "
        "previous record", RECORD, when=STRESS, attrs={"comment": _DISSIPATION_COMMENT}),
    Var("dissipated_coulomb", (TIME,), "f8",
        "energy dissipated by Coulomb-limited sliding since the previous record", RECORD,
        when=STRESS, attrs={"comment": _DISSIPATION_COMMENT}),
    # --- event log ------------------------------------------------------------------------
    Var("event_time", (EVENT,), "f8", "time of the event since the tilt", EVENT_ROLE),
    Var("event_step", (EVENT,), "i8", "integration step of the event", EVENT_ROLE, units=None),
    Var("event_kind", (EVENT,), "i1", "kind of event", EVENT_ROLE, units=None,
        attrs={"flag_values": list(EVENT_KINDS.values()),
               "flag_meanings": " ".join(EVENT_KINDS)}),
    Var("event_message", (EVENT,), "str", "event description", EVENT_ROLE, units=None),
)

VARIABLES_BY_NAME = {v.name: v for v in VARIABLES}

# The (time, layer) stress variables of a scene with output.stress, and its three
# dissipation terms (normal damping, transverse force below and at its Coulomb limit).
STRESS_LAYER_VARIABLES = tuple(v.name for v in VARIABLES
                               if v.when == STRESS and v.dims == (TIME, LAYER))
DISSIPATION_VARIABLES = ("dissipated_normal", "dissipated_viscous", "dissipated_coulomb")

# Per-grain series a scene may ask for (output.grain_fields).
GRAIN_FIELDS = ("x", "y", "vx", "vy", "omega")

# Global attributes every run file carries (besides param_* and the CF ones).
REQUIRED_ATTRS = (
    "Conventions", "title", "institution", "source", "history", "references", "comment",
    "schema_name", "schema_version", "run_id", "run_status", "seed", "scene_json",
    "software_version", "command_line", "date_created", "rotation", "height_reference",
    "dt", "layer_width", "chute_length", "base_diameter", "base_pitch", "scene_key",
)

# Required attributes that older minor versions of the schema did not have, with the
# version that introduced them: a 1.0 file without `scene_key` is valid (readers compute
# it from scene_json).
REQUIRED_SINCE = {"scene_key": (1, 1)}

# Names that changed in 1.1, old -> new: "spacing" was both the base disks' centre spacing
# over their diameter (a ratio, the scene's chute.base_spacing) and the spacing used (a
# length, the attribute base_spacing). Readers present older files under the new names;
# scenes written with the old key are read under the new one.
RENAMED_ATTRS = {"base_spacing": "base_pitch",
                 "param_chute_base_spacing": "param_chute_base_spacing_ratio"}
RENAMED_SCENE_KEYS = {("chute", "base_spacing"): ("chute", "base_spacing_ratio")}
RENAMED_IN = (1, 1)

# Prefix of the typed scene-parameter attributes: param_<section>_<key>, e.g.
# param_protocol_beta_deg. Booleans are stored as int8 0/1 (netCDF has no bool).
PARAM_PREFIX = "param_"

# Run parameters the multi-run reader lifts to coordinates along `run`:
# coordinate name -> global attribute.
RUN_COORDINATES = {
    "beta_deg": "param_protocol_beta_deg",
    "d_large": "param_grains_d_large",
    "d_small_min": "param_grains_d_small_min",
    "n_small": "param_grains_n_small",
    "n_large": "param_grains_n_large",
    "rotation": "rotation",
    "mu": "param_contact_mu",
    "gamma_n": "param_contact_gamma_n",
    "gamma_s": "param_contact_gamma_s",
    "g": "param_protocol_g",
    "dt": "dt",
    "seed": "seed",
    "run_status": "run_status",
}


def expected_variables(*, rotation: bool, grain_fields: tuple[str, ...] | list[str],
                       stress: bool = False) -> list[Var]:
    """The variables a file of this kind must hold (and the only ones it may hold)."""
    out = []
    for v in VARIABLES:
        if v.when == ROTATION and not rotation:
            continue
        if v.when == STRESS and not stress:
            continue
        if v.when == GRAIN_FIELD:
            if v.name not in grain_fields or (v.name == "omega" and not rotation):
                continue
        out.append(v)
    return out


# --- additions used by the writer, validator and reader (names above are frozen) ----------

# Global attributes the writer sets itself; a caller may not pass them.
WRITER_ATTRS = ("Conventions", "schema_name", "schema_version", "run_status", "date_created")

# Global attributes with defaults in datasets.cf that a caller may override
# (``history`` is extended, not replaced: the writer appends its own line).
DEFAULTED_ATTRS = ("title", "institution", "source", "references", "comment",
                   "height_reference", "history")

# Further global attributes a caller may add (ACDD-style discovery metadata, provenance).
OPTIONAL_ATTRS = ("summary", "keywords", "license", "creator_name", "creator_email",
                  "project", "acknowledgement", "resumed_from", "date_modified",
                  "parent_run_id", "parent_path", "parent_time",
                  "pile_run_id", "pile_path", "inexact_continuation")


def parse_schema_version(text: str) -> tuple[int, int]:
    """``"1.0"`` -> ``(1, 0)``; raises ValueError for anything that is not ``MAJOR.MINOR``."""
    major, minor = str(text).strip().split(".")
    return int(major), int(minor)


def is_run_status(text: str) -> bool:
    """Whether `text` is a valid ``run_status`` value."""
    return text in (RUN_STATUS_RUNNING, RUN_STATUS_COMPLETED, RUN_STATUS_INTERRUPTED) or (
        text == RUN_STATUS_FAILED_PREFIX or text.startswith(RUN_STATUS_FAILED_PREFIX + ": ")
    )


def required_attrs(version: tuple[int, int]) -> tuple[str, ...]:
    """The global attributes a file of schema `version` (major, minor) must carry, under
    the names that version used."""
    old_name = {new: old for old, new in RENAMED_ATTRS.items()}
    return tuple(a if version >= RENAMED_IN else old_name.get(a, a) for a in REQUIRED_ATTRS
                 if REQUIRED_SINCE.get(a, (0, 0)) <= version)


def current_attrs(attrs: dict) -> dict:
    """Global attributes under the current names (`RENAMED_ATTRS`), in their order; an
    attribute already present under its new name is kept as it is."""
    return {(new if (new := RENAMED_ATTRS.get(k)) and new not in attrs else k): v
            for k, v in attrs.items()}


def current_scene(scene: dict) -> dict:
    """Plain scene data (nested dicts) with renamed keys (`RENAMED_SCENE_KEYS`) under
    their current names; a copy where anything was renamed, else `scene` itself."""
    out = scene
    for (section, old), (new_section, new) in RENAMED_SCENE_KEYS.items():
        part = scene.get(section)
        if isinstance(part, dict) and old in part:
            if out is scene:
                out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in scene.items()}
            value = out[section].pop(old)
            out.setdefault(new_section, {}).setdefault(new, value)
    return out


def fit_event_message(message: str) -> str:
    """`message` cut to at most `EVENT_MESSAGE_BYTES` bytes of UTF-8 (at a character
    boundary, ending in `TRUNCATION_MARK` when cut)."""
    data = str(message).encode("utf-8")
    if len(data) <= EVENT_MESSAGE_BYTES:
        return str(message)
    room = EVENT_MESSAGE_BYTES - len(TRUNCATION_MARK.encode("utf-8"))
    return data[:room].decode("utf-8", errors="ignore") + TRUNCATION_MARK


def record_variables(*, rotation: bool, grain_fields: tuple[str, ...] | list[str],
                     stress: bool = False) -> list[Var]:
    """The per-sample variables `RunWriter.append` takes (time and step excluded)."""
    return [v for v in expected_variables(rotation=rotation, grain_fields=grain_fields,
                                          stress=stress)
            if v.role == RECORD]

# Boundary variables (CF 7.1) share their parent coordinate's long_name and units; CF
# checkers warn when they repeat them, so neither attribute is written (nor required) for
# these. The table's long_name documents them all the same.
BOUNDS_VARIABLES = frozenset(v.attrs["bounds"] for v in VARIABLES if "bounds" in v.attrs)
