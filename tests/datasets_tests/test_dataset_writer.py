"""RunWriter: write -> read round trip, refusals, status handling, CF compliance."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import netCDF4
import numpy as np
import pytest
from runfile_factory import make_layout, record_data, run_attrs, static_data, write_run

from datasets import schema
from datasets.reader import open_run
from datasets.validate import problems
from datasets.writer import RunLayout, RunWriter

LAYOUTS = {
    "rotating-all-fields": dict(rotation=True),
    "rotating-no-fields": dict(rotation=True, grain_fields=()),
    "frictionless": dict(rotation=False, grain_fields=("x", "y", "vx", "vy", "omega")),
    "frictionless-xy": dict(rotation=False, grain_fields=("y", "x")),
}


@pytest.mark.parametrize("kind", LAYOUTS)
def test_round_trip_is_identical(tmp_path, kind):
    layout = make_layout(**LAYOUTS[kind])
    path, expected = write_run(tmp_path / "run.nc", layout, n_records=20)  # > one chunk
    with open_run(path) as ds:
        names = {v.name for v in layout.variables}
        assert set(ds.variables) == names
        assert set(expected) == names
        for name, want in expected.items():
            got = ds[name].values
            assert got.shape == want.shape, name
            if want.dtype.kind == "O":
                assert got.tolist() == want.tolist(), name
            else:
                assert got.dtype == np.dtype(schema.VARIABLES_BY_NAME[name].dtype), name
                np.testing.assert_array_equal(got, want, err_msg=name)
        assert ds.attrs["run_status"] == "completed"
        assert ds.attrs["rotation"] == int(layout.rotation)
        assert ds.attrs["param_contact_rotation"] == 1  # bool stored as int8
        assert json.loads(ds.attrs["param_output_grain_fields"]) == list(schema.GRAIN_FIELDS)
        assert ds.attrs["schema_version"] == schema.SCHEMA_VERSION
        assert ds.attrs["history"].endswith(": " + run_attrs()["command_line"])


def test_layout_normalises_fields():
    layout = RunLayout(n_grain=3, n_layer=2, n_base=2, rotation=False,
                       grain_fields=["omega", "vx", "x"])
    assert layout.grain_fields == ("x", "vx")
    with pytest.raises(ValueError, match="unknown grain_fields.*'spin'"):
        RunLayout(n_grain=3, n_layer=2, n_base=2, rotation=True, grain_fields=("spin",))
    with pytest.raises(ValueError, match="n_grain = 0"):
        RunLayout(n_grain=0, n_layer=2, n_base=2, rotation=True)


def test_file_layout_on_disk(run_file):
    with netCDF4.Dataset(run_file) as nc:
        assert nc.data_model == "NETCDF4"
        assert nc.dimensions["time"].isunlimited() and nc.dimensions["event"].isunlimited()
        assert nc["x"].chunking() == [16, 6]
        assert nc["vx_layer"].chunking() == [16, 4]
        assert not nc["x"].filters()["zlib"]
        assert np.isnan(nc["x"].getncattr("_FillValue"))
        assert "_FillValue" not in nc["time"].ncattrs()
        assert "units" not in nc["layer_bounds"].ncattrs()


def test_unwritten_profile_entries_read_as_nan(tmp_path):
    # A record variable written for record 1 only: record 0 must come back as NaN.
    layout = make_layout()
    w, _ = write_run(tmp_path / "run.nc", layout, n_records=1, status=None)
    w._ds["vx_layer"][2] = np.ones(layout.n_layer)  # white-box: skip a record
    w._ds.close()
    with netCDF4.Dataset(w.part_path) as nc:
        assert np.isnan(nc["vx_layer"][1].filled(np.nan)).all()


def test_refuses_to_clobber(tmp_path, run_file):
    with pytest.raises(FileExistsError, match=f"{run_file}.*overwrite=True"):
        write_run(run_file)
    part = tmp_path / "other.nc.part"
    part.write_bytes(b"")
    with pytest.raises(FileExistsError, match="other.nc.part.*unfinished run"):
        write_run(tmp_path / "other.nc")


def test_overwrite_replaces_on_close(run_file):
    w = RunWriter.create(run_file, make_layout(), run_attrs("second"), overwrite=True)
    assert run_file.exists()  # the old result stays until the new one is complete
    w.write_static(**static_data(w.layout))
    w.append(**record_data(w.layout, 0))
    w.close("completed")
    with open_run(run_file) as ds:
        assert ds.attrs["run_id"] == "second"
        assert ds.sizes["time"] == 1


def test_creates_parent_directories(tmp_path):
    path, _ = write_run(tmp_path / "a" / "b" / "run.nc")
    assert path == tmp_path / "a" / "b" / "run.nc" and path.exists()
    assert not pathlib.Path(str(path) + ".part").exists()


def test_attribute_problems_are_all_listed(tmp_path):
    attrs = run_attrs(run_status="x", seeed=1, param_bad=None)
    del attrs["seed"], attrs["dt"]
    with pytest.raises(ValueError) as err:
        RunWriter.create(tmp_path / "r.nc", make_layout(), attrs)
    msg = str(err.value)
    for needle in ("run_status", "'seeed'", "did you mean", "'seed'", "'dt'", "param_bad"):
        assert needle in msg
    assert not list(tmp_path.iterdir())  # nothing was created
    with pytest.raises(ValueError, match="contradicts layout.rotation"):
        RunWriter.create(tmp_path / "r.nc", make_layout(rotation=False),
                         run_attrs(rotation=True))


def test_append_checks_its_input(tmp_path):
    w, _ = write_run(tmp_path / "run.nc", n_records=1, status=None)
    rec = record_data(w.layout, 1)
    with pytest.raises(ValueError, match=r"missing \['mean_vx'\]"):
        w.append(**{k: v for k, v in rec.items() if k != "mean_vx"})
    with pytest.raises(ValueError, match="unexpected.*'vx_layr' -> 'vx_layer'"):
        w.append(vx_layr=1.0, **rec)
    with pytest.raises(ValueError, match=r"vx_layer: shape \(3,\), expected \(4,\)"):
        w.append(**{**rec, "vx_layer": np.zeros(3)})
    with pytest.raises(TypeError, match="neighbor_rebuilds: integer variable"):
        w.append(**{**rec, "neighbor_rebuilds": 1.5})
    with pytest.raises(ValueError, match="must be finite and exceed"):
        w.append(**{**rec, "time": 0.0})
    with pytest.raises(ValueError, match="unknown event kind 'tlit'.*'tilt'"):
        w.log_event("tlit", "x", time=0.0, step=0)
    assert w.append(**rec) == 1 and w.n_records == 2
    w.close("completed")
    with pytest.raises(RuntimeError, match="closed"):
        w.append(**record_data(w.layout, 2))


def test_append_before_static_is_refused(tmp_path):
    w = RunWriter.create(tmp_path / "r.nc", make_layout(), run_attrs())
    with pytest.raises(RuntimeError, match="write_static"):
        w.append(**record_data(w.layout, 0))
    w.close("failed: test")


def test_close_status_and_idempotence(tmp_path):
    w, _ = write_run(tmp_path / "run.nc", status=None)
    with pytest.raises(ValueError, match="status 'done'"):
        w.close("done")
    assert w.part_path.exists() and not w.final_path.exists()
    assert w.close("interrupted") == w.final_path
    assert w.close("completed") == w.final_path  # second call: no-op
    assert not w.part_path.exists()
    with open_run(w.final_path) as ds:
        assert ds.attrs["run_status"] == "interrupted"


def test_context_manager_marks_failure(tmp_path):
    with (pytest.raises(RuntimeError, match="kernel blew up"),
          RunWriter.create(tmp_path / "r.nc", make_layout(), run_attrs()) as w):
        w.write_static(**static_data(w.layout))
        w.append(**record_data(w.layout, 0))
        raise RuntimeError("kernel blew up")
    with open_run(tmp_path / "r.nc") as ds:  # frames written before the failure survive
        assert ds.attrs["run_status"] == "failed: kernel blew up"
        assert ds.sizes["time"] == 1
    with RunWriter.create(tmp_path / "ok.nc", make_layout(), run_attrs()) as w:
        w.write_static(**static_data(w.layout))
    with open_run(tmp_path / "ok.nc") as ds:
        assert ds.attrs["run_status"] == "completed"


def test_reopen_appends_to_a_part_file(tmp_path):
    layout = make_layout(rotation=False, grain_fields=("x", "y"))
    w, expected = write_run(tmp_path / "run.nc", layout, n_records=2, status=None)
    w.sync()
    w._ds.close()  # as if the process had died after the sync
    again = RunWriter.reopen(w.part_path)
    assert again.layout == layout and again.n_records == 2
    with pytest.raises(ValueError, match="exceed"):
        again.append(**record_data(layout, 1))
    again.append(**record_data(layout, 2))
    path = again.close("completed")
    with open_run(path) as ds:
        np.testing.assert_array_equal(ds.time.values, [0.0, 0.5, 1.0])
        np.testing.assert_array_equal(ds.x.values[:2], expected["x"])
    with pytest.raises(ValueError, match="part"):
        RunWriter.reopen(path)


def _checker() -> str | None:
    exe = pathlib.Path(sys.executable).parent / "compliance-checker"
    return str(exe) if exe.exists() else shutil.which("compliance-checker")


@pytest.mark.skipif(_checker() is None, reason="compliance-checker is not installed")
def test_cf_compliance_checker_passes(tmp_path):
    files = [write_run(tmp_path / "rot.nc")[0],
             write_run(tmp_path / "norot.nc", make_layout(rotation=False, grain_fields=()))[0]]
    for f in files:
        assert problems(f) == []
        proc = subprocess.run(
            [_checker(), "--test=cf:1.11", "--skip-checks",
             "check_spatiotemporal_dims_have_coordinate_vars", os.fspath(f)],
            capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stdout + proc.stderr
