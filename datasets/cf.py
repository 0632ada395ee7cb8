"""CF-1.11 metadata helpers: global attribute defaults, history lines, attribute coercion.

Everything here is plain Python: the writer turns the results into netCDF attributes.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Mapping
from importlib import metadata

import numpy as np

from datasets import schema

DISTRIBUTION = "chute-segregation"

REFERENCES = (
    "D. Hirshfeld and D. C. Rapaport, Molecular dynamics studies of grain segregation in "
    "sheared flow, Phys. Rev. E 56 (1997)"
)

UNITS_COMMENT = (
    "All quantities are in reduced units (units = \"1\"): length = small-grain diameter d, "
    "mass = mass m of a unit-diameter grain, energy = LJ epsilon, "
    "time = sqrt(m d^2 / epsilon). Heights are measured above the line through the base "
    "disk centres."
)

HEIGHT_REFERENCE = "height above the line through the base disk centres"


def software_version() -> str:
    """Installed version of the chute-segregation distribution ("unknown" if not installed)."""
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "unknown"


def utc_now() -> str:
    """Current UTC time as ISO 8601 with a ``Z`` suffix, to the second."""
    now = _dt.datetime.now(_dt.UTC).replace(microsecond=0)
    return now.isoformat().replace("+00:00", "Z")


def history_line(command_line: str, when: str | None = None) -> str:
    """One CF ``history`` line: ``"<ISO 8601 UTC time>: <command line>"``.

    Parameters
    ----------
    command_line : str
        The command that produced or modified the file.
    when : str, optional
        Timestamp to use; the current UTC time by default.
    """
    return f"{when or utc_now()}: {command_line}"


def append_history(history: str | None, line: str) -> str:
    """Append `line` to an existing ``history`` attribute (oldest line first)."""
    return f"{history.rstrip()}\n{line}" if history else line


def global_defaults(version: str | None = None) -> dict[str, str]:
    """Global attributes every run file carries unless the caller overrides them.

    Parameters
    ----------
    version : str, optional
        Software version for ``source``; the installed version by default.

    Returns
    -------
    dict
        ``Conventions``, ``title``, ``institution``, ``source``, ``references``,
        ``comment`` and ``height_reference``.
    """
    return {
        "Conventions": schema.CONVENTIONS,
        "title": "2D granular chute flow: molecular dynamics run",
        "institution": "chute-segregation project",
        "source": f"{DISTRIBUTION} {version or software_version()}",
        "references": REFERENCES,
        "comment": UNITS_COMMENT,
        "height_reference": HEIGHT_REFERENCE,
    }


def _json_default(obj):
    # numpy scalars and arrays reach us from scene dataclasses; JSON knows neither.
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def to_json(value) -> str:
    """Serialise `value` to compact, key-sorted JSON (numpy scalars and paths allowed)."""
    return json.dumps(value, sort_keys=True, default=_json_default, allow_nan=True)


def coerce_attr(name: str, value):
    """Turn a Python value into something netCDF stores as a global attribute.

    Parameters
    ----------
    name : str
        Attribute name, used in error messages.
    value : str, int, float, bool, numpy scalar or 1-D array, dict, list, tuple, path
        The value.

    Returns
    -------
    str, int, float, numpy scalar or numpy.ndarray
        ``bool`` becomes ``int8`` 0/1 (netCDF has no boolean type); ``dict``, ``list`` and
        ``tuple`` become a JSON string; paths become strings; the rest passes through.

    Raises
    ------
    ValueError
        For ``None`` (netCDF has no null) or a multi-dimensional array.
    TypeError
        For any other type.
    """
    if value is None:
        raise ValueError(
            f"attribute {name!r} is None: netCDF has no null value; omit the attribute, "
            f"or use NaN (numbers) or \"\" (text)"
        )
    # bool before int: bool is a subclass of int.
    if isinstance(value, (bool, np.bool_)):
        return np.int8(1 if value else 0)
    if isinstance(value, (str, int, float, np.integer, np.floating)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (Mapping, list, tuple)):
        return to_json(value)
    if isinstance(value, np.ndarray):
        if value.ndim != 1 or value.dtype.kind not in "iuf":
            raise ValueError(f"attribute {name!r}: only 1-D numeric arrays can be stored")
        return value
    raise TypeError(f"attribute {name!r}: cannot store a {type(value).__name__} in netCDF")


def variable_attributes(var: schema.Var) -> dict:
    """The netCDF attributes of one schema variable (``long_name``, ``units``, extras).

    ``flag_values`` is cast to the variable's own type, as CF requires; boundary variables
    (`schema.BOUNDS_VARIABLES`) inherit ``long_name`` and ``units`` from their parent.
    """
    attrs: dict = {}
    if var.name not in schema.BOUNDS_VARIABLES:
        attrs["long_name"] = var.long_name
        if var.units is not None:
            attrs["units"] = var.units
    for key, value in var.attrs.items():
        if key == "flag_values":
            value = np.asarray(value, dtype=var.dtype)
        attrs[key] = value
    return attrs
