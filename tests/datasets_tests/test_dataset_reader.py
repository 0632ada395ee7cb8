"""open_run / open_runs: laziness, refusals naming the file, stacking runs correctly."""

from __future__ import annotations

import json

import dask.array as da
import netCDF4
import numpy as np
import pytest
import xarray as xr
from runfile_factory import make_layout, run_attrs, write_run

from datasets import schema, validate
from datasets.errors import (DuplicateRunsWarning, RunFileError, SchemaError,
                             SkippedFilesWarning)
from datasets.reader import open_run, open_runs


@pytest.mark.filterwarnings("ignore:The specified chunks separate")
def test_open_run_is_lazy_with_one_chunk_per_variable(tmp_path):
    path, _ = write_run(tmp_path / "run.nc", n_records=40)  # 3 on-disk chunks
    with open_run(path) as ds:
        for name in ("x", "vx_layer", "mean_vx", "diameter"):
            assert isinstance(ds[name].data, da.Array), name
            assert ds[name].data.npartitions == 1, name
    with open_run(path, chunks={"time": 32}) as ds:
        assert ds.x.data.npartitions == 2


def test_open_run_accepts_part_files(tmp_path):
    w, expected = write_run(tmp_path / "run.nc", n_records=2, status=None)
    w.sync()
    w._ds.close()  # the writer vanished without close()
    with open_run(w.part_path) as ds:
        assert ds.attrs["run_status"] == "running"
        np.testing.assert_array_equal(ds.mean_vx.values, expected["mean_vx"])


def _written(name, content):
    def make(tmp_path, run_file):
        (tmp_path / name).write_bytes(content)
        return tmp_path / name
    return make


def _truncated(tmp_path, run_file):
    path = tmp_path / "truncated.nc"
    data = run_file.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


@pytest.mark.parametrize("make, needle", [
    (lambda tmp_path, run_file: tmp_path / "missing.nc", "no such file"),
    (_written("empty.nc", b""), "empty file"),
    (_written("junk.nc", bytes(range(256)) * 16), "not a netCDF file"),
    (_truncated, "truncated or corrupt"),
], ids=["missing", "empty", "garbage", "truncated"])
def test_bad_files_raise_naming_the_path(tmp_path, run_file, make, needle):
    path = make(tmp_path, run_file)
    with pytest.raises(RunFileError) as err:
        open_run(path)
    assert str(err.value).startswith(str(path)) and needle in str(err.value)
    assert err.value.path == str(path)


def test_foreign_and_newer_files_are_refused_even_unvalidated(tmp_path, run_file):
    foreign = tmp_path / "foreign.nc"
    xr.Dataset({"t": ("x", [1.0])}).to_netcdf(foreign)
    with pytest.raises(RunFileError, match="not a chute run file"):
        open_run(foreign, validate=False)
    with netCDF4.Dataset(run_file, "a") as nc:
        nc.schema_version = "2.1"
    with pytest.raises(RunFileError, match="newer than this reader"):
        open_run(run_file, validate=False)


def test_invalid_file_raises_schema_error(tmp_path, run_file):
    with netCDF4.Dataset(run_file, "a") as nc:
        nc["mean_vx"].units = "m/s"
        nc.delncattr("seed")
    # The readers check structure and values; the variables' netCDF metadata (units) is
    # the full validator's (it costs 9 ms a file to read).
    with pytest.raises(SchemaError) as err:
        open_run(run_file)
    assert err.value.problems == ["missing global attributes: seed"]
    assert len(validate.problems(run_file)) == 2
    with open_run(run_file, validate=False) as ds:
        assert "mean_vx" in ds


def test_open_runs_keeps_each_runs_parameters_and_data(tmp_path):
    a, ea = write_run(tmp_path / "a.nc", seed=1,
                      attrs=run_attrs("run-a", seed=1, param_protocol_beta_deg=20.0))
    b, eb = write_run(tmp_path / "b.nc", seed=2,
                      attrs=run_attrs("run-b", seed=2, param_protocol_beta_deg=25.0))
    with open_runs(tmp_path / "*.nc") as ds:
        assert ds.sizes["run"] == 2
        assert ds.run.values.tolist() == ["run-a", "run-b"]
        assert ds.run_id.values.tolist() == ["run-a", "run-b"]
        assert ds.path.values.tolist() == [str(a), str(b)]
        np.testing.assert_array_equal(ds.beta_deg.values, [20.0, 25.0])  # not the first twice
        np.testing.assert_array_equal(ds.seed.values, [1, 2])
        assert "param_protocol_beta_deg" not in ds.attrs and "seed" not in ds.attrs
        assert ds.attrs["Conventions"] == "CF-1.11"  # shared attributes survive
        assert ds.rotation.values.tolist() == [1, 1]
        assert isinstance(ds.x.data, da.Array)
        assert ds.x.dims == ("run", "time", "grain")
        assert ds.diameter.dims == ("run", "grain")
        np.testing.assert_array_equal(ds.x.sel(run="run-a").values, ea["x"])
        np.testing.assert_array_equal(ds.x.sel(run="run-b").values, eb["x"])
        np.testing.assert_array_equal(ds.diameter.values, [ea["diameter"], eb["diameter"]])
        np.testing.assert_array_equal(ds.step.values, [ea["step"], eb["step"]])


def test_open_runs_pads_runs_of_different_length_size_and_kind(tmp_path):
    attrs_b = run_attrs("run-b", seed=8, rotation=False)
    del attrs_b["param_grains_d_large"]
    write_run(tmp_path / "a.nc", n_records=3)
    write_run(tmp_path / "b.nc", make_layout(rotation=False, n_grain=4, n_layer=6,
                                             grain_fields=("x",)),
              n_records=5, attrs=attrs_b)
    with open_runs([tmp_path / "a.nc", tmp_path / "b.nc"]) as ds:
        assert dict(ds.sizes) == {"run": 2, "time": 5, "grain": 6, "layer": 6, "nv": 2,
                                  "base": 5, "event": 2}
        assert np.isnan(ds.x.values[0, 3:]).all() and np.isfinite(ds.x.values[0, :3]).all()
        assert np.isnan(ds.x.values[1, :, 4:]).all()
        assert np.isnan(ds.omega_layer.values[1]).all()  # non-rotating run
        assert np.isnan(ds.d_large.values[1]) and ds.d_large.values[0] == 2.0
        assert ds.rotation.values.tolist() == [1, 0]


def test_no_match_names_the_patterns(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothing\*\.nc"):
        open_runs(str(tmp_path / "nothing*.nc"))


def test_bad_file_raises_or_is_skipped(tmp_path, run_file):
    bad = tmp_path / "bad.nc"
    bad.write_bytes(b"not netcdf at all")
    with pytest.raises(RunFileError, match=f"^{bad}: not a netCDF file"):
        open_runs([run_file, bad])
    with pytest.warns(SkippedFilesWarning, match="bad.nc"):
        ds = open_runs(tmp_path / "*.nc", skip_bad=True)
    with ds:
        assert ds.sizes["run"] == 1
        [skipped] = json.loads(ds.attrs["skipped_files"])
        assert skipped["path"] == str(bad) and "not a netCDF file" in skipped["reason"]
    with pytest.raises(RunFileError, match="none of the 1 files"):
        open_runs([bad], skip_bad=True)


def test_files_of_one_trajectory_count_once(tmp_path):
    # A rerun or a copy (same scene and seed) does not block the folder: the file with the
    # most records is kept, the others are named in a warning and in the attributes.
    short = write_run(tmp_path / "a.nc", n_records=2)[0]
    long_ = write_run(tmp_path / "b.nc", n_records=4)[0]
    other = write_run(tmp_path / "c.nc", attrs=run_attrs("run-c", seed=8))[0]
    with pytest.warns(DuplicateRunsWarning, match=f"{short} repeats {long_}"):
        ds = open_runs(tmp_path / "*.nc")
    with ds:
        assert ds.path.values.tolist() == [str(long_), str(other)]
        [dup] = json.loads(ds.attrs["duplicate_files"])
        assert dup["kept"] == str(long_) and dup["dropped"] == [str(short)]
        assert dup["trajectory"].endswith("/seed=7")


def test_one_run_id_for_two_trajectories_is_refused(tmp_path):
    write_run(tmp_path / "a.nc")
    write_run(tmp_path / "b.nc", attrs=run_attrs(seed=9))
    with pytest.raises(ValueError, match="same run_id 'run-0' but different scenes or seeds"):
        open_runs(tmp_path / "*.nc")


def test_run_coordinates_cover_the_schema(tmp_path):
    write_run(tmp_path / "a.nc")
    with open_runs(tmp_path / "a.nc") as ds:
        for coord in schema.RUN_COORDINATES:
            assert ds[coord].dims == ("run",), coord
        assert ds.run_status.values.tolist() == ["completed"]
        assert ds.n_small.values.tolist() == [5]
