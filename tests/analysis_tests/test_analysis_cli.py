"""chute-analyze: each subcommand writes a figure and the plotted numbers (checked here);
user errors are one line with exit status 2."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import xarray as xr
from analysis_plants import BETA_PLANTS, N_SEEDS, run_cli




@pytest.fixture(scope="module")
def glob_all(beta_runs):
    return str(beta_runs[0].parent / "*.nc")


def test_profiles_netcdf(capsys, tmp_path, glob_all):
    rc, out, err = run_cli(capsys, "profiles", glob_all, "--by", "beta_deg", "--t-min", "50",
                        "--out", tmp_path / "prof.png")
    assert rc == 0, err
    assert (tmp_path / "prof.png").stat().st_size > 0
    res = xr.load_dataset(tmp_path / "prof.nc")
    for beta, plant in BETA_PLANTS.items():
        sub = res.sel(beta_deg=beta)
        z, v = sub["layer"].to_numpy(), sub["vx_avg"].to_numpy()
        ok = np.isfinite(v)
        assert np.polyfit(z[ok], v[ok], 1)[0] == pytest.approx(plant["shear_rate"], abs=1e-3)
        np.testing.assert_allclose(sub["omega_avg"].to_numpy()[ok], -0.05, atol=0.01)
    assert "layer-averaged flow speed [d/√(m d²/ε)]" in out
    assert "[β = 20°, " in out and f"(n = {N_SEEDS} runs), t ∈ [52, 400]]" in out
    # occupied layers only: the table stops below the surface (30)
    assert " 29.5 " in out and " 30.5 " not in out


def test_profiles_csv_and_pdf(capsys, tmp_path, beta_runs):
    rc, _, err = run_cli(capsys, "profiles", beta_runs[0], "--quantity", "vx", "--out",
                      tmp_path / "p", "--format", "pdf", "--data-format", "csv")
    assert rc == 0, err
    assert (tmp_path / "p.pdf").exists()
    df = pd.read_csv(tmp_path / "p.csv")
    assert {"layer", "vx_avg", "vx_sem"} <= set(df.columns)
    row = df[df["layer"] == 10.5].iloc[0]
    assert row["vx_avg"] == pytest.approx(BETA_PLANTS[20.0]["shear_rate"] * 10.5, abs=0.01)
    # Without --t-min the spin-up is left out: the flow speed (tau = 10) reaches 90 % of its
    # final value at t = 23, the first record after it is at t = 24.
    scalars = pd.read_csv(tmp_path / "p_scalars.csv")
    assert float(scalars["vx_t_first"].iloc[0]) == 24.0


def test_segregation_vs_time_and_distance(capsys, tmp_path, glob_all):
    rc, _, err = run_cli(capsys, "segregation", glob_all, "--by", "beta_deg", "--stat", "both",
                      "--out", tmp_path / "seg.png")
    assert rc == 0, err
    res = xr.load_dataset(tmp_path / "seg.nc")
    np.testing.assert_allclose(res["mean_avg"].isel(time=0), 8.0, atol=0.05)
    assert (res["mean_n"] == N_SEEDS).all()
    assert (res["min_avg"] <= res["mean_avg"] + 0.1).all()
    rc, _, err = run_cli(capsys, "segregation", glob_all, "--vs", "distance", "--relative",
                      "--by", "beta", "--data-format", "csv", "--out", tmp_path / "segx.png")
    assert rc == 0, err
    df = pd.read_csv(tmp_path / "segx.csv")
    for _, one in df.groupby("group"):
        assert one["mean_avg"].iloc[0] == pytest.approx(0.0, abs=0.05)
        assert one["mean_distance"].is_monotonic_increasing


def test_flow_vs_time_and_height(capsys, tmp_path, glob_all):
    rc, _, err = run_cli(capsys, "flow", glob_all, "--by", "beta_deg", "--out", tmp_path / "f.png")
    assert rc == 0, err
    res = xr.load_dataset(tmp_path / "f.nc")
    final = res["avg"].isel(time=-1)
    for beta, plant in BETA_PLANTS.items():
        assert float(final.sel(beta_deg=beta)) == pytest.approx(plant["speed"], abs=0.05)
    rc, out, err = run_cli(capsys, "flow", glob_all, "--vs", "height", "--by", "beta",
                        "--out", tmp_path / "fh.png")
    assert rc == 0, err
    res = xr.load_dataset(tmp_path / "fh.nc")
    # Binned in height, spin-up left out (the speed is past 90 % of its final value), so
    # every bin holds speeds between 0.9 and 1 of the planted final one, which the flow
    # approaches as the grains climb: the curve rises to it.
    assert res["height"].to_index().is_monotonic_increasing
    for beta, plant in BETA_PLANTS.items():
        sub = res.sel(beta_deg=beta)
        v = sub["avg"].to_numpy()
        assert np.isfinite(v).sum() >= 5
        v = v[np.isfinite(v)]
        assert (v >= 0.9 * plant["speed"] - 0.05).all() and v[0] < v[-1]
        np.testing.assert_allclose(v[-3:], plant["speed"], atol=0.05)
        assert int(sub["n"].max()) == N_SEEDS
    assert "binned" in out and "spin-up left out" in out


def test_fit(capsys, tmp_path, glob_all):
    rc, out, err = run_cli(capsys, "fit", glob_all, "--by", "beta_deg", "--n-boot", "100",
                        "--out", tmp_path / "fit.png")
    assert rc == 0, err
    res = xr.load_dataset(tmp_path / "fit.nc")
    for beta, plant in BETA_PLANTS.items():
        sub = res.sel(beta_deg=beta)
        assert float(sub["alpha_pooled"]) == pytest.approx(plant["alpha"], rel=0.01)
        assert float(sub["power_b_pooled"]) == pytest.approx(0.5, abs=0.02)
        assert str(sub["group_verdict"].values) == "consistent with the sqrt law"
    # beta 26 reaches the top and stays there; beta 20 is still climbing at t = 400.
    assert int(res.sel(beta_deg=26.0)["n_completed"]) == N_SEEDS
    assert int(res.sel(beta_deg=20.0)["n_completed"]) == 0
    assert res.attrs["completion_fraction"] == 0.9 and "fit_range" in res.attrs
    assert f"completed {N_SEEDS}/{2 * N_SEEDS} runs" in out
    assert "x window" in out and "t window" in out and "verdict" in out
    rc, _, err = run_cli(capsys, "fit", glob_all, "--by", "beta", "--data-format", "csv",
                      "--n-boot", "20", "--out", tmp_path / "fit2.png")
    assert rc == 0, err
    runs = pd.read_csv(tmp_path / "fit2.csv")  # the per-run table (most variables)
    assert len(runs) == 2 * N_SEEDS and "alpha" in runs.columns


def test_snapshot(capsys, tmp_path, exact_run):
    path, run = exact_run
    rc, out, err = run_cli(capsys, "snapshot", path, "--times", "0", "200", "--out",
                        tmp_path / "snap.png", "--animate", tmp_path / "movie.gif", "--frames", "3")
    assert rc == 0, err
    res = xr.load_dataset(tmp_path / "snap.nc")
    np.testing.assert_allclose(res["time"], [0.0, 200.0])
    np.testing.assert_allclose(res["mean_height_large"], run.mean_height(np.array([0, 200.0])))
    assert (res["x"] < run.chute_length).all() and (res["x"] >= 0).all()
    assert int(res["n_large"][0]) == run.n_large
    assert (tmp_path / "movie.gif").exists()


def test_summary_by_group(capsys, tmp_path, climb_runs):
    paths, rates = climb_runs
    rc, out, err = run_cli(capsys, "summary", *paths, "--by", "d_large", "--out",
                        tmp_path / "sum.png")
    assert rc == 0, err
    res = xr.load_dataset(tmp_path / "sum.nc")
    np.testing.assert_allclose(res["rate_mean"], list(rates.values()), rtol=0.03)
    assert res.sizes["run"] == len(paths)
    d4 = res.sel(d_large=4.0)
    expected = (0.9 * 30.0 - 3.0) / rates[4.0]
    assert float(d4["t_seg_avg"]) == pytest.approx(expected, abs=10.0)
    assert "rise_rate" in out
    assert "D = 4" in out


def test_summary_of_one_run_has_no_empty_panel(capsys, tmp_path, exact_run, monkeypatch):
    import matplotlib.figure

    saved = []
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig",
                        lambda self, *a, **k: saved.append(self))
    rc, out, err = run_cli(capsys, "summary", exact_run[0], "--out", tmp_path / "s.png")
    assert rc == 0, err
    (fig,) = saved
    for ax in fig.axes:
        lines = [ln for ln in ax.lines if np.isfinite(np.asarray(ln.get_ydata(), float)).any()]
        assert lines, f"empty panel: {ax.get_ylabel()}"
        assert "[" in ax.get_ylabel() and "√(m d²/ε)" in ax.get_xlabel()


def test_error_no_files(capsys, tmp_path):
    rc, out, err = run_cli(capsys, "profiles", str(tmp_path / "none*.nc"))
    assert rc == 2 and "no run files match" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_error_bad_file_and_skip_bad(capsys, tmp_path, beta_runs):
    bad = tmp_path / "bad.nc"
    bad.write_text("not netcdf")
    rc, _, err = run_cli(capsys, "flow", beta_runs[0], bad, "--out", tmp_path / "x.png")
    assert rc == 2 and "bad.nc" in err and "--skip-bad" in err
    assert len(err.strip().splitlines()) == 1
    rc, _, err = run_cli(capsys, "flow", beta_runs[0], bad, "--skip-bad", "--out",
                      tmp_path / "x.png")
    assert rc == 0 and "skipped 1 bad run file" in err
    assert xr.load_dataset(tmp_path / "x.nc")["n"].max() == 1


def test_a_copied_run_counts_once(capsys, tmp_path, beta_runs):
    dup = tmp_path / "copy.nc"
    shutil.copy(beta_runs[0], dup)
    rc, _, err = run_cli(capsys, "flow", beta_runs[0], dup, "--out", tmp_path / "f.png")
    assert rc == 0 and f"{dup} repeats {beta_runs[0]}" in err
    assert xr.load_dataset(tmp_path / "f.nc")["n"].max() == 1


def test_error_analysis_problems(capsys, tmp_path, norot_run, beta_runs):
    rc, _, err = run_cli(capsys, "profiles", norot_run, "--quantity", "omega", "--out",
                      tmp_path / "o.png")
    assert rc == 2 and "omega_layer" in err
    rc, _, err = run_cli(capsys, "flow", beta_runs[0], "--by", "colour")
    assert rc == 2 and "cannot group by 'colour'" in err and "section.key" in err
    rc, _, err = run_cli(capsys, "segregation", beta_runs[0], "--t-min", "1e9")
    assert rc == 2 and "no records" in err


def test_console_script_help():
    exe = shutil.which("chute-analyze") or shutil.which(
        "chute-analyze", path=str(__import__("pathlib").Path(sys.executable).parent))
    if exe is None:
        pytest.skip("console script not installed")
    out = subprocess.run([exe, "--help"], capture_output=True, text=True, check=True).stdout
    for cmd in ("profiles", "segregation", "flow", "fit", "snapshot", "summary"):
        assert cmd in out


def test_settled_piles_are_left_out(capsys, tmp_path, beta_runs):
    from analysis import synthetic

    pile = synthetic.SyntheticRun(n_time=1, t_end=0.0, seed=99, run_id="pile")
    pile_path = pile.write(tmp_path / "pile_s99.nc")
    rc, out, _ = run_cli(capsys, "flow", beta_runs[0], pile_path, "--out", tmp_path / "f.png")
    assert rc == 0 and "left out 1 run(s) without measured steps" in out
    assert "1 run(s)" in out
    rc, _, err = run_cli(capsys, "flow", pile_path, "--out", tmp_path / "g.png")
    assert rc == 2 and "no measured steps" in err
