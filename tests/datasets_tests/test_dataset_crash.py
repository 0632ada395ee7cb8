"""A writer killed with SIGKILL leaves a readable .part holding exactly the synced records."""

from __future__ import annotations

import pathlib
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from runfile_factory import make_layout, record_data

from datasets.errors import RunFileError
from datasets.reader import open_run

HERE = pathlib.Path(__file__).parent

CHILD = textwrap.dedent("""
    import importlib.util, os, signal, sys
    spec = importlib.util.spec_from_file_location("helpers", sys.argv[1])
    helpers = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(helpers)
    n_synced = int(sys.argv[3])
    w, _ = helpers.write_run(sys.argv[2], n_records=n_synced, status=None)
    w.sync()
    w.append(**helpers.record_data(w.layout, n_synced))  # never synced
    os.kill(os.getpid(), signal.SIGKILL)
""")


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
@pytest.mark.parametrize("n_synced", [0, 5, 20])  # none, inside the first chunk, past it
def test_sigkilled_writer_keeps_the_synced_records(tmp_path, n_synced):
    path = tmp_path / "run.nc"
    proc = subprocess.run([sys.executable, "-c", CHILD, str(HERE / "runfile_factory.py"), str(path),
                           str(n_synced)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    part = pathlib.Path(f"{path}.part")
    assert part.exists() and not path.exists()

    expected = [record_data(make_layout(), k) for k in range(n_synced)]
    with open_run(part) as ds:
        assert ds.attrs["run_status"] == "running"
        assert ds.sizes["time"] == n_synced
        if n_synced:
            np.testing.assert_array_equal(ds.x.values, [r["x"] for r in expected])
            np.testing.assert_array_equal(ds.vx_layer.values, [r["vx_layer"] for r in expected])


LIVE_WRITER = textwrap.dedent("""
    import importlib.util, sys, time
    spec = importlib.util.spec_from_file_location("helpers", sys.argv[1])
    helpers = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(helpers)
    w, _ = helpers.write_run(sys.argv[2], n_records=2, status=None)
    w.sync()
    print("synced", flush=True)
    sys.stdin.read()  # hold the file open until the test closes our stdin
""")


@pytest.mark.skipif(sys.platform == "win32", reason="flock is POSIX")
def test_part_file_of_a_live_writer_is_reported_as_locked(tmp_path):
    path = tmp_path / "run.nc"
    with subprocess.Popen([sys.executable, "-c", LIVE_WRITER, str(HERE / "runfile_factory.py"),
                           str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                          text=True) as child:
        try:
            assert child.stdout.readline().strip() == "synced"
            with pytest.raises(RunFileError, match="locked by a process writing it"):
                open_run(f"{path}.part")
        finally:
            child.stdin.close()
            child.wait(timeout=30)
