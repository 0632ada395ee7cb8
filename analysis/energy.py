"""The energy budget of runs with ``output.stress = true``: between two records, the work of
gravity equals the change of the kinetic, rotational and elastic energy plus what the
contacts dissipated (normal damping, transverse force below its Coulomb limit, Coulomb
sliding). The base is fixed and does no work; the top wall reflects elastically.

The dissipation is sampled every ``output.stress_stride`` steps (each sample standing for
that many steps), the energies are exact at the records: the residual measures the
sampling and the integrator's own energy error together.
"""

from __future__ import annotations

import xarray as xr

from analysis import ensemble as ens
from datasets import schema

TIME, RUN = schema.TIME, schema.RUN

DISSIPATION = schema.DISSIPATION_VARIABLES
NEEDED = ("gravity_potential_energy", "elastic_energy", "kinetic_energy", *DISSIPATION,
          "stress_steps")


def energy_balance(ds: xr.Dataset) -> xr.Dataset:
    """Per run and interval (the records after the tilt that hold stress samples, each
    interval ending at its record): the terms of the budget and its residual.

    Returns
    -------
    xarray.Dataset, dims (run, time), lazy
        ``work_gravity`` (decrease of the potential energy), ``kinetic_change``
        (translational plus rotational), ``elastic_change``, ``dissipated`` (and its three
        parts), ``residual`` = work_gravity - kinetic_change - elastic_change -
        dissipated, ``relative_residual`` = residual / dissipated; NaN where an interval
        has no samples.
    """
    runs = ens.as_runs(ds)
    ens.require(runs, *NEEDED, why="the energy budget is written by runs with "
                                   "output.stress = true")
    kinetic = runs["kinetic_energy"]
    if "rotational_energy" in runs:
        kinetic = kinetic + runs["rotational_energy"].fillna(0.0)

    def change(da):
        return da - da.shift({TIME: 1})

    sampled = (runs["stress_steps"] > 0) & (runs[TIME] > 0)
    parts = {name: runs[name] for name in DISSIPATION}
    dissipated = sum(parts.values())
    work = -change(runs["gravity_potential_energy"])
    out = xr.Dataset({
        "work_gravity": work,
        "kinetic_change": change(kinetic),
        "elastic_change": change(runs["elastic_energy"]),
        "dissipated": dissipated,
        **parts,
    }).where(sampled)
    out["residual"] = (out["work_gravity"] - out["kinetic_change"] - out["elastic_change"]
                       - out["dissipated"])
    out["relative_residual"] = out["residual"] / out["dissipated"]
    for name in out.data_vars:
        out[name].attrs = {"units": "1", "long_name": name.replace("_", " ")}
    out.attrs = {"balance": "work_gravity = kinetic_change + elastic_change + dissipated + "
                            "residual, per interval between records"}
    return out
