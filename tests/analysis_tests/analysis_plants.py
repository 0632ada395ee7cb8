"""Planted answers and helpers shared by the analysis fixtures and tests (unique module name:
conftest modules of other test folders cannot shadow it)."""

from __future__ import annotations

from analysis import synthetic as syn

# Two inclinations that differ in every planted answer.
BETA_PLANTS = {
    20.0: {"alpha": 0.45, "shear_rate": 0.08, "speed": 2.0},
    26.0: {"alpha": 0.90, "shear_rate": 0.15, "speed": 4.0},
}
N_SEEDS = 4
SMALL = {"n_small": 40, "n_large": 4, "n_layer": 36, "n_time": 101, "t_end": 400.0}


def beta_run(beta: float, seed: int, **kw) -> syn.SyntheticRun:
    return syn.SyntheticRun(beta_deg=beta, seed=seed, **{**SMALL, **BETA_PLANTS[beta], **kw})


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    """Run ``chute-analyze`` in-process: (exit status, stdout, stderr)."""
    from analysis.cli import main

    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err
