"""Fixtures of the simulator tests; the scenes live in sim_scenes.py."""

from __future__ import annotations

import pytest
from sim_scenes import small_scene_data

from sim.config import scene_from_dict


@pytest.fixture
def small_scene():
    return scene_from_dict(small_scene_data())
