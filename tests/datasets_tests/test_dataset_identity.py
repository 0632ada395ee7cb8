"""Scene keys and trajectory keys: which runs may be averaged together, which are one."""

from __future__ import annotations

import json

import pytest
from runfile_factory import run_attrs, write_run

from datasets import identity, schema
from datasets.reader import open_runs

SCENE = {"name": "base", "seed": 1,
         "grains": {"n_small": 2000, "d_large": 2.0, "explicit": []},
         "contact": {"mu": 0.5, "rotation": True},
         "protocol": {"beta_deg": 20.0, "dt": 0.001, "steps": 200000, "settle_steps": 20000},
         "output": {"interval": 1000, "grain_fields": ["x", "y"]},
         "neighbor": {"skin": 0.3}, "parallel": {"threads": 1}}


def _with(path: str, value) -> dict:
    scene = json.loads(json.dumps(SCENE))
    section, key = path.split(".") if "." in path else (path, None)
    if key is None:
        scene[section] = value
    else:
        scene[section][key] = value
    return scene


@pytest.mark.parametrize("path, value", [
    ("seed", 2), ("name", "other"), ("protocol.steps", 10), ("output.interval", 7),
    ("output.grain_fields", []), ("neighbor.skin", 0.5), ("parallel.threads", 2),
    ("contact.precision", "mixed"), ("contact.precision", "double")])
def test_the_scene_key_ignores_what_is_not_physics(path, value):
    """(SCENE has no contact.precision, as a scene recorded before the key existed: its key
    is that of the same scene in either precision.)"""
    assert identity.scene_key(_with(path, value)) == identity.scene_key(SCENE)


@pytest.mark.parametrize("path, value", [
    ("protocol.beta_deg", 24.0), ("protocol.dt", 0.0015), ("protocol.settle_steps", 0),
    ("contact.rotation", False), ("grains.d_large", 3.0),
    ("grains.explicit", [{"x": 1.0, "y": 2.0}])])
def test_the_scene_key_follows_the_physics(path, value):
    assert identity.scene_key(_with(path, value)) != identity.scene_key(SCENE)


def test_a_scene_under_an_older_key_name_has_the_same_key():
    # schema 1.0 called the base's spacing ratio chute.base_spacing
    new = _with("chute", {"base_spacing_ratio": 1.2, "length": 75.0})
    old = _with("chute", {"base_spacing": 1.2, "length": 75.0})
    assert identity.scene_key(old) == identity.scene_key(new)
    assert identity.scene_key(old) != identity.scene_key(
        _with("chute", {"base_spacing_ratio": 1.3, "length": 75.0}))
    assert schema.current_scene(old)["chute"] == {"base_spacing_ratio": 1.2, "length": 75.0}
    assert old["chute"] == {"base_spacing": 1.2, "length": 75.0}  # not changed in place


def test_older_attribute_names_are_read_under_the_current_ones():
    old = {"base_spacing": 0.7, "param_chute_base_spacing": 1.1, "dt": 0.001}
    assert schema.current_attrs(old) == {"base_pitch": 0.7,
                                         "param_chute_base_spacing_ratio": 1.1, "dt": 0.001}
    assert identity.scene_parameters(old) == {"chute.base_spacing_ratio": 1.1}
    assert "base_spacing" in schema.required_attrs((1, 0))
    assert "base_pitch" in schema.required_attrs((1, 1))
    assert "base_spacing" not in schema.required_attrs((1, 1))


def test_the_key_of_json_text_is_the_key_of_the_scene():
    assert identity.scene_key(json.dumps(SCENE)) == identity.scene_key(SCENE)
    assert len(identity.scene_key(SCENE)) == identity.KEY_LENGTH


def test_trajectory_keys_name_one_realisation():
    key = identity.scene_key(SCENE)
    by_seed = identity.run_identity({"scene_json": json.dumps(SCENE), "seed": 1})
    assert by_seed["trajectory"] == f"{key}/seed=1" and by_seed["scene_key"] == key
    # a rerun of a parent's scene (no parent_time) is still a realisation of its seed
    rerun = identity.run_identity({"scene_key": key, "seed": 1, "parent_run_id": "p"})
    assert rerun["trajectory"] == f"{key}/seed=1" and rerun["parent_run_id"] == "p"
    # a run started from the parent's state is a realisation of that state
    started = identity.run_identity({"scene_key": key, "seed": 1, "parent_run_id": "p",
                                     "parent_time": 12.5})
    assert started["trajectory"] == f"{key}/from=p@12.5"


def test_differing_entries_name_what_separates_scenes():
    scenes = [SCENE, _with("contact.rotation", False), _with("seed", 9)]
    assert identity.differing_entries(scenes) == ["contact.rotation"]
    assert identity.differing_entries([SCENE, _with("grains.explicit", [{"x": 1}])]) == [
        "grains.explicit"]


def test_the_writer_stores_the_key_of_the_scene(tmp_path):
    path, _ = write_run(tmp_path / "a.nc")
    with open_runs(path) as ds:
        attrs = ds.attrs
    assert attrs["scene_key"] == identity.scene_key(run_attrs()["scene_json"])
    assert attrs["schema_version"] == schema.SCHEMA_VERSION


def test_scene_parameters_become_section_keys():
    params = identity.scene_parameters({"param_protocol_beta_deg": 20.0,
                                        "param_grains_d_small_min": 0.75,
                                        "param_contact_rotation": 1, "seed": 3})
    assert params == {"protocol.beta_deg": 20.0, "grains.d_small_min": 0.75,
                      "contact.rotation": 1}
