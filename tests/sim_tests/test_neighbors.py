"""The cell-list pair list equals the O(n^2) definition, across the periodic edge too."""

from __future__ import annotations

import kernel_structs as ks
import numpy as np
import pytest
from sim_scenes import free_grains_data, small_scene_data

from sim.config import scene_from_dict
from sim.engine import Engine
from sim.kernels.contact_lj import LJFrictional
from sim.kernels.neighbors import brute_force_pairs, build_pairs


def _as_set(pi, pj, n):
    return {(int(min(a, b)), int(max(a, b))) for a, b in zip(pi[:n], pj[:n])}


def _engine_pairs(eng: Engine):
    n = int(eng._n_pairs[0])
    return _as_set(eng._pair_i, eng._pair_j, n)


def _brute(eng: Engine):
    s = eng.state
    return set(brute_force_pairs(s.x, s.y, s.radius, s.n_mobile, eng.scene.chute.length,
                                 eng.scene.neighbor.skin))


def _contacts(eng: Engine):
    """Pairs touching now: the list must hold every one of them at every step."""
    s = eng.state
    return set(brute_force_pairs(s.x, s.y, s.radius, s.n_mobile, eng.scene.chute.length, 0.0))


def _bands_of_the_build(eng: Engine):
    """The rebuild band of each mobile grain's height at the last build, by the definition
    (the drift reads the stored eng._band_ref instead)."""
    top = eng._band_range.shape[0] - 1
    return np.clip((eng._y_ref * eng._inv_band_h).astype(np.int64), 0, top)


def _check_band_order(eng: Engine):
    """Each grain block's grains in band order (stable), as the plain drift reads them."""
    from sim.kernels.layout import GRAIN_BLOCK

    m, start = eng.state.n_mobile, eng._band_start
    assert start.shape[0] == -(-m // GRAIN_BLOCK)
    for blk in range(start.shape[0]):
        a0, a1 = blk * GRAIN_BLOCK, min((blk + 1) * GRAIN_BLOCK, m)
        bands = eng._band_ref[a0:a1]
        order = a0 + np.argsort(bands, kind="stable")
        np.testing.assert_array_equal(eng._band_grain[a0:a1], order)
        np.testing.assert_array_equal(eng._band_x_ref[a0:a1], eng._x_ref[order])
        np.testing.assert_array_equal(eng._band_y_ref[a0:a1], eng._y_ref[order])
        counts = np.bincount(bands, minlength=start.shape[1] - 1)
        np.testing.assert_array_equal(start[blk], a0 + np.concatenate([[0], np.cumsum(counts)]))


def test_list_between_rebuilds_holds_every_contact_in_a_sheared_flow():
    """The midrange rebuild criterion never lets a contact go unlisted."""
    eng = Engine(scene_from_dict(small_scene_data(protocol={"beta_deg": 25.0})))
    eng.advance(1000)
    eng.tilt()
    rebuilds = eng.rebuilds
    for _ in range(60):
        eng.advance(7)
        assert _contacts(eng) <= _engine_pairs(eng)
    assert eng.rebuilds > rebuilds  # the list was rebuilt along the way


@pytest.mark.parametrize("sections", [
    {"protocol": {"beta_deg": 35.0}},                                   # strong shear
    {"grains": {"n_large": 10, "d_large": 3.0}, "chute": {"height": 80.0}},  # wide stencil
    {"grains": {"d_small_min": 0.5}, "protocol": {"dt": 5e-4}},           # polydisperse
    {"chute": {"base": False}, "protocol": {"gravity": True}},           # falling below y = 0
    {"parallel": {"threads": 2}, "protocol": {"beta_deg": 35.0}},
], ids=["shear", "big-D3", "polydisperse", "no-base", "threads"])
def test_local_rebuild_criterion_never_misses_a_contact(sections):
    """The height-band criterion (neighbor.rebuild_criterion = "local"), step by step: every
    pair in contact is listed, in flows that stretch it."""
    eng = Engine(scene_from_dict(small_scene_data(**sections), validate=False))
    assert eng.scene.neighbor.rebuild_criterion == "local" and eng._band_range.shape[0] > 3
    eng.advance(600)
    eng.tilt()
    rebuilds, sorts = eng.rebuilds, eng.step // eng.scene.neighbor.sort_interval
    for _ in range(300):
        eng.advance(3)
        assert _contacts(eng) <= _engine_pairs(eng)
        np.testing.assert_array_equal(eng._band_ref, _bands_of_the_build(eng))
        _check_band_order(eng)
    assert eng.rebuilds > rebuilds  # the criterion was exercised, not just the first list
    assert eng.step // eng.scene.neighbor.sort_interval > sorts  # and a re-sort of the grains
    if not eng.scene.chute.base:  # the grains fell below the bands' origin
        assert eng.state.y[: eng.state.n_mobile].min() < 0.0


def test_a_block_falling_onto_a_resting_layer_is_caught_by_the_band_unions():
    """Each band alone never spreads (both layers move rigidly); only the union of the two
    bands sees the layers close in, and it must trigger the rebuild before they touch."""
    rest = [dict(x=0.5 + 1.25 * k, y=2.0) for k in range(16)]
    fall = [dict(x=1.1 + 1.25 * k, y=3.5, vy=-1.0) for k in range(16)]
    data = small_scene_data(grains={"explicit": rest + fall},
                            chute={"base": False, "top_wall": False},
                            protocol={"gravity": False, "settle_steps": 0},
                            contact={"gamma_n": 0.0, "mu": 0.0})
    eng = Engine(scene_from_dict(data))
    assert not _contacts(eng) and not _engine_pairs(eng) & {(i, 16 + i) for i in range(16)}
    touched = False
    for _ in range(200):
        eng.advance(5)
        contacts = _contacts(eng)
        assert contacts <= _engine_pairs(eng)
        touched |= any(i < 16 <= j for i, j in contacts)
    assert touched, "the layers never met: the test tested nothing"


def _windows_half_range(band_range, has_fixed, window):
    """The rebuild criterion's half range by its definition: the largest of the displacement
    boxes of every `window` consecutive non-empty bands (the base disks' 0 in band 0)."""
    boxes = []
    for b, (lo_x, hi_x, lo_y, hi_y) in enumerate(band_range):
        if b == 0 and has_fixed:
            lo_x, hi_x, lo_y, hi_y = min(lo_x, 0), max(hi_x, 0), min(lo_y, 0), max(hi_y, 0)
        if lo_x <= hi_x:
            boxes.append((lo_x, hi_x, lo_y, hi_y))
    best = (0.0, 0.0)
    for k in range(len(boxes)):
        win = boxes[max(0, k - window + 1):k + 1]
        hx = 0.5 * (max(b[1] for b in win) - min(b[0] for b in win))
        hy = 0.5 * (max(b[3] for b in win) - min(b[2] for b in win))
        if hx * hx + hy * hy > best[0] ** 2 + best[1] ** 2:
            best = (hx, hy)
    return best


@pytest.mark.parametrize("has_fixed", [False, True])
@pytest.mark.parametrize("seed", range(6))
def test_rebuild_range_is_the_worst_window_of_non_empty_bands(seed, has_fixed):
    """`rebuild_range` against its definition, on random ranges with empty bands between
    (which a window skips) and bands whose displacements all lie on one side of 0."""
    from sim.kernels.integrate import BAND_WINDOW, rebuild_range

    rng = np.random.default_rng(seed)
    n = 30
    lo = rng.normal(size=(n, 2)) * rng.uniform(0.1, 3.0)
    band_range = np.empty((n, 4))
    band_range[:, 0], band_range[:, 2] = lo[:, 0], lo[:, 1]
    band_range[:, 1] = lo[:, 0] + rng.exponential(0.2, n)
    band_range[:, 3] = lo[:, 1] + rng.exponential(0.2, n)
    empty = rng.random(n) < 0.4
    band_range[empty] = (np.inf, -np.inf, np.inf, -np.inf)
    got = np.zeros(2)
    rebuild_range(band_range, has_fixed, got)
    want = _windows_half_range(band_range, has_fixed, BAND_WINDOW)
    np.testing.assert_array_equal(got, want)
    assert BAND_WINDOW >= 2 and got[0] > 0  # not vacuous: windows span several bands
    two = _windows_half_range(band_range, has_fixed, 2)
    assert got[0] ** 2 + got[1] ** 2 >= two[0] ** 2 + two[1] ** 2


def _true_half_range(eng: Engine, window: int) -> float:
    """The rebuild criterion's half range now, by the definition, from the positions."""
    s, m, L = eng.state, eng.state.n_mobile, eng.scene.chute.length
    dx = s.x[:m] + s.image_x[:m] * L - eng._x_ref
    dy = s.y[:m] - eng._y_ref
    bands = np.full((eng._band_range.shape[0], 4), [np.inf, -np.inf, np.inf, -np.inf])
    for b in np.unique(eng._band_ref):
        sel = eng._band_ref == b
        bands[b] = dx[sel].min(), dx[sel].max(), dy[sel].min(), dy[sel].max()
    return float(np.hypot(*_windows_half_range(bands, s.n > m, window)))


def _free_grains(grains, **chute):
    return Engine(scene_from_dict(free_grains_data(grains, **chute)))


def test_the_bound_holds_when_the_fastest_grains_along_x_and_y_differ():
    """Four grains of one band moving +x, -x, +y and -y: the half range grows by
    sqrt(2) |v| dt a step, more than the largest step; the bound must grow as fast, and the
    list is rebuilt before the half range passes skin / 2."""
    from sim.kernels.integrate import BAND_WINDOW

    eng = _free_grains([dict(x=2.0, y=10.0, vx=1.0), dict(x=7.0, y=10.0, vx=-1.0),
                        dict(x=12.0, y=10.0, vy=1.0), dict(x=17.0, y=10.0, vy=-1.0)])
    half_skin = 0.5 * eng.scene.neighbor.skin
    for _ in range(400):
        eng.advance(1)
        true = _true_half_range(eng, BAND_WINDOW)
        assert true <= eng._disp_bound[0] * (1 + 1e-12) + 1e-15
        assert true <= half_skin
    assert eng.rebuilds > 3


def test_a_grain_starting_above_the_top_wall_is_reflected_and_its_contact_listed():
    """A grain whose centre starts above its ceiling (top - R) is moved back below it by
    more than its step; the bound must count that move, so the contact it makes is listed.
    (A scene cannot start a grain there, `sim.config`; a state can, e.g. one restored from
    another program's output: the kernels' defence is tested.)"""
    eng = _free_grains([dict(x=5.0, y=39.5), dict(x=5.0, y=38.2), dict(x=12.0, y=2.0)],
                       top_wall=True, height=40.0)
    eng.state.y[eng.grain_order.tolist().index(0)] = 40.0
    eng._rebuild()
    eng._evaluate_forces()
    for _ in range(20):
        eng.advance(1)
        assert _contacts(eng) <= _engine_pairs(eng)
    assert (0, 1) in _contacts(eng) or eng.state.vy[0] < 0 < eng.state.vy[1]


@pytest.mark.parametrize("sections", [{}, {"parallel": {"threads": 2}},
                                      {"neighbor": {"rebuild_criterion": "global"}}],
                         ids=["serial", "threads", "global"])
def test_the_bound_of_the_half_range_holds_at_every_step(sections):
    """The displacement ranges are taken only on steps where the bound (the last half range
    taken plus the largest steps since) reaches skin / 2: at every step the true half range
    (computed here from the positions, by the definition) is at most the bound, and below the
    limit whenever the list was not rebuilt; and the ranges were skipped on some steps and
    taken on others."""
    from sim.kernels.integrate import BAND_WINDOW

    eng = Engine(scene_from_dict(small_scene_data(protocol={"beta_deg": 30.0}, **sections)))
    eng.advance(600)
    eng.tilt()
    eng.advance(200)
    half_skin = 0.5 * eng.scene.neighbor.skin
    window = BAND_WINDOW if eng.scene.neighbor.rebuild_criterion == "local" else 1
    taken = skipped = rebuilt = 0
    for _ in range(400):
        r0 = eng.rebuilds
        eng.advance(1)  # one drift, then the forces and the closing kick
        true = _true_half_range(eng, window)
        assert true <= eng._disp_bound[0] * (1 + 1e-12) + 1e-15
        assert true <= half_skin  # (after a rebuild: 0, or one drift after a re-sort's)
        rebuilt += eng.rebuilds > r0
        if eng._disp_bound[0] == np.hypot(*eng._disp_range) and eng.rebuilds == r0:
            taken += 1
        else:
            skipped += 1
    assert rebuilt > 3 and taken > 3 and skipped > 3, (rebuilt, taken, skipped)


def test_the_bands_are_the_largest_contact_distance_and_two_skins_over_the_window():
    """The proof of `rebuild_range` needs BAND_WINDOW - 1 bands to span rc_max + 2 skin."""
    from sim.kernels.integrate import BAND_WINDOW

    eng = Engine(scene_from_dict(small_scene_data(grains={"n_large": 10, "d_large": 3.0},
                                                  chute={"height": 80.0})))
    rc_max = 2 * eng.state.radius.max()
    h = 1.0 / eng._inv_band_h
    assert h == pytest.approx((rc_max + 2 * eng.scene.neighbor.skin) / (BAND_WINDOW - 1))


def test_local_criterion_rebuilds_less_often_than_the_global_one():
    counts = {}
    for criterion in ("local", "global"):
        eng = Engine(scene_from_dict(small_scene_data(
            protocol={"beta_deg": 25.0}, neighbor={"rebuild_criterion": criterion})))
        eng.advance(1000)
        eng.tilt()
        eng.advance(1000)
        r0 = eng.rebuilds
        eng.advance(2000)
        counts[criterion] = eng.rebuilds - r0
    assert counts["local"] < 0.8 * counts["global"], counts


@pytest.mark.parametrize("length", [20.0, 23.7])  # an awkward length: cells do not divide it
def test_pair_list_equals_brute_force_after_flow(length):
    eng = Engine(scene_from_dict(small_scene_data(chute={"length": length})))
    eng.advance(1500)
    eng.tilt()
    eng.advance(700)
    eng._rebuild()
    pairs = _engine_pairs(eng)
    assert pairs == _brute(eng)
    # the periodic edge is really exercised: some pairs straddle it
    s = eng.state
    straddle = [(i, j) for i, j in pairs if abs(s.x[i] - s.x[j]) > length / 2]
    assert straddle


def test_pairs_across_the_periodic_edge_explicit():
    # two grains 1.1 apart (centres) across x = 0, within the skin; one far away
    grains = [{"x": 0.1, "y": 5.0, "diameter": 1.0}, {"x": 19.0, "y": 5.0, "diameter": 1.0},
              {"x": 10.0, "y": 5.0, "diameter": 2.0}]
    scene = scene_from_dict({"grains": {"explicit": grains},
                             "chute": {"length": 20.0, "height": 20.0, "base": False},
                             "protocol": {"gravity": False, "settle_steps": 0}})
    eng = Engine(scene)
    assert _engine_pairs(eng) == {(0, 1)} == _brute(eng)


@pytest.mark.parametrize("threads", [1, 2])
def test_overflow_grows_the_buffer_and_resumes_the_same_trajectory(threads):
    """A pair buffer that overflows inside the kernel (serial or parallel) is grown and the
    interrupted step resumes at its rebuild: the trajectory is bit-identical to one that
    never overflowed. (No re-sorting: its rebuild, outside the kernel, would grow it.)"""
    data = small_scene_data(neighbor={"sort_interval": 0}, parallel={"threads": threads})
    eng = Engine(scene_from_dict(data))
    ref = Engine(scene_from_dict(data))
    eng.advance(1000)
    ref.advance(1000)
    n = int(eng._n_pairs[0])
    eng._pair_i = eng._pair_i[:n].copy()  # full to the brim: the next larger list overflows
    eng._pair_j = eng._pair_j[:n].copy()
    for _ in range(40):
        eng.advance(50)
        ref.advance(50)
        if eng._pair_i.size > n:
            break
    assert eng._pair_i.size > n, "no overflow happened: the test did not test anything"
    eng.advance(100)
    ref.advance(100)
    np.testing.assert_array_equal(eng.state.x, ref.state.x)
    np.testing.assert_array_equal(eng.state.vy, ref.state.vy)
    assert _contacts(eng) <= _engine_pairs(eng)


@pytest.mark.parametrize("room", [0, 1, 37])
def test_a_search_region_too_small_counts_every_pair_and_writes_only_its_slots(room):
    """Every candidate is written to the next slot of the region (the search has no branch
    on the distance): a region with fewer slots than pairs gets the full count (the caller
    grows the arrays and searches again), the first pairs of the full list in all its
    slots but the last (scratch once the region is full), and nothing written outside it,
    even with no slot at all."""
    from sim.kernels.neighbors import search_columns, sort_into_cells

    eng = Engine(scene_from_dict(small_scene_data(neighbor={"sort_interval": 0})))
    eng.advance(300)
    law, g, pairs, cells, p = eng._law(), eng._grains(), eng._pairs(), eng._cells(), eng._params()
    n = build_pairs(law, g, pairs, eng._rows(), cells, p, eng._split().col_pair)
    full = [a[:n].copy() for a in (pairs.i, pairs.j, pairs.shift, pairs.rc2)]
    grid = sort_into_cells(g, cells, p)
    out0 = 5
    for a in (pairs.i, pairs.j):
        a[:] = 7777
    col_pair = np.zeros(grid[0] + 1, np.int64)
    found = search_columns(law, 0, grid[0], out0, room, g, pairs, cells, p, grid, col_pair)
    assert found == n > room
    for a, ref in zip((pairs.i, pairs.j, pairs.shift, pairs.rc2), full):
        kept = max(room - 1, 0)
        np.testing.assert_array_equal(a[out0:out0 + kept], ref[:kept])
    for a in (pairs.i, pairs.j):
        assert (a[:out0] == 7777).all() and (a[out0 + room:] == 7777).all()


@pytest.mark.parametrize("small_radius", [1.2, 0.6, 0.3])  # one class; two classes
def test_build_pairs_on_random_points_with_many_sizes(small_radius):
    rng = np.random.default_rng(5)
    n = 400
    period = 17.3
    x = rng.uniform(0, period, n)
    y = rng.uniform(-3, 12, n)
    radius = rng.uniform(0.1, 1.2, n)
    n_mobile = 350  # the last 50 act as fixed disks: their mutual pairs are not listed
    skin = 0.25
    cap = 20000
    x_given = x.copy()
    x[:10] += period * np.arange(-5, 5)  # unwrapped positions: the build wraps them
    image = np.zeros(n, np.int64)
    found = ks.pairs(cap, index=np.int64)
    col_pair = np.zeros(2000, np.int64)
    got = build_pairs(LJFrictional(100.0, 100.0, 0.5),
                      ks.grains(x, y, radius, n_mobile, image_x=image), found,
                      ks.rows(cap, n, n_mobile), ks.cells(n, 1999),
                      ks.params(period, skin, small_radius, radius.max()), col_pair)
    np.testing.assert_allclose(x + image * period, x_given + (x_given * 0 + period)
                               * np.r_[np.arange(-5, 5), np.zeros(n - 10)], rtol=1e-13)
    assert np.all((x >= 0) & (x < period))
    x = x_given
    want = set(brute_force_pairs(x, y, radius, n_mobile, period, skin))
    assert got == len(want)
    assert _as_set(found.i, found.j, got) == want
    # the per-pair constants of the force loop, and where each cell column's pairs start
    shift, rc2, sig2, frac = found.shift[:got], found.rc2[:got], found.c[0, :got], found.frac[:got]
    a, b = found.i[:got], found.j[:got]
    n_cols = int(round(period / (period / max(int(period / (2 * small_radius + skin)), 1))))
    assert col_pair[0] == 0 and col_pair[n_cols] == got and np.all(np.diff(col_pair[:n_cols + 1]) >= 0)
    dx = x[a] - x[b] + shift
    np.testing.assert_allclose(dx, dx - period * np.round(dx / period), atol=1e-12)
    assert np.all(np.abs(dx) <= period / 2)
    np.testing.assert_allclose(rc2, (radius[a] + radius[b]) ** 2, rtol=1e-14)
    np.testing.assert_allclose(sig2, (2 ** (-1 / 6) * (radius[a] + radius[b])) ** 2, rtol=1e-14)
    np.testing.assert_allclose(frac, radius[a] / (radius[a] + radius[b]), rtol=1e-14)
