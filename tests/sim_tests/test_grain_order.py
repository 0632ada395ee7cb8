"""Cell-ordered storage: re-sorting the grains in memory changes nothing a user can see.

The engine permutes its per-grain arrays into neighbour-cell order every
``neighbor.sort_interval`` steps (sim.engine.Engine._sort_grains). A sorted run must follow
the unsorted one (only the summation order of the forces differs), write every per-grain
value in grain-id order, and resume from a checkpoint bit for bit.
"""

from __future__ import annotations

import numpy as np
import xarray as xr
from sim_scenes import small_scene_data

from sim.config import merge, scene_from_dict
from sim.engine import Engine
from sim.simulation import Simulation

FIELDS = ("x", "y", "vx", "vy", "omega", "image_x", "radius", "fx", "fy", "torque")


def _engine(sort_interval: int, **sections) -> Engine:
    data = merge(small_scene_data(**sections), {"neighbor": {"sort_interval": sort_interval}})
    return Engine(scene_from_dict(data))


def _by_id(eng: Engine, name: str) -> np.ndarray:
    return eng.in_grain_order(getattr(eng.state, name))


def test_a_sorted_run_follows_the_unsorted_one():
    sorted_, plain = _engine(50), _engine(0)
    for e in (sorted_, plain):
        e.advance(800)
        e.tilt()
        e.advance(300)
    order = sorted_.grain_order
    assert sorted(order) == list(range(sorted_.state.n_mobile))  # a permutation ...
    assert not np.array_equal(order, np.arange(order.size))      # ... that moved grains
    np.testing.assert_array_equal(plain.grain_order, np.arange(order.size))
    for name in FIELDS:  # rounding-level differences only, after 1100 steps of a dense pack
        np.testing.assert_allclose(_by_id(sorted_, name), _by_id(plain, name), rtol=0,
                                   atol=1e-7, err_msg=name)
    np.testing.assert_allclose(sorted_.unwrapped_x(), plain.unwrapped_x(), rtol=0, atol=1e-7)
    assert abs(sorted_.max_overlap() - plain.max_overlap()) < 1e-7
    # the per-grain constants behind the profiles (large-grain flag, area) moved along too
    got, want = sorted_.take_profiles(), plain.take_profiles()
    for name in ("count_layer", "count_large_layer", "area_fraction_layer", "vx_layer",
                 "omega_layer"):
        np.testing.assert_allclose(got[name], want[name], rtol=0, atol=1e-7, err_msg=name)
    assert np.nansum(want["count_large_layer"]) > 0


def test_sorting_brings_partners_close_in_memory():
    """The point of it: a pair's two grains sit near each other in the arrays."""
    sorted_, plain = _engine(100), _engine(0)
    for e in (sorted_, plain):
        e.advance(600)

    def median_gap(e):
        n = int(e._n_pairs[0])
        i, j = e._pair_i[:n].astype(np.int64), e._pair_j[:n].astype(np.int64)
        mobile = (i < e.state.n_mobile) & (j < e.state.n_mobile)
        return np.median(np.abs(i - j)[mobile])

    assert median_gap(sorted_) < 0.25 * median_gap(plain), (median_gap(sorted_), median_gap(plain))


def test_checkpoint_across_a_sort_resumes_bit_for_bit():
    a = _engine(40)
    a.advance(130)  # sorted at 0, 40, 80, 120
    arrays, scalars = a.checkpoint_state()
    b = _engine(40)
    b.restore_state(arrays, scalars)
    for e in (a, b):
        e.advance(95)  # crosses the sorts at 160 and 200
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a.state, name), getattr(b.state, name), name)
    np.testing.assert_array_equal(a.grain_order, b.grain_order)


def test_the_dataset_is_in_grain_id_order(tmp_path):
    """Every record and the static variables index grains by id, whatever the storage."""
    data = merge(small_scene_data(protocol={"settle_steps": 200, "steps": 600},
                                  output={"interval": 50}),
                 {"neighbor": {"sort_interval": 30}})
    scene = scene_from_dict(data)
    out = tmp_path / "sorted.nc"
    Simulation(scene, out).run()
    initial = Engine(scene)  # storage == grain ids before the first sort
    with xr.open_dataset(out) as ds:
        np.testing.assert_array_equal(ds["diameter"].values, 2 * initial.state.radius[:initial.state.n_mobile])
        np.testing.assert_array_equal(ds["species"].values, initial.species)
        # each grain's track is continuous from record to record (a mix-up would jump)
        step = np.abs(np.diff(ds["x"].values, axis=0)).max()
        assert step < 2.0, step
        assert ds["x"].shape[0] >= 12
