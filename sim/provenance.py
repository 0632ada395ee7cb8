"""What a dataset records so that it can be rerun exactly: versions, commit, platform.

`provenance_attributes` gives the global attributes (names in
`datasets.writer.PROVENANCE_ATTRS`); the scene itself is ``scene_json`` and ``seed``
(`sim.simulation.dataset_attributes`). `differences` compares a dataset's record with this
installation, for ``sim-run --from``.
"""

from __future__ import annotations

import functools
import hashlib
import platform
import subprocess
import sys
from pathlib import Path

import netCDF4
import numba
import numpy as np

from sim import __version__

UNKNOWN = "unknown"


@functools.cache
def software_commit() -> str:
    """Git commit of the source tree this package runs from, ``"-dirty"`` appended when it
    has uncommitted changes; ``"unknown"`` outside a git checkout (an installed wheel)."""
    root = Path(__file__).resolve().parent.parent
    try:
        top = _git(root, "rev-parse", "--show-toplevel")
        if Path(top).resolve() != root:  # a repository around an installed copy, not ours
            return UNKNOWN
        commit = _git(root, "rev-parse", "HEAD")
        dirty = _git(root, "status", "--porcelain", "--untracked-files=no", "--", "sim",
                     "datasets")
    except (OSError, subprocess.SubprocessError, ValueError):
        return UNKNOWN
    return commit + ("-dirty" if dirty else "")


def _git(root: Path, *args: str) -> str:
    res = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                         timeout=10)
    if res.returncode != 0:
        raise ValueError(res.stderr.strip())
    return res.stdout.strip()


def provenance_attributes() -> dict[str, str]:
    """Global attributes recording the software and the machine of a run."""
    return {
        "software_commit": software_commit(),
        "python_version": platform.python_version(),
        "numpy_version": np.__version__,
        "numba_version": numba.__version__,
        "netcdf4_version": netCDF4.__version__,
        "hdf5_version": getattr(netCDF4, "__hdf5libversion__", UNKNOWN),
        "netcdf_library_version": getattr(netCDF4, "__netcdf4libversion__", UNKNOWN),
        "platform": f"{platform.platform()} {platform.machine()} ({sys.implementation.name})",
    }


# Attributes whose difference can change the numbers of a rerun (the platform can too, but
# is reported only: the same scene on another CPU usually matches).
_RESULT_RELEVANT = ("software_version", "software_commit", "numpy_version", "numba_version")


@functools.cache
def machine() -> dict[str, str]:
    """What the compiled kernels depend on besides the software: the CPU that Numba
    compiles for (its name and instruction-set features: FMA contraction and vector width
    follow them, and with them the last bits of every force) and the platform."""
    import llvmlite.binding as ll

    features = numba.config.CPU_FEATURES or ll.get_host_cpu_features().flatten()
    return {"cpu": numba.config.CPU_NAME or ll.get_host_cpu_name(),
            "cpu_features": hashlib.sha256(features.encode()).hexdigest()[:16],
            "platform": provenance_attributes()["platform"]}


def continuation_record() -> dict:
    """Software and machine of this process, as a checkpoint stores them: what a
    continuation must match to be bit-identical (`continuation_differences`)."""
    return {"software_version": __version__, **provenance_attributes(), "machine": machine()}


def continuation_differences(saved: dict) -> list[str]:
    """Why a state saved with `continuation_record` `saved` may not continue bit for bit
    here: the software (`differences`) or the machine differs; one phrase each."""
    out = differences(saved)
    then = saved.get("machine")
    if not isinstance(then, dict):
        out.append("the machine it was saved on is not recorded")
        return out
    now = machine()
    for key, label in (("cpu", "CPU"), ("cpu_features", "CPU features"),
                       ("platform", "platform")):
        if str(then.get(key)) != str(now[key]):
            out.append(f"{label} {then.get(key)} then, {now[key]} now")
    return out


def differences(attrs: dict) -> list[str]:
    """Ways this installation differs from the one that wrote a dataset (its attributes),
    among those that can change the numbers; one phrase each."""
    here = {"software_version": __version__, **provenance_attributes()}
    out = []
    for key in _RESULT_RELEVANT:
        then = attrs.get(key)
        if then is None:
            out.append(f"{key} not recorded (now {here[key]})")
        elif str(then) != str(here[key]) and UNKNOWN not in (str(then), str(here[key])):
            out.append(f"{key} {then} then, {here[key]} now")
    return out
