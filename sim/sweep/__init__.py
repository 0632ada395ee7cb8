"""Sweeps: a base scene, a parameter grid and a number of seeds, one dask task per run.

`sim.sweep.spec` expands a spec (TOML) into its runs and the settled piles they share;
`sim.sweep.state` reads what is on disk (finished runs, their reuse keys, the status
file); `sim.sweep.task` is the task of one run on a worker; `sim.sweep.runner` is the
client (plan, dask, display). ``sim-sweep`` is `sim.sweep_cli`.
"""

from sim.sweep.runner import (RunOutcome, SweepReport, dask_client, default_workers, plan,
                              run_sweeps)
from sim.sweep.spec import (MODES, PILE, RUN, RunSpec, Sweep, SweepError, load_spec_data,
                            load_sweep)
from sim.sweep.state import STATUS_FILE, completed_index, file_state, file_states, reuse_key
from sim.sweep.task import execute_run

__all__ = ["MODES", "PILE", "RUN", "STATUS_FILE", "RunOutcome", "RunSpec", "Sweep",
           "SweepError", "SweepReport", "completed_index", "dask_client", "default_workers",
           "execute_run", "file_state", "file_states", "load_spec_data", "load_sweep", "plan",
           "reuse_key", "run_sweeps"]
