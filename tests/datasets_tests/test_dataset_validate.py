"""Validator: every problem of a broken file is listed; crashes are contained."""

from __future__ import annotations

import json
import subprocess
import sys

import netCDF4
import numpy as np
import pytest
import xarray as xr
from runfile_factory import make_layout, write_run

from datasets import schema, validate
from datasets.errors import SchemaError
from datasets.validate import check, problems, safe_problems


def _rewrite(src, dst, edit):
    """Copy a run file through xarray, applying `edit(ds) -> ds` on the way."""
    with xr.open_dataset(src, decode_times=False) as ds:
        edit(ds.load()).to_netcdf(dst, engine="netcdf4")
    return dst


def test_valid_file_has_no_problems(run_file):
    assert problems(run_file) == []
    check(run_file)
    with xr.open_dataset(run_file) as ds:
        assert problems(ds) == []


def test_every_problem_is_listed(tmp_path, run_file):
    def edit(ds):
        ds = ds.drop_vars("mean_vx")
        ds["vx_layer"].attrs["units"] = "m/s"
        ds["species"][:] = 3
        ds["layer_bounds"][0, 1] = 0.7  # no longer contiguous, centre off
        ds.attrs["run_status"] = "exploded"
        del ds.attrs["seed"]
        ds["extra"] = ds["mean_height_small"]
        return ds

    bad = _rewrite(run_file, tmp_path / "bad.nc", edit)
    found = problems(bad)
    text = "\n".join(found)
    for needle in ("missing global attributes: seed", "missing variables: mean_vx",
                   "unexpected variables: extra", "vx_layer: units 'm/s', expected '1'",
                   "species holds [3]", "run_status 'exploded'", "not contiguous",
                   "centres are not the means"):
        assert needle in text, (needle, found)
    assert len(found) == 8, found

    with pytest.raises(SchemaError) as err:
        check(bad)
    lines = str(err.value).splitlines()
    assert lines[0].startswith(str(bad)) and "8 schema problems" in lines[0]
    assert len(lines) == 1 + len(found)
    assert err.value.problems == found and err.value.path == str(bad)


def test_wrong_dims_dtype_and_rotation(tmp_path):
    src, _ = write_run(tmp_path / "src.nc", make_layout(rotation=False, grain_fields=("x",)))

    def edit(ds):
        ds["omega"] = ds["x"]  # angular data in a non-rotating run
        ds["step"] = ds["step"].astype("f8")
        ds["mass"] = ds["mass"].expand_dims(nv=2)
        return ds

    found = problems(_rewrite(src, tmp_path / "bad.nc", edit))
    assert "unexpected variables: omega (rotation is off)" in found
    assert "step: dtype float64, expected int64" in found
    assert "mass: dimensions ('nv', 'grain'), expected ('grain',)" in found


def test_time_must_increase(tmp_path, run_file):
    def edit(ds):
        ds["time"] = ("time", ds.time.values[::-1].copy(), ds.time.attrs)
        return ds

    found = problems(_rewrite(run_file, tmp_path / "bad.nc", edit))
    assert any("time is not strictly increasing" in p for p in found), found


def test_newer_schema_is_refused_with_advice(tmp_path, run_file):
    with netCDF4.Dataset(run_file, "a") as nc:
        nc.schema_version = "2.0"
    assert problems(run_file) == [
        "schema_version 2.0 is newer than this reader (1.x); upgrade chute-segregation"]
    with netCDF4.Dataset(run_file, "a") as nc:
        nc.schema_version = "1.7"  # newer minor: readable
    assert problems(run_file) == []


def test_foreign_netcdf(tmp_path):
    path = tmp_path / "foreign.nc"
    xr.Dataset({"temperature": ("x", np.arange(3.0))}).to_netcdf(path)
    [only] = problems(path)
    assert "not a chute run file: no schema_name" in only


@pytest.mark.parametrize("content, needle", [(b"", "empty file"),
                                              (b"hello world", "not a netCDF file")])
def test_unreadable_files(tmp_path, content, needle):
    path = tmp_path / "x.nc"
    path.write_bytes(content)
    [only] = problems(path)
    assert needle in only
    assert problems(tmp_path / "missing.nc") == ["no such file"]


def test_command_line(tmp_path, run_file):
    bad = tmp_path / "bad.nc"
    bad.write_bytes(b"garbage!")
    assert validate.main([str(run_file)]) == 0
    proc = subprocess.run([sys.executable, "-m", "datasets.validate", str(run_file), str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert f"{run_file}: ok" in proc.stdout
    assert f"{bad}: 1 problem\n  - not a netCDF file" in proc.stdout
    assert "RuntimeWarning" not in proc.stderr


def test_safe_problems_runs_in_a_subprocess(tmp_path, run_file):
    bad = tmp_path / "bad.nc"
    bad.write_bytes(b"garbage!")
    assert safe_problems(run_file) == []
    assert "not a netCDF file" in safe_problems(bad)[0]


def test_safe_problems_reports_crash_and_timeout(monkeypatch, run_file):
    def crashed(cmd, **kw):
        return subprocess.CompletedProcess(cmd, -11, "", "")

    monkeypatch.setattr(validate.subprocess, "run", crashed)
    assert safe_problems(run_file) == ["reader crashed with signal 11 (SIGSEGV) (corrupt file?)"]

    def hung(cmd, timeout, **kw):
        raise subprocess.TimeoutExpired(cmd, timeout)

    monkeypatch.setattr(validate.subprocess, "run", hung)
    assert safe_problems(run_file, timeout=2) == ["reader timed out after 2 s (corrupt file?)"]


def test_json_output(run_file, capsys):
    assert validate.main(["--json", str(run_file)]) == 0
    assert json.loads(capsys.readouterr().out) == {str(run_file): []}


def test_event_kinds_of_older_files_are_a_leading_part(tmp_path, run_file):
    # Event kinds are only appended: a file listing the first ones (written before the
    # newest kind existed) is valid; other flags are not.
    kinds = list(schema.EVENT_KINDS)
    with netCDF4.Dataset(run_file, "a") as nc:
        nc["event_kind"].flag_values = np.arange(len(kinds) - 1, dtype=np.int8)
        nc["event_kind"].flag_meanings = " ".join(kinds[:-1])
    assert problems(run_file) == []
    with netCDF4.Dataset(run_file, "a") as nc:
        nc["event_kind"].flag_meanings = " ".join(reversed(kinds[:-1]))
    assert any("flag_meanings" in p for p in problems(run_file))


def test_stress_variables_come_all_together_and_since_1_2(tmp_path):
    path, data = write_run(tmp_path / "s.nc", make_layout(stress=True))
    assert problems(path) == []
    assert data["stress_yy_layer"].shape == (3, 4) and data["base_traction_x"].shape == (3,)
    with xr.open_dataset(path) as ds:
        attrs = ds["stress_yx_layer"].attrs
    assert attrs["cell_methods"] == "time: mean layer: mean" and "Cauchy" in attrs["comment"]

    def drop_one(ds):
        return ds.drop_vars("kinetic_stress_xy_layer")

    found = problems(_rewrite(path, tmp_path / "part.nc", drop_one))
    assert "missing variables: kinetic_stress_xy_layer" in found
    with netCDF4.Dataset(path, "a") as nc:
        nc.schema_version = "1.1"
    assert "stress variables in a schema 1.1 file (they came with 1.2)" in problems(path)
