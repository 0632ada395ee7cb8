"""A run through sim.simulation: determinism, the dataset it writes, failure handling."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import netCDF4
import numpy as np
import pytest
import xarray as xr
from sim_scenes import small_scene_data

from datasets import open_run, problems
from sim.config import scene_from_dict
from sim.engine import UnstableRunError
from sim.simulation import Simulation


def _run(tmp_path: Path, name: str, **sections) -> Path:
    scene = scene_from_dict(small_scene_data(**sections))
    return Simulation(scene, tmp_path / name).run()


def _data_vars(path: Path) -> dict[str, np.ndarray]:
    with netCDF4.Dataset(path) as ds:
        return {k: np.array(v[:]) for k, v in ds.variables.items()}


def test_same_scene_and_seed_give_bit_identical_data(tmp_path):
    a = _data_vars(_run(tmp_path, "a.nc"))
    b = _data_vars(_run(tmp_path, "b.nc"))
    assert a.keys() == b.keys()
    for name in a:
        if a[name].dtype.kind in "fc":
            assert np.array_equal(a[name], b[name], equal_nan=True), name
        else:
            assert np.array_equal(a[name], b[name]), name


def test_another_seed_gives_another_run(tmp_path):
    a = _data_vars(_run(tmp_path, "a.nc"))
    b = _data_vars(_run(tmp_path, "b.nc", seed=4))
    assert not np.array_equal(a["x"], b["x"])


def test_dataset_contents_follow_the_protocol(tmp_path):
    path = _run(tmp_path, "run.nc")
    assert problems(path) == []
    ds = open_run(path).load()
    assert ds.attrs["run_status"] == "completed"
    assert ds.sizes["grain"] == 204 and ds.sizes["time"] == 11
    assert float(ds.time[0]) == 0.0 and float(ds.time[-1]) == pytest.approx(1.0)
    assert int(ds.step[0]) == 1000  # the settle steps come first
    # downstream distance starts at 0 at the tilt and x is unwrapped
    assert float(ds.mean_downstream_distance[0]) == 0.0
    dist = (ds.x - ds.x.isel(time=0)).mean("grain")
    np.testing.assert_allclose(dist, ds.mean_downstream_distance, rtol=1e-12, atol=1e-12)
    # scalars agree with the per-grain series they summarize
    large = ds.species == 1
    np.testing.assert_allclose(ds.y.where(large).mean("grain"), ds.mean_height_large, rtol=1e-12)
    np.testing.assert_allclose(ds.vx.mean("grain"), ds.mean_vx, rtol=1e-12, atol=1e-14)
    ke = 0.5 * (ds.mass * (ds.vx ** 2 + ds.vy ** 2)).sum("grain")
    np.testing.assert_allclose(ke, ds.kinetic_energy, rtol=1e-12)
    # profiles: the first record has no interval, the others count every grain once a
    # sampled step (every output.profile_stride-th: 10 of the interval's 100 by default)
    assert int(ds.attrs["param_output_profile_stride"]) == 10
    assert int(ds.profile_steps[0]) == 0 and np.all(ds.profile_steps[1:] == 10)
    assert np.isnan(ds.vx_layer[0]).all()
    np.testing.assert_allclose(ds.count_layer[1:].sum("layer"), 204, rtol=1e-12)
    np.testing.assert_allclose(ds.count_large_layer[1:].sum("layer"), 4, rtol=1e-12)
    assert {"omega", "omega_layer", "rotational_energy"} <= set(ds.variables)
    kinds = [int(k) for k in ds.event_kind]
    assert kinds[:4] == [0, 1, 2, 3] and kinds[-1] == 6  # start, settle, settled, tilt ... end
    assert ds.attrs["param_protocol_beta_deg"] == 20.0 and ds.attrs["seed"] == 3


def test_layer_profile_equals_the_mean_over_the_steps_of_the_interval(tmp_path):
    """With the interval = 1 step, the profile is the snapshot layer mean at that step."""
    path = _run(tmp_path, "run.nc", protocol={"settle_steps": 500, "steps": 5},
                output={"interval": 1})
    ds = open_run(path).load()
    layer = np.floor(ds.y / ds.attrs["layer_width"]).astype(int)
    for t in range(1, ds.sizes["time"]):
        lay = layer.isel(time=t).values
        vx = ds.vx.isel(time=t).values
        for k in np.unique(lay):
            np.testing.assert_allclose(ds.vx_layer.isel(time=t, layer=k), vx[lay == k].mean(),
                                       rtol=1e-12)
            np.testing.assert_allclose(ds.count_layer.isel(time=t, layer=k), (lay == k).sum())


def test_no_rotation_scene_has_no_angular_variables(tmp_path):
    path = _run(tmp_path, "norot.nc", contact={"rotation": False})
    assert problems(path) == []
    with xr.open_dataset(path) as ds:
        assert not {"omega", "omega_layer", "rotational_energy"} & set(ds.variables)
        assert ds.attrs["rotation"] == 0


def test_grain_fields_are_opt_in(tmp_path):
    path = _run(tmp_path, "few.nc", output={"interval": 100, "grain_fields": ["y"]})
    assert problems(path) == []
    with xr.open_dataset(path) as ds:
        assert "y" in ds and not {"x", "vx", "vy", "omega"} & set(ds.variables)


def test_unstable_run_stops_with_a_clear_message_and_keeps_its_records(tmp_path):
    # far too strong gravity for the contact stiffness: grains pass the limit per step (the
    # time-step check refuses the scene; validate=False lets the engine meet it)
    scene = scene_from_dict(small_scene_data(protocol={"g": 5000.0, "settle_steps": 0,
                                                       "steps": 3000}), validate=False)
    sim = Simulation(scene, tmp_path / "bad.nc")
    with pytest.raises(UnstableRunError) as err:
        sim.run()
    msg = str(err.value)
    assert "grain" in msg and "step" in msg and "protocol.dt" in msg
    ds = open_run(tmp_path / "bad.nc").load()
    assert ds.attrs["run_status"].startswith("failed: unstable run")
    assert ds.sizes["time"] >= 1
    assert np.isfinite(ds.y).all()


def test_existing_output_is_not_overwritten(tmp_path):
    path = _run(tmp_path, "run.nc")
    scene = scene_from_dict(small_scene_data())
    with pytest.raises(FileExistsError):
        Simulation(scene, path).run()


@pytest.mark.skipif(shutil.which("compliance-checker") is None
                    and not (Path(sys.executable).parent / "compliance-checker").exists(),
                    reason="compliance-checker not installed")
def test_written_file_passes_the_cf_checker(tmp_path):
    path = _run(tmp_path, "run.nc")
    exe = shutil.which("compliance-checker") or str(Path(sys.executable).parent / "compliance-checker")
    res = subprocess.run([exe, "--test=cf:1.11", "--skip-checks",
                          "check_spatiotemporal_dims_have_coordinate_vars", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-3000:]
