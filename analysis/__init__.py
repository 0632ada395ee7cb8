"""Lazy multi-run analysis of chute-flow run datasets.

Open runs with `open_runs` (re-exported from `datasets.reader`), then call plain functions
of the resulting `xarray.Dataset`; results are lazy (dask-backed) datasets with units and
their own parameters in ``attrs``; plots take ``ax=None`` and return the Axes.

Modules: `windows` (the time windows and decision rules, defined once), `profiles`
(Figs. 12, 13), `segregation` (Figs. 1-4, 7-10, segregation time, whether the large grains
rose), `fits` (sqrt law, power law, verdicts, climb rate: Figs. 4, 11), `ensemble` (means,
errors, groups of runs that may be averaged),
`plots`, `render` (snapshots and animations: Figs. 5, 6), `synthetic` (runs with planted
answers), `cli` (``chute-analyze``).
"""

import datasets as _datasets

if not getattr(_datasets, "__chute_contract__", False):  # pragma: no cover - environment error
    raise ImportError(
        f"'datasets' resolves to {getattr(_datasets, '__file__', '?')}, which is not this "
        "project's run-dataset package (Hugging Face's 'datasets' has the same name). Install "
        "chute-segregation in its own virtual environment.")

from analysis import windows
from analysis.energy import energy_balance
from analysis.ensemble import as_runs, group_rows, groups, mean_and_sem, over_runs
from analysis.errors import AnalysisError
from analysis.fits import fit_data, linear_fit, power_law, rise_rate, sqrt_law, verdict
from analysis.plots import plot_curve, plot_fit, plot_profile, plot_scalar
from analysis.profiles import layer_profile, per_run_profile, spin_profile, velocity_profile
from analysis.render import animate, snapshot, snapshots
from analysis.rheology import momentum_balance, mu_of_i, stress_profiles
from analysis.segregation import (
    completion_time,
    flow_speed,
    height_vs_distance,
    height_vs_time,
    large_height,
    rise_test,
    segregation_time,
    speed_vs_height,
    time_series,
)
from datasets.reader import open_run, open_runs  # noqa: E402

__all__ = [
    "AnalysisError", "animate", "as_runs", "completion_time", "energy_balance", "fit_data",
    "flow_speed", "momentum_balance", "mu_of_i", "stress_profiles",
    "group_rows", "groups", "height_vs_distance", "height_vs_time", "large_height",
    "layer_profile", "linear_fit", "mean_and_sem", "open_run", "open_runs", "over_runs",
    "per_run_profile", "plot_curve", "plot_fit", "plot_profile", "plot_scalar", "power_law",
    "rise_rate", "rise_test", "segregation_time", "snapshot", "snapshots", "speed_vs_height",
    "spin_profile", "sqrt_law", "time_series", "velocity_profile", "verdict", "windows",
]
