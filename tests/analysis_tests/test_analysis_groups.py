"""Ensembles that never mix silently: runs of different scenes form separate groups labelled
by what differs, means over runs keep a fixed membership (n(t) is reported), and the same
trajectory held twice counts once."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import xarray as xr
from analysis_plants import beta_run, run_cli

from analysis import AnalysisError, fits, profiles, segregation, synthetic
from analysis import ensemble as ens



@pytest.fixture(scope="module")
def mixed_runs(tmp_path_factory):
    """At beta = 20: two rotating runs, one without rotation, one polydisperse."""
    d = tmp_path_factory.mktemp("mixed")
    rot = [beta_run(20.0, s, noise=0.02) for s in range(2)]
    norot = dataclasses.replace(beta_run(20.0, 0, noise=0.02), rotation=False,
                                speed=3.0)
    poly = dataclasses.replace(beta_run(20.0, 0, noise=0.02), d_small_min=0.75)
    paths = synthetic.write_runs(d, rot, stem="rot")
    paths += [norot.write(d / "norot.nc"), poly.write(d / "poly.nc")]
    return paths


def test_rotation_and_no_rotation_at_one_beta_are_two_groups(capsys, tmp_path, mixed_runs):
    rc, out, err = run_cli(capsys, "flow", *mixed_runs[:3], "--by", "beta_deg", "--out",
                        tmp_path / "f.png")
    assert rc == 0, err
    # (a synthetic scene without rotation also has no transverse damping: gamma_s = 0)
    assert "[β = 20°, rotation off, γ_s = 0, speed = 3 (n = 1 run)]" in out
    assert "[β = 20°, rotation on, γ_s = 100, speed = 2 (n = 2 runs)]" in out
    res = xr.load_dataset(tmp_path / "f.nc")
    assert res.sizes["group"] == 2 and list(res["n_runs"].values) == [1, 2]
    final = res["avg"].isel(time=-1).to_numpy()
    np.testing.assert_allclose(final, [3.0, 2.0], atol=0.1)  # planted speeds, not mixed


def test_three_scenes_at_one_beta_are_labelled_by_what_differs(opened, mixed_runs):
    res = segregation.flow_speed(opened.runs(mixed_runs), by="beta").compute()
    labels = list(res["group"].values)
    assert len(labels) == 3 and all(lab.startswith("β = 20°") for lab in labels)
    assert any("rotation off" in lab for lab in labels)
    assert any("polydisperse" in lab for lab in labels)
    assert sorted(res["n_runs"].values.tolist()) == [1, 1, 2]
    assert res.attrs["grouped_by"] == "beta_deg"
    assert (res.sel(group=[lab for lab in labels if "polydisperse" in lab][0])["n"] == 1).all()


def test_labels_of_scenes_that_differ_in_many_parameters_stay_short(opened, tmp_path):
    base = beta_run(20.0, 0, noise=0.02)
    other = dataclasses.replace(base, rotation=False, speed=3.0, d_small_min=0.75,
                                d_large=3.0, surface=25.0)
    paths = [base.write(tmp_path / "a.nc"), other.write(tmp_path / "b.nc")]
    res = segregation.flow_speed(opened.runs(paths)).compute()
    labels = list(res["group"].values)
    assert len(set(labels)) == 2
    for label, key in zip(labels, res["scene_key"].values):
        assert label.count(",") == ens.LABEL_ENTRIES - 1
        assert label.endswith(f"more parameters (scene {key})")
    along_group = [c for c in res.coords if res[c].dims == ("group",)]
    assert len(along_group) > ens.LABEL_ENTRIES + 2  # every difference, as a coordinate


def test_without_by_each_scene_is_averaged_alone(capsys, tmp_path, opened, mixed_runs):
    res = segregation.flow_speed(opened.runs(mixed_runs[:3])).compute()
    assert res.attrs["grouped_by"] == "scene_key" and res.sizes["group"] == 2
    assert sorted(res["group"].values) == ["rotation off, γ_s = 0, speed = 3",
                                           "rotation on, γ_s = 100, speed = 2"]
    one = segregation.flow_speed(opened.runs(mixed_runs[:2])).compute()
    assert "group" not in one.dims and int(one["n_runs"]) == 2
    rc, out, err = run_cli(capsys, "flow", *mixed_runs[:3], "--out", tmp_path / "f.png")
    assert rc == 0, err
    assert "belong to 2 scenes, averaged separately: rotation off, γ_s = 0" in out


def test_by_accepts_any_scene_parameter(opened, mixed_runs):
    ds = opened.runs(mixed_runs)
    for name, coord in [("beta", "beta_deg"), ("protocol.beta_deg", "beta_deg"),
                        ("contact.rotation", "rotation"), ("rotation", "rotation"),
                        ("D", "d_large"), ("mu", "mu"), ("steps", "protocol.steps"),
                        ("d_small_min", "d_small_min"), ("shear_rate", "synthetic.shear_rate"),
                        ("chute.length", "chute.length")]:
        assert ens.resolve_param(ds, name) == coord
    res = profiles.velocity_profile(ds, by="contact.rotation").compute()
    assert list(res["rotation"].values) == [0, 0, 1] or res.sizes["group"] == 3
    with pytest.raises(AnalysisError, match="cannot group by 'colour'.*aliases"):
        ens.resolve_param(ds, "colour")
    two = xr.Dataset(coords={"run": ["a", "b"], "a.x": ("run", [1, 2]), "b.x": ("run", [1, 1])})
    with pytest.raises(AnalysisError, match="names 2 scene parameters"):
        ens.resolve_param(two, "x")


def test_sqrt_law_is_pooled_within_a_scene_only(opened, mixed_runs):
    sq = fits.sqrt_law(opened.runs(mixed_runs), by="beta_deg", n_boot=50).compute()
    assert sq.sizes["group"] == 3
    assert sorted(sq["n_runs"].values.tolist()) == [1, 1, 2]
    assert set(sq["group_of_run"].values) == set(sq["group"].values)


# --- runs of different length ----------------------------------------------------------------


@pytest.fixture(scope="module")
def uneven_runs(tmp_path_factory):
    """One scene, two runs: t = 400 and t = 200 (the same record spacing)."""
    d = tmp_path_factory.mktemp("uneven")
    long = beta_run(20.0, 0, noise=0.02)
    short = dataclasses.replace(long, seed=1, t_end=200.0, n_time=51)
    return [long.write(d / "long.nc"), short.write(d / "short.nc")]


def test_a_mean_stops_where_the_shortest_run_ends(opened, uneven_runs):
    ds = opened.runs(uneven_runs)
    assert len(set(ds["scene_key"].values)) == 1
    res = segregation.flow_speed(ds).compute()
    t = res["time"].to_numpy()
    assert np.isfinite(res["avg"].sel(time=slice(0, 200))).all()
    assert np.isnan(res["avg"].where(res["time"] > 200, drop=True)).all()
    assert (res["n"].sel(time=slice(0, 200)) == 2).all()
    every = segregation.flow_speed(ds, common=False).compute()
    assert (every["n"].sel(time=slice(204, None)) == 1).all()
    assert np.isfinite(every["avg"]).all() and t[-1] == 400.0
    assert "common" in res.attrs["membership"]


def test_flow_table_says_where_a_curve_stops(capsys, tmp_path, uneven_runs):
    rc, out, err = run_cli(capsys, "flow", *uneven_runs, "--out", tmp_path / "f.png")
    assert rc == 0, err
    assert "ends at t = 200, where the shortest of its 2 runs ends" in out
    res = xr.load_dataset(tmp_path / "f.nc")
    assert int(res["n"].sel(time=300.0)) == 1 and np.isnan(float(res["avg"].sel(time=300.0)))
    rc, out, err = run_cli(capsys, "flow", *uneven_runs, "--all-times", "--out",
                        tmp_path / "g.png")
    assert rc == 0, err
    assert np.isfinite(float(xr.load_dataset(tmp_path / "g.nc")["avg"].sel(time=300.0)))


def test_profiles_of_runs_of_different_length_share_one_window(opened, uneven_runs):
    res = profiles.velocity_profile(opened.runs(uneven_runs), t_min=100.0).compute()
    assert float(res["t_first"]) == 100.0 and float(res["t_last"]) == 200.0
    assert int(res["n"].max()) == 2


# --- the same trajectory twice -------------------------------------------------------------


def test_a_rerun_and_a_copy_count_once(capsys, tmp_path, uneven_runs):
    original = uneven_runs[0]
    copy = tmp_path / "copy.nc"
    shutil.copy(original, copy)
    rerun = dataclasses.replace(beta_run(20.0, 0, noise=0.02), run_id="rerun",
                                extra_attrs={"parent_run_id": "x"}).write(tmp_path / "rerun.nc")
    bad = tmp_path / "bad.nc"
    bad.write_text("not netcdf")
    for extra in ([], [bad, "--skip-bad"]):
        rc, out, err = run_cli(capsys, "flow", original, copy, rerun, *extra, "--out",
                            tmp_path / "f.png")
        assert rc == 0, err
        assert "counted 2 run file(s) once" in err and str(copy) in err and "rerun.nc" in err
        res = xr.load_dataset(tmp_path / "f.nc")
        assert int(res["n"].max()) == 1 and "group" not in res.dims
        if extra:
            assert "skipped 1 bad run file" in err and "bad.nc" in err
