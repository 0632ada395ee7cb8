"""Files opened again while other datasets of them are open, files of schema 1.0, and more
files than xarray keeps open at once."""

from __future__ import annotations

import gzip
import pathlib
import shutil
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
import xarray as xr
from runfile_factory import make_layout, run_attrs, write_run

from datasets import identity, schema, validate
from datasets.errors import DuplicateRunsWarning
from datasets.reader import open_run, open_runs

DATA = pathlib.Path(__file__).resolve().parent.parent / "data" / "schema_1_0"
REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def old_files(tmp_path_factory) -> list[pathlib.Path]:
    """The schema-1.0 files of tests/data, unpacked (five synthetic runs, one sim-run)."""
    out = tmp_path_factory.mktemp("schema_1_0")
    paths = []
    for packed in sorted(DATA.glob("*.nc.gz")):
        target = out / packed.name[: -len(".gz")]
        with gzip.open(packed) as src, open(target, "wb") as dst:
            shutil.copyfileobj(src, dst)
        paths.append(target)
    return paths


@pytest.fixture(scope="module")
def new_files(tmp_path_factory) -> list[pathlib.Path]:
    out = tmp_path_factory.mktemp("schema_1_1")
    return [write_run(out / f"r{i}.nc", seed=i, attrs=run_attrs(f"r{i}", seed=i))[0]
            for i in range(5)]


REOPEN = textwrap.dedent("""
    import sys
    import datasets
    files = sys.argv[1:]
    a = datasets.open_runs(files)
    b = datasets.open_runs(files)
    b.close()
    c = datasets.open_runs(files)
    total = float(a["mean_vx"].sum() + c["mean_vx"].sum())
    assert list(c["event_message"].values[0][:2]) == list(a["event_message"].values[0][:2])
    print("survived", total)
""")


@pytest.mark.parametrize("which", ["old_files", "new_files"])
def test_reopening_the_same_files_does_not_crash(which, request):
    # The notebook pattern "run the cell again": open, open again, close the second, open
    # a third time. netCDF-C crashed here (segmentation fault) on schema-1.0 files.
    files = [str(p) for p in request.getfixturevalue(which)][:5]
    proc = subprocess.run([sys.executable, "-c", REOPEN, *files], capture_output=True,
                          text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "survived" in proc.stdout


def test_new_files_survive_the_sequence_in_plain_xarray_too(new_files):
    # Schema 1.1 stores event messages as fixed-length text: xarray's own netCDF4 engine
    # (what a user calls directly) survives the sequence on them.
    code = textwrap.dedent("""
        import sys, xarray as xr
        f = sys.argv[1:]
        a = [xr.open_dataset(p) for p in f]
        b = [xr.open_dataset(p) for p in f]
        for d in b: d.close()
        c = [xr.open_dataset(p) for p in f]
        print("survived", [str(d["event_message"].values[0]) for d in c][:1])
    """)
    proc = subprocess.run([sys.executable, "-c", code, *map(str, new_files)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "survived ['chute tilted to 20 degrees']" in proc.stdout


def test_schema_1_0_files_are_read_and_keyed(old_files):
    for path in old_files:
        assert validate.problems(path) == [], path
    with open_runs(old_files) as ds:
        assert ds.sizes["run"] == len(old_files)
        assert set(ds.attrs.get("schema_version", "1.0").split()) == {"1.0"}
        sim = ds.sel(run=[r for r, p in zip(ds.run.values, ds.path.values)
                          if p.endswith("sim-tiny.nc")])
        (sim_path,) = [p for p in old_files if p.name == "sim-tiny.nc"]
        with xr.open_dataset(sim_path) as plain:
            key = identity.scene_key(plain.attrs["scene_json"])
            np.testing.assert_array_equal(  # on the union of all runs' times
                sim["mean_vx"].sel(time=plain["time"].values).values[0], plain["mean_vx"].values)
            assert list(sim["event_message"].values[0]) == list(plain["event_message"].values)
        assert sim["scene_key"].item() == key
        assert sim["protocol.beta_deg"].item() == 20.0
        # 1.0's names for the base's spacing ratio and pitch, read under 1.1's
        assert sim["chute.base_spacing_ratio"].item() == plain.attrs["param_chute_base_spacing"]
        assert "chute.base_spacing" not in sim.coords
    with open_run(sim_path) as one:
        assert one.attrs["base_pitch"] == plain.attrs["base_spacing"]
        assert "base_spacing" not in one.attrs
        synthetic = [k for k, p in zip(ds["scene_key"].values, ds.path.values)
                     if "synthetic" in p]
        assert len(set(synthetic)) == 1  # five seeds of one scene


def test_a_rerun_of_a_schema_1_0_run_counts_once(old_files, tmp_path):
    # sim-run --from of 1.0 gave the rerun the same run_id: the folder opens, counted once.
    sim = old_files[-1]
    again = tmp_path / "sim-again.nc"
    shutil.copy(sim, again)
    with pytest.warns(DuplicateRunsWarning, match="sim-again.nc repeats"):
        ds = open_runs([sim, again])
    assert ds.sizes["run"] == 1


def test_event_messages_are_fixed_length_text(tmp_path):
    long_message = "é" * 400 + " end"  # 804 bytes of UTF-8: cut at a character boundary
    w, _ = write_run(tmp_path / "e.nc", status=None)
    w.log_event("warning", long_message, time=0.0, step=0)
    path = w.close("completed")
    import netCDF4

    with netCDF4.Dataset(path) as nc:
        var = nc["event_message"]
        assert var.dtype == np.dtype("S1")
        assert var.dimensions == (schema.EVENT, schema.EVENT_CHARS)
    with open_run(path) as ds:
        text = str(ds["event_message"].values[-1])
    assert text.endswith(schema.TRUNCATION_MARK) and text.startswith("éé")
    assert len(text.encode()) <= schema.EVENT_MESSAGE_BYTES
    assert "\ufffd" not in text
    with xr.open_dataset(path) as plain:
        assert str(plain["event_message"].values[-1]) == text
        assert str(plain["event_message"].values[0]) == "chute tilted to 20 degrees"


def test_more_files_than_xarray_keeps_open(tmp_path):
    # xarray's file cache holds 128 handles; the reader keeps none between reads.
    layout = make_layout(grain_fields=("x",), n_grain=3, n_layer=2, n_base=2)
    paths = [write_run(tmp_path / f"r{i:03d}.nc", layout, n_records=2, seed=i,
                       attrs=run_attrs(f"r{i}", seed=i))[0] for i in range(140)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_runs(paths) as ds:
            assert ds.sizes["run"] == 140
            assert np.isfinite(ds["x"].values).all()
    singles = [open_run(p) for p in paths]
    assert sum(float(s["mean_vx"].sum()) for s in singles) == pytest.approx(
        float(sum(np.asarray(s["mean_vx"].values).sum() for s in singles)))
    for s in singles:
        s.close()
