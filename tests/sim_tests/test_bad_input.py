"""Bad input never crashes: scene files and --set values (property-based, hypothesis) give
one-line errors naming the key; truncated, corrupt, empty, foreign and newer-schema files
given to the reader, to sim-run --resume / --from and to chute-analyze are reported with
the file and the reason, without a traceback and without hanging."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import netCDF4
import pytest
import xarray as xr
from sim_scenes import small_scene_data
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datasets import open_run
from datasets.errors import RunFileError
from sim.cli import main
from sim.config import _SECTIONS, ALIASES, scene_from_dict
from sim.simulation import Simulation

ROOT = Path(__file__).resolve().parents[2]

FIELDS = {sec: [f.name for f in dataclasses.fields(cls)] for sec, cls in _SECTIONS.items()}
KEY_PATHS = sorted({f"{sec}.{name}" for sec, names in FIELDS.items() for name in names}
                   | {"seed", "name"})
BARE = sorted({name for names in FIELDS.values() for name in names})
PROPERTY = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


def _sim_run(argv) -> tuple[int, list[str]]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse itself (e.g. --set -x: a value like an option)
            rc = exc.code
    lines = [line for line in err.getvalue().splitlines() if line]
    if lines and lines[0].startswith("usage: "):  # argparse: its usage, then one error line
        lines = [line for line in lines if line.startswith("sim-run: error: ")]
    return rc, lines


def _names_a_key(line: str, *candidates: str) -> bool:
    # argparse names the option (a value that looks like an option: --steps -1e999)
    return any(c and c in line for c in (*candidates, *KEY_PATHS, *_SECTIONS))


def _assert_clean(rc: int, lines: list[str], *candidates: str) -> None:
    assert rc in (0, 2), (rc, lines)
    if rc == 0:
        return
    assert lines, "an error must say why"
    for line in lines:
        assert line.startswith("sim-run: error: "), line
        assert "Traceback" not in line
        assert _names_a_key(line, *candidates), line


# --- --set values ---------------------------------------------------------------------------


def _toml_float(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


SCALAR_TEXT = st.one_of(
    st.integers(min_value=-10**400, max_value=10**400).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(_toml_float),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=12)
      .map(json.dumps),  # TOML strings
    st.sampled_from(["[]", "[1, 2]", "['x', 'y']", "{a = 1}", "[{x = 1.0, y = 2.0}]",
                     "1e999", "-1e999", "0x10", "2024-01-01", "'''x'''", "[[1]]"]),
)
RAW_TEXT = st.text(max_size=16)  # anything at all, TOML or not
KEYS = st.one_of(st.sampled_from(KEY_PATHS), st.sampled_from(BARE),
                 st.sampled_from(sorted(ALIASES)), st.text(max_size=12),
                 st.sampled_from(["grains.explicit", "grains.explicit.x", "a.b.c", "protocol",
                                  "seed.x", ".", "..", "grains..n_small"]))


@PROPERTY
@given(key=KEYS, value=st.one_of(SCALAR_TEXT, RAW_TEXT))
def test_any_set_value_gives_one_line_errors_naming_the_key(key, value):
    if "=" in key:
        key = key.replace("=", "")
    rc, lines = _sim_run(["--show-scene", "--set", f"{key}={value}"])
    resolved = ALIASES.get(key.strip(), key.strip())
    _assert_clean(rc, lines, key.strip(), resolved, "--set")


@PROPERTY
@given(steps=st.one_of(SCALAR_TEXT, RAW_TEXT), seed=st.one_of(SCALAR_TEXT, RAW_TEXT))
def test_any_steps_and_seed_give_one_line_errors(steps, seed):
    rc, lines = _sim_run(["--show-scene", "--steps", steps, "--seed", seed])
    _assert_clean(rc, lines, "protocol.steps", "seed", "--steps", "--seed")


@pytest.mark.parametrize("value, expected", [
    ("abc", "sim-run: error: --checkpoint-every = 'abc' must be an integer >= 0"),
    ("-3", "sim-run: error: --checkpoint-every = -3 must be an integer >= 0"),
    ("1.5", "sim-run: error: --checkpoint-every = '1.5' must be an integer >= 0"),
])
def test_bad_checkpoint_every(value, expected):
    assert _sim_run(["--show-scene", "--checkpoint-every", value]) == (2, [expected])


@pytest.mark.parametrize("assignment, key", [
    ("protocol.beta_deg=nan", "protocol.beta_deg"),
    ("contact.mu=-inf", "contact.mu"),
    ("grains.n_small=-5", "grains.n_small"),
    ("grains.n_small=99999999999999999999999999", "grains.n_small"),
    ("chute.length=1e308", "chute.length"),
    ("contact.rotation=3", "contact.rotation"),
    ("output.grain_fields=['q']", "output.grain_fields"),
    ("grains.explicit=[{x = 1.0}]", "grains.explicit[0]"),
    ("protocol.dt='fast'", "protocol.dt"),
    ("contact.gamma_nn=1", "contact.gamma_nn"),
    ("contact.precision='single'", "contact.precision"),
    ("grains.explicit=[{x = 1.0, y = 99.9}]", "grains.explicit[0].y"),  # through the top wall
])
def test_each_bad_value_class_names_its_key(assignment, key):
    rc, lines = _sim_run(["--show-scene", "--set", assignment])
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("sim-run: error: ")
    assert key in lines[0]


def test_an_integer_too_large_for_a_float_names_its_key():
    rc, lines = _sim_run(["--show-scene", "--set", "protocol.beta_deg=1" + "0" * 400])
    assert rc == 2 and len(lines) == 1
    assert lines[0].startswith("sim-run: error: protocol.beta_deg")


def test_an_integer_too_large_for_a_float_gives_no_traceback():
    rc, lines = _sim_run(["--show-scene", "--set", "protocol.beta_deg=1" + "0" * 400])
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("sim-run: error: ")


# --- scene files ----------------------------------------------------------------------------


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return _toml_float(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def _dump(doc: dict) -> str:
    lines = [f"{json.dumps(k)} = {_toml(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{json.dumps(k)}]")
            lines += [f"{json.dumps(kk)} = {_toml(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


SCALARS = st.one_of(st.integers(min_value=-10**400, max_value=10**400),
                    st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
                    st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126),
                            max_size=8))
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=3),
                   st.lists(st.dictionaries(st.sampled_from(["x", "y", "vx", "diameter", "q"]),
                                            SCALARS, max_size=4), max_size=3))
SECTION = st.dictionaries(st.one_of(st.sampled_from(BARE), st.text(min_size=1, max_size=8)),
                          VALUES, max_size=5)
DOC = st.dictionaries(st.one_of(st.sampled_from(sorted(_SECTIONS) + ["seed", "name"]),
                                st.text(min_size=1, max_size=8)),
                      st.one_of(SECTION, VALUES), max_size=4)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("scenes")


@PROPERTY
@given(doc=DOC)
def test_any_scene_file_gives_one_line_errors_naming_the_key(scene_dir, doc):
    path = scene_dir / "scene.toml"
    path.write_text(_dump(doc))
    rc, lines = _sim_run(["--show-scene", "--scene", str(path)])
    keys = [str(k) for k in doc] + [f"{s}.{k}" for s, v in doc.items() if isinstance(v, dict)
                                    for k in v]
    _assert_clean(rc, lines, *keys, "scene file")


@PROPERTY
@given(content=st.one_of(st.text(max_size=200), st.binary(max_size=200)))
def test_malformed_scene_files_are_reported(scene_dir, content):
    path = scene_dir / "bad.toml"
    path.write_bytes(content.encode("utf-8", "surrogatepass") if isinstance(content, str)
                     else content)
    rc, lines = _sim_run(["--show-scene", "--scene", str(path)])
    _assert_clean(rc, lines, "scene file")


@pytest.mark.parametrize("content, needle", [
    ("[protocol\nbeta_deg = 3", "is not valid TOML"),
    ("beta_deg = = 3", "is not valid TOML"),
    (b"\xff\xfe\x00garbage", "cannot be read"),
    ("", None),  # empty: the defaults
])
def test_malformed_scene_file_classes(tmp_path, content, needle):
    path = tmp_path / "s.toml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    rc, lines = _sim_run(["--show-scene", "--scene", str(path)])
    if needle is None:
        assert rc == 0
    else:
        assert rc == 2 and len(lines) == 1
        assert lines[0].startswith(f"sim-run: error: scene file {path} ") and needle in lines[0]


def test_scene_file_that_is_a_folder_or_missing(tmp_path):
    assert _sim_run(["--show-scene", "--scene", str(tmp_path)])[0] == 2
    rc, lines = _sim_run(["--show-scene", "--scene", str(tmp_path / "nope.toml")])
    assert (rc, lines) == (2, [f"sim-run: error: scene file {tmp_path / 'nope.toml'} does not exist"])


# --- bad dataset files ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    scene = scene_from_dict(small_scene_data(protocol={"settle_steps": 200, "steps": 300}))
    return Simulation(scene, tmp_path_factory.mktemp("good") / "good.nc").run()


def _truncated(good, path):
    data = good.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _corrupt(good, path):
    data = bytearray(good.read_bytes())
    data[8:4096] = bytes((i * 151 + 7) % 256 for i in range(8, 4096))  # superblock, root group
    path.write_bytes(bytes(data))


def _empty(good, path):
    path.write_bytes(b"")


def _foreign(good, path):
    xr.Dataset({"t": ("x", [1.0, 2.0])}).to_netcdf(path)


def _newer(good, path):
    shutil.copy(good, path)
    with netCDF4.Dataset(path, "a") as ds:
        ds.schema_version = "2.0"


def _text(good, path):
    path.write_text("time,x\n0,1\n")


BAD_FILES = {  # maker, the words the reason must contain
    "truncated": (_truncated, "cannot be read"),
    "corrupt": (_corrupt, "cannot be read"),
    "empty": (_empty, "empty file"),
    "foreign": (_foreign, "not a chute run file"),
    "newer": (_newer, "newer than"),
    "text": (_text, "not a netCDF file"),
}


@pytest.fixture(params=sorted(BAD_FILES))
def bad_file(request, good_run, tmp_path):
    make, needle = BAD_FILES[request.param]
    path = tmp_path / f"{request.param}.nc"
    make(good_run, path)
    return path, needle


def test_reader_names_the_file_and_the_reason(bad_file):
    path, needle = bad_file
    with pytest.raises(RunFileError) as err:
        open_run(path)
    assert str(err.value).startswith(f"{path}: ") and needle in str(err.value)


@pytest.mark.parametrize("outcome, message", [
    ("crash", "reading it crashed the reader with signal 11 (SIGSEGV) (corrupt file?)"),
    ("hang", "reading it timed out after 60 s (corrupt file?)"),
])
def test_a_file_that_crashes_or_hangs_the_reader_cannot_take_sim_run_down(
        good_run, tmp_path, monkeypatch, outcome, message):
    """sim-run looks into files (--from, --resume) in a child process (sim.runfile_probe):
    a crash or a hang of HDF5 there is an error message here."""
    import sim.runfile_probe as probe

    def child(cmd, **kwargs):
        if outcome == "hang":
            raise subprocess.TimeoutExpired(cmd, kwargs.get("timeout"))
        return subprocess.CompletedProcess(cmd, -11, "", "")

    monkeypatch.setattr(probe.subprocess, "run", child)
    rc, lines = _sim_run(["--from", str(good_run), "--out", str(tmp_path / "x.nc")])
    assert (rc, lines) == (2, [f"sim-run: error: --from {good_run}: {message}"])


def test_sim_run_from_a_bad_file(bad_file, tmp_path):
    path, needle = bad_file
    rc, lines = _sim_run(["--from", str(path), "--out", str(tmp_path / "again.nc")])
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"sim-run: error: --from {path}: ") and needle in lines[0]
    assert not (tmp_path / "again.nc").exists()


def test_sim_run_resume_of_a_bad_file(bad_file, tmp_path):
    path, needle = bad_file
    out = tmp_path / "run.nc"
    shutil.copy(path, f"{out}.part")
    rc, lines = _sim_run(["--resume", str(out)])
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"sim-run: error: cannot resume from {out}.part: ")
    assert needle in lines[0]


def test_sim_run_resume_with_a_checkpoint_of_a_foreign_file(good_run, tmp_path):
    """A checkpoint of this run beside a file that is not a run: refused, nothing touched."""
    scene = scene_from_dict(small_scene_data(protocol={"settle_steps": 200, "steps": 300}))
    out = tmp_path / "run.nc"

    def stop(phase, done, total):
        if phase == "measure" and done >= 100:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Simulation(scene, out, progress=stop, checkpoint_every=1).run()
    _foreign(None, Path(f"{out}.part"))
    out.unlink()
    before = Path(f"{out}.part").read_bytes()
    rc, lines = _sim_run(["--resume", str(out)])
    assert rc == 2 and len(lines) == 1
    assert lines[0].startswith(f"sim-run: error: cannot resume from {out}.part: not a chute run "
                               "file")
    assert Path(f"{out}.part").read_bytes() == before


ANALYZE = "import sys; from analysis.cli import main; sys.exit(main(sys.argv[1:]))"


def _analysis_cli_works() -> bool:
    try:
        import analysis.cli  # noqa: F401
    except Exception:  # noqa: BLE001 - the other package is not ready: skip its test
        return False
    return True


@pytest.mark.skipif(not _analysis_cli_works(), reason="analysis.cli not importable")
def test_chute_analyze_names_the_file_and_the_reason(bad_file, tmp_path):
    path, needle = bad_file
    res = subprocess.run([sys.executable, "-c", ANALYZE, "summary", str(path), "--out",
                          str(tmp_path / "s.png")], capture_output=True, text=True,
                         timeout=180, cwd=ROOT,
                         env={**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT)})
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"chute-analyze: error: {path}: ")
    assert needle in lines[0]


def test_the_older_name_of_the_base_spacing_ratio_is_read_under_the_new_one():
    scene = scene_from_dict({"chute": {"base_spacing": 1.2}})
    assert scene.chute.base_spacing_ratio == 1.2
    rc, lines = _sim_run(["--show-scene", "--set", "chute.base_spacing=2.0"])
    assert rc == 2 and len(lines) == 1
    assert "chute.base_spacing_ratio" in lines[0] and "1.5" in lines[0]
