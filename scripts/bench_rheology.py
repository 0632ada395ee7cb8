"""Momentum balance and mu(I) of the base scene over a sweep of slopes, with stresses on.

    python scripts/bench_rheology.py [--betas 20 22 24 26 28] [--steps 150000] [--out runs/rheology]

Runs (or reuses, when the file is there and complete) one ``sim-run`` per slope with
``output.stress = true``, two at a time, then prints per run the largest residuals of
the momentum balance over the bulk layers (tau = w sin(beta), p = w cos(beta), w the weight
above the layer), as a fraction of the local value and of the pressure at the base, the
mean mu_eff against tan(beta), the base traction against the weight, and the mu(I) fit of
every bulk layer of every run (`analysis.rheology`); then draws `chute-analyze rheology`'s
figure beside the runs.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from analysis import energy, rheology
from datasets import open_runs
from datasets.errors import RunFileError


def _complete(path: Path) -> bool:
    try:
        ds = open_runs([path])
    except (RunFileError, ValueError, OSError):
        return False
    try:
        return str(ds["run_status"].values[0]) == "completed"
    finally:
        ds.close()


def run_slope(beta: float, steps: int, out: Path) -> tuple[float, float]:
    """(beta, wall seconds; 0 when reused)."""
    path = out / f"b{beta:g}.nc"
    if path.exists() and _complete(path):
        return beta, 0.0
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "sim.cli", "--out", str(path), "--set",
                    f"beta={beta:g}", "--set", "output.stress=true", "--steps", str(steps),
                    "--quiet", "--force", "--mkdir"], check=True)
    return beta, time.perf_counter() - t


def coulomb_share(budget) -> float:
    """Share of one run's dissipation that is Coulomb-limited sliding."""
    return float(budget["dissipated_coulomb"].sum() / budget["dissipated"].sum())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--betas", type=float, nargs="+", default=[20, 22, 24, 26, 28])
    p.add_argument("--steps", type=int, default=150_000, help="measured steps a run (t = 150)")
    p.add_argument("--out", type=Path, default=Path("runs/rheology"))
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(args.jobs) as pool:
        walls = dict(pool.map(lambda b: run_slope(b, args.steps, args.out), args.betas))
    paths = [args.out / f"b{b:g}.nc" for b in args.betas]
    ds = open_runs(paths)
    try:
        prof = rheology.stress_profiles(ds)
        budget = energy.energy_balance(ds).compute()
    finally:
        ds.close()
    bal = rheology.momentum_balance(prof)
    fit = rheology.mu_of_i(prof)
    print(f"{'beta':>5s} {'wall s':>7s} {'n_bulk':>6s} {'mu_eff':>7s} {'tan b':>7s} "
          f"{'max|res| shear':>14s} {'max|res| p':>10s} {'max|dp|/p_base':>14s} "
          f"{'base x/weight':>13s} {'base y/weight':>13s} {'mean v':>7s} {'max|energy res|':>15s} "
          f"{'coulomb share':>13s}")
    for r in range(prof.sizes["run"]):
        sub, b = prof.isel(run=r), bal.isel(run=r)
        beta = float(sub["beta_deg"])
        bulk = sub["bulk"].to_numpy()
        p_base = float(sub["w"][0]) * math.cos(math.radians(beta))
        dp = np.abs(sub["p"].to_numpy() - sub["w"].to_numpy() * math.cos(math.radians(beta)))
        print(f"{beta:5g} {walls.get(beta, 0.0):7.1f} {int(b['n_bulk']):6d} "
              f"{float(b['mu_eff_bulk']):7.4f} {float(b['tan_beta']):7.4f} "
              f"{float(b['max_balance_shear']):14.4f} {float(b['max_balance_pressure']):10.4f} "
              f"{dp[bulk].max() / p_base:14.4f} "
              f"{1 + float(b['base_balance_x']):13.4f} {1 + float(b['base_balance_y']):13.4f} "
              f"{float(sub['vx'].where(sub['count'] > 0.5).mean()):7.2f} "
              f"{float(abs(budget['relative_residual'].isel(run=r)).max()):15.4f} "
              f"{coulomb_share(budget.isel(run=r)):13.3f}")
    print(f"\nmu(I): {fit['verdict'].item()}")
    if str(fit["verdict"].item()) == rheology.FITTED:
        print(f"  mu_s = {float(fit['mu_s']):.4f} ± {float(fit['mu_s_se']):.2g}, "
              f"mu_2 = {float(fit['mu_2']):.4f} ± {float(fit['mu_2_se']):.2g}, "
              f"I_0 = {float(fit['i_0']):.4f} ± {float(fit['i_0_se']):.2g} over "
              f"{int(fit['n_points'])} layers, I = {float(fit['i_min']):.3g} .. "
              f"{float(fit['i_max']):.3g}, rms {float(fit['rms']):.3g}")
    subprocess.run([sys.executable, "-m", "analysis.cli", "rheology", *map(str, paths),
                    "--out", str(args.out / "rheology.png")], check=True,
                   stdout=subprocess.DEVNULL)
    print(f"figure: {args.out / 'rheology.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
