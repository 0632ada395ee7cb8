"""sim-run: presets, overrides, and one-line errors naming the key and the allowed range."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from datasets import open_run
from sim.cli import main
from sim.presets import list_presets

SMALL = ["--set", "grains.n_small=60", "--set", "grains.n_large=2", "--set", "chute.length=12",
         "--set", "chute.height=30", "--set", "protocol.settle_steps=200", "--steps", "200",
         "--set", "output.interval=100", "--quiet"]


def _errors(capsys) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines() if line]


def test_list_presets(capsys):
    assert main(["--list-presets"]) == 0
    out = capsys.readouterr().out
    for name in ("base", "fig5", "norotation", "single_large", "two_disk", "disk_on_base"):
        assert name in out


def test_every_preset_resolves_to_a_valid_scene(capsys):
    for name in list_presets():
        assert main(["--preset", name, "--show-scene"]) == 0, name
        scene = json.loads(capsys.readouterr().out)
        assert scene["name"] == name


def test_run_writes_a_valid_dataset(tmp_path):
    out = tmp_path / "runs" / "b17.nc"
    assert main(["--out", str(out), "--mkdir", "--set", "beta=17", "--seed", "5", *SMALL]) == 0
    ds = open_run(out)
    assert ds.attrs["param_protocol_beta_deg"] == 17.0 and ds.attrs["seed"] == 5
    assert ds.attrs["command_line"].startswith("sim-run --out")
    assert ds.sizes["time"] == 3


def test_existing_output_needs_force(tmp_path, capsys):
    out = tmp_path / "r.nc"
    assert main(["--out", str(out), *SMALL]) == 0
    assert main(["--out", str(out), *SMALL]) == 2
    err = _errors(capsys)
    assert err == [f"sim-run: error: {out} exists; pass --force to overwrite it, or choose another --out"]
    assert main(["--out", str(out), "--force", *SMALL]) == 0


@pytest.mark.parametrize("args, expected", [
    (["--set", "contact.gama_n=3"], ['sim-run: error: unknown key "contact.gama_n"; did you mean "contact.gamma_n"?']),
    (["--set", "contact.gamma_n=-1"], ["sim-run: error: contact.gamma_n = -1.0 is out of range [0, 1e+06]"]),
    (["--set", "beta=95"], ["sim-run: error: protocol.beta_deg = 95.0 is out of range [-90, 90]"]),
    (["--set", "protocol.dt=nan"], ["sim-run: error: protocol.dt = nan must be finite"]),
    (["--set", "grains.n_small=abc"], ["sim-run: error: grains.n_small = 'abc' must be an integer"]),
    (["--steps", "-5"], ["sim-run: error: protocol.steps = -5 is out of range [0, 1e+12]"]),
    (["--set", "nonsense"], ['sim-run: error: --set "nonsense" must look like section.key=value (e.g. protocol.beta_deg=17)']),
    (["--preset", "nope"], ['sim-run: error: unknown preset "nope"; choose one of: ' + ", ".join(list_presets())]),
])
def test_bad_input_gives_one_line_per_problem(args, expected, tmp_path, capsys):
    assert main(["--out", str(tmp_path / "x.nc"), *args]) == 2
    assert _errors(capsys) == expected
    assert not (tmp_path / "x.nc").exists() and not (tmp_path / "x.nc.part").exists()


def test_several_problems_are_reported_together(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "x.nc"), "--set", "contact.mu=-1", "--set", "chute.length=0"]) == 2
    assert _errors(capsys) == ["sim-run: error: contact.mu = -1.0 is out of range [0, 100]",
                               "sim-run: error: chute.length = 0.0 is out of range [1, 1e+07]"]


def test_time_step_too_large_for_the_contact_stiffness(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "x.nc"), "--set", "protocol.dt=0.02"]) == 2
    (line,) = _errors(capsys)
    assert line.startswith("sim-run: error: protocol.dt = 0.02 is too large: it must be at most")
    assert "gamma" in line or "stiffness" in line


def test_overlapping_explicit_grains(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text("""
[chute]
base = false
[protocol]
gravity = false
settle_steps = 0
[[grains.explicit]]
x = 5.0
y = 5.0
[[grains.explicit]]
x = 5.5
y = 5.0
""")
    assert main(["--out", str(tmp_path / "x.nc"), "--scene", str(scene)]) == 2
    assert _errors(capsys) == ["sim-run: error: grains.explicit[0] and grains.explicit[1] overlap: "
                               "distance 0.5 < contact distance 1"]


def test_malformed_scene_file(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text("[protocol\nbeta_deg = 3")
    assert main(["--out", str(tmp_path / "x.nc"), "--scene", str(scene)]) == 2
    (line,) = _errors(capsys)
    assert line.startswith(f"sim-run: error: scene file {scene} is not valid TOML")


def test_unwritable_output_is_reported_before_the_run(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["--out", str(blocker / "sub" / "x.nc"), "--mkdir", *SMALL]) == 2
    (line,) = _errors(capsys)
    assert line.startswith("sim-run: error: cannot create the output folder")


def test_output_into_a_missing_folder_is_an_error_unless_asked(tmp_path, capsys):
    out = tmp_path / "new" / "x.nc"
    assert main(["--out", str(out), *SMALL]) == 2
    assert _errors(capsys) == [f"sim-run: error: the output folder {out.parent} does not "
                               f"exist; create it or pass --mkdir"]
    assert not out.parent.exists()
    assert main(["--out", str(out), "--mkdir", *SMALL]) == 0 and out.exists()


def test_console_script_runs_two_disks_from_the_command_line(tmp_path):
    out = tmp_path / "td.nc"
    res = subprocess.run([sys.executable, "-m", "sim.cli", "--preset", "two_disk", "--out", str(out),
                          "--quiet"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    ds = open_run(out).load()
    assert ds.sizes["grain"] == 2 and ds.sizes["base"] == 0
    # momentum is conserved through the collision (no gravity, no base)
    p = (ds.mass * ds.vx).sum("grain")
    assert float(abs(p - p[0]).max()) < 1e-10


# --- every problem at once, and what a new user meets --------------------------------------


@pytest.mark.parametrize("args, expected", [
    (["--set", "beta=95", "--set", "dt=0.02"],
     ["protocol.beta_deg = 95.0 is out of range [-90, 90]",
      "protocol.dt = 0.02 is too large: it must be at most 0.00267, set by contact.gamma_n"]),
    (["--set", "mu=abc", "--set", "beta=95", "--set", "dt=0.02"],
     ["contact.mu = 'abc' must be a number", "protocol.beta_deg = 95.0 is out of range",
      "protocol.dt = 0.02 is too large"]),
    (["--set", "bta=20", "--set", "beta=95", "--steps", "x"],
     ['unknown key "bta"; did you mean "beta" (protocol.beta_deg)?',
      "protocol.beta_deg = 95.0 is out of range", "protocol.steps = 'x' must be an integer"]),
], ids=["range-and-dt", "type-range-and-dt", "unknown-range-and-type"])
def test_every_kind_of_problem_is_reported_together(args, expected, capsys):
    assert main(["--show-scene", *args]) == 2
    lines = _errors(capsys)
    assert len(lines) == len(expected), lines
    for start in expected:
        assert sum(line.startswith(f"sim-run: error: {start}") for line in lines) == 1, lines


@pytest.mark.parametrize("key, suggestion", [
    ("bta", '"beta" (protocol.beta_deg)'), ("gama_n", '"gamma_n" (contact.gamma_n)'),
    ("thread", '"threads" (parallel.threads)'), ("stpes", '"steps" (protocol.steps)'),
    ("protocol.beta", '"protocol.beta_deg"'), ("setle_steps", '"settle_steps" '
                                                              '(protocol.settle_steps)'),
])
def test_misspelt_bare_keys_and_aliases_get_a_did_you_mean(key, suggestion, capsys):
    assert main(["--show-scene", "--set", f"{key}=1"]) == 2
    assert _errors(capsys) == [f'sim-run: error: unknown key "{key}"; did you mean '
                               f'{suggestion}?']


def test_show_scene_toml_reads_back_as_the_same_scene(tmp_path, capsys):
    for name in list_presets():
        assert main(["--preset", name, "--set", "beta=13", "--show-scene", "toml"]) == 0
        path = tmp_path / f"{name}.toml"
        path.write_text(capsys.readouterr().out)
        assert main(["--preset", name, "--set", "beta=13", "--show-scene"]) == 0
        want = capsys.readouterr().out
        # on top of another preset, so that every key must come from the file
        other = "two_disk" if name != "two_disk" else "base"
        assert main(["--preset", other, "--scene", str(path), "--show-scene"]) == 0
        assert capsys.readouterr().out == want, name


def test_progress_counts_settling_and_measured_steps_apart(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "p.nc"),
                 *[a for a in SMALL if a != "--quiet"]]) == 0
    err = capsys.readouterr().err.splitlines()
    assert "sim-run: settling step 200/200 (100%)" in " ".join(err)
    assert "sim-run: measured step 200/200 (100%)" in " ".join(err)
    assert not any("/400" in line for line in err)  # never one total of both


def test_a_line_while_the_kernels_compile_the_first_time(tmp_path, capsys, monkeypatch):
    import numba

    import sim.cli
    import sim.kernels._jit  # noqa: F401 - the cache folder of this version
    from sim.config import scene_from_dict
    from sim.presets import preset_data

    scene = scene_from_dict(preset_data("base"))
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "empty"))
    assert sim.cli._first_compilation(scene) == tmp_path / "empty"
    cached = tmp_path / "cache" / "kernels_x" / "advance.advance-139.py311.nbi"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"")
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "cache"))
    assert sim.cli._first_compilation(scene) is None
    monkeypatch.undo()
    # the real cache, once an engine has run: the name looked for is the run loop's
    from sim_scenes import small_scene_data

    from sim.engine import Engine

    Engine(scene_from_dict(small_scene_data())).advance(1)
    assert sim.cli._first_compilation(scene) is None
    monkeypatch.setattr(sim.cli, "_first_compilation", lambda scene: tmp_path / "empty")
    assert main(["--out", str(tmp_path / "c.nc"), *[a for a in SMALL if a != "--quiet"]]) == 0
    first = capsys.readouterr().err.splitlines()[0]
    assert first == (f"sim-run: compiling the kernels (once for this version and machine, "
                     f"about a minute; cached in {tmp_path / 'empty'})")
