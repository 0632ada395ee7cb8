"""Small scenes for the simulator tests: seconds, not minutes."""

from __future__ import annotations

import pytest

from sim.config import merge, scene_from_dict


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


@pytest.fixture
def small_scene():
    return scene_from_dict(small_scene_data())
