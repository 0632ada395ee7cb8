"""The run index: what each file holds is read once and reused while the file is unchanged."""

from __future__ import annotations

import json
import os

import numpy as np
from runfile_factory import run_attrs, write_run

from datasets.reader import open_runs
from datasets.runindex import INDEX_VERSION, RunIndex


def test_a_second_open_reads_no_file_until_one_changes(tmp_path):
    paths = [write_run(tmp_path / f"r{i}.nc", seed=i, attrs=run_attrs(f"r{i}", seed=i))[0]
             for i in range(3)]
    folder = tmp_path / "index"
    first = RunIndex(folder)
    with open_runs(paths, index=first) as ds:
        before = ds["mean_vx"].values
    assert first.read_afresh == 3
    again = RunIndex(folder)  # a new process would start like this
    with open_runs(paths, index=again) as ds:
        np.testing.assert_array_equal(ds["mean_vx"].values, before)
    assert again.read_afresh == 0
    # a rewritten file (say, a resumed run) is read afresh, the others are not
    write_run(paths[1].with_suffix(".tmp.nc"), n_records=5, seed=1, attrs=run_attrs("r1", seed=1))
    os.replace(paths[1].with_suffix(".tmp.nc"), paths[1])
    third = RunIndex(folder)
    with open_runs(paths, index=third) as ds:
        assert ds.sizes["time"] == 5
    assert third.read_afresh == 1


def test_the_index_can_be_off_or_broken(tmp_path):
    path = write_run(tmp_path / "r.nc")[0]
    off = RunIndex(False)
    with open_runs(path, index=off) as ds:
        assert ds.sizes["run"] == 1
    folder = tmp_path / "index"
    RunIndex(folder).entries([path])
    (index_file,) = folder.glob("*.json")
    index_file.write_text("{not json")
    broken = RunIndex(folder)
    with open_runs(path, index=broken) as ds:
        assert ds.sizes["run"] == 1
    assert broken.read_afresh == 1
    assert json.loads(index_file.read_text())["version"] == INDEX_VERSION  # rewritten whole


def test_bad_files_are_remembered_with_their_reason(tmp_path):
    bad = tmp_path / "bad.nc"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)  # an HDF5 signature, then nothing
    folder = tmp_path / "index"
    entry = RunIndex(folder).entries([bad])[0]
    assert "cannot be read" in entry.error
    again = RunIndex(folder)
    assert again.entries([bad])[0].error == entry.error and again.read_afresh == 0


def test_many_files_are_read_by_child_processes_alike(tmp_path, monkeypatch):
    from datasets import runindex

    paths = [write_run(tmp_path / f"r{i}.nc", seed=i, attrs=run_attrs(f"r{i}", seed=i))[0]
             for i in range(4)]
    (tmp_path / "bad.nc").write_bytes(b"junk")
    paths.append(tmp_path / "bad.nc")
    monkeypatch.setattr(runindex, "PARALLEL_MIN", 2)
    from_children = []
    original = runindex.read_entries_in_children
    monkeypatch.setattr(runindex, "read_entries_in_children",
                        lambda *a: from_children.extend(original(*a)) or from_children)
    by_children = RunIndex(False, workers=2).entries(paths)
    assert len(from_children) == len(paths)  # every entry came from a child
    here = RunIndex(False, workers=1).entries(paths)
    assert [e.to_json() for e in by_children] == [e.to_json() for e in here]
    assert here[-1].error.startswith("not a netCDF file")
