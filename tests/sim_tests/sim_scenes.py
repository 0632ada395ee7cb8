"""Small scenes for the simulator tests: seconds, not minutes.

A uniquely named module (not conftest): several test folders have a conftest.py, and
``from conftest import ...`` would pick whichever was imported first.
"""

from __future__ import annotations

from sim.config import merge


def small_scene_data(**sections) -> dict:
    """About 200 grains in a chute 20 long, short settle and run, records every 100 steps."""
    base = {
        "name": "small",
        "seed": 3,
        "grains": {"n_small": 200, "n_large": 4},
        "chute": {"length": 20.0, "height": 40.0},
        "protocol": {"settle_steps": 1000, "steps": 1000},
        "output": {"interval": 100},
    }
    return merge(base, sections)


def free_grains_data(grains: list[dict], **chute) -> dict:
    """Explicit grains (dicts of x, y, vx, ...) with no gravity, no base, no top wall
    unless asked, and no re-sorting: a few grains whose moves the test sets."""
    return small_scene_data(grains={"explicit": grains},
                            chute={"base": False, "top_wall": False, **chute},
                            protocol={"gravity": False, "settle_steps": 0},
                            neighbor={"sort_interval": 0})
