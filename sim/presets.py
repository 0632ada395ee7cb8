"""Built-in scenes: one TOML file each in sim/scenes/, first comment line = description."""

from __future__ import annotations

from importlib import resources

from sim.config import ConfigError, load_scene_data


def _scene_dir():
    return resources.files("sim") / "scenes"


def list_presets() -> dict[str, str]:
    """Preset name -> one-line description."""
    out = {}
    for entry in sorted(_scene_dir().iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            lines = entry.read_text().splitlines()
            out[entry.name[:-5]] = lines[0].lstrip("# ").strip() if lines else ""
    return out


def preset_data(name: str) -> dict:
    """The plain scene data of a preset (ConfigError naming the choices if unknown)."""
    presets = list_presets()
    if name not in presets:
        raise ConfigError([f'unknown preset "{name}"; choose one of: {", ".join(presets)}'])
    with resources.as_file(_scene_dir() / f"{name}.toml") as path:
        return load_scene_data(path)
