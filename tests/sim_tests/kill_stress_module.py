"""scripts/kill_stress.py (comparison of runs, the kill loop) loaded as a module, once,
for the restart and kill tests (a uniquely named helper, like sim_scenes.py)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_kill_stress():
    name = "chute_kill_stress"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / "kill_stress.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]
