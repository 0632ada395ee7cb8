"""The row layout of the pair list (sim.kernels.rows), which the force loop reads.

Each listed pair sits in exactly one slot, in the row of one of its grains, with its
constants seen from that grain; the padding is inert; the forces it gives are those of a
plain loop over the pair list, to rounding.
"""

from __future__ import annotations

import math

import kernel_structs as ks
import numpy as np
import pytest
from sim_scenes import small_scene_data

from sim.config import scene_from_dict
from sim.engine import Engine
from sim.kernels.contact_lj import LJFrictional
from sim.kernels.layout import ROW_LANES
from sim.kernels.neighbors import build_pairs


def _flowing(rotation=True, **sections) -> Engine:
    eng = Engine(scene_from_dict(small_scene_data(contact={"rotation": rotation}, **sections)))
    eng.advance(800)
    eng.tilt()
    eng.advance(400)
    return eng


def _slots(eng: Engine):
    """(slot, lane grain, chunk) of every slot of the layout."""
    rows = eng._rows()
    out = []
    for c in range(rows.start.size - 1):
        for s in range(rows.start[c], rows.start[c + 1]):
            out.append((s, int(rows.grain[c * ROW_LANES + (s - rows.start[c]) % ROW_LANES]), c))
    return out


@pytest.mark.parametrize("sections", [{}, {"grains": {"n_large": 20, "d_large": 3.0},
                                           "chute": {"height": 80.0}}], ids=["base", "big"])
def test_every_pair_sits_once_in_the_row_of_one_of_its_grains(sections):
    eng = _flowing(**sections)
    rows, s_ = eng._rows(), eng.state
    n = int(eng._n_pairs[0])
    pi, pj = eng._pair_i[:n].astype(np.int64), eng._pair_j[:n].astype(np.int64)
    seen = np.zeros(n, int)
    order = {}
    for s, a, c in _slots(eng):
        if rows.rc2[s] == 0.0:  # padding: the lane's own grain, nothing to add
            assert rows.j[s] == a and rows.frac[s] == 0.0
            continue
        k = int(rows.pair[s])
        seen[k] += 1
        i, j = pi[k], pj[k]
        flip = bool(rows.flip[k])
        assert (a, rows.j[s]) == ((j, i) if flip else (i, j))
        assert rows.shift[s] == (-eng._pair_shift[k] if flip else eng._pair_shift[k])
        assert rows.rc2[s] == eng._pair_rc2[k] and rows.c[0, s] == eng._pair_law[0, k]
        assert rows.frac[s] == (1.0 - eng._pair_frac[k] if flip else eng._pair_frac[k])
        order.setdefault(a, []).append((s, k))
    np.testing.assert_array_equal(seen, 1)  # each pair exactly once
    for a, held in order.items():  # a row holds its pairs in list order, slot after slot
        assert a < s_.n_mobile  # a fixed base disk has no row
        slots, pairs = zip(*held)
        assert list(pairs) == sorted(pairs) and np.all(np.diff(slots) == ROW_LANES)
    lanes = rows.grain[:s_.n_mobile]
    np.testing.assert_array_equal(np.sort(lanes), np.arange(s_.n_mobile))  # a lane each


def test_chunks_are_as_long_as_their_longest_row_and_the_padding_is_small():
    eng = _flowing()
    rows, m = eng._rows(), eng.state.n_mobile
    n = int(eng._n_pairs[0])
    held = np.bincount([a for s, a, c in _slots(eng) if rows.rc2[s] > 0.0], minlength=m)
    for c in range(rows.start.size - 1):
        lanes = rows.grain[c * ROW_LANES: min((c + 1) * ROW_LANES, m)]
        assert rows.start[c + 1] - rows.start[c] == ROW_LANES * held[lanes].max()
    assert rows.start[-1] < 1.2 * n  # measured: 1.03 slots a pair in the developed base flow


def _pair_list_forces(eng: Engine):
    """The contact law of docs/model.md over the pair list, pair by pair in plain Python:
    an independent reference for the force loop."""
    g, law = eng._grains(), eng._law()
    rot = eng.rotating
    n = int(eng._n_pairs[0])
    f = np.zeros((3, g.x.size))
    for k in range(n):
        i, j = int(eng._pair_i[k]), int(eng._pair_j[k])
        dx = g.x[i] - g.x[j] + eng._pair_shift[k]
        dy = g.y[i] - g.y[j]
        r2 = dx * dx + dy * dy
        if r2 >= eng._pair_rc2[k]:
            continue
        r = math.sqrt(r2)
        nx, ny = dx / r, dy / r
        sr6 = (eng._pair_law[0, k] / r2) ** 3
        dvx, dvy = g.vdx[i] - g.vdx[j], g.vdy[i] - g.vdy[j]
        fn = 48.0 * sr6 * (sr6 - 0.5) / r - law.gamma_n * (dvx * nx + dvy * ny)
        ft = a_i = a_j = 0.0
        if rot:
            a_i = eng._pair_frac[k] * r
            a_j = r - a_i
            vs = -dvx * ny + dvy * nx - (a_i * g.wd[i] + a_j * g.wd[j])
            ft = math.copysign(min(law.mu * abs(fn), law.gamma_s * abs(vs)), -vs)
        fx, fy = fn * nx - ft * ny, fn * ny + ft * nx
        f[:, i] += (fx, fy, -a_i * ft)
        f[:, j] -= (fx, fy, a_j * ft)
    return f


@pytest.mark.parametrize("rotation", [True, False], ids=["frictional", "frictionless"])
def test_forces_of_the_layout_are_those_of_the_pair_list(rotation):
    eng = _flowing(rotation)
    assert eng._evaluate_forces() == -1
    want = _pair_list_forces(eng)
    s = eng.state
    got = [s.fx, s.fy] + ([s.torque] if rotation else [])
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
    assert np.count_nonzero(want[1]) > s.n_mobile / 2  # in contact: nonzero forces


def test_a_layout_larger_than_its_arrays_asks_for_a_larger_list():
    """The build stores nothing past the layout's arrays and returns a pair count above the
    list's capacity, so that the caller grows both (the engine sizes the layout from the
    list) and builds again."""
    rng = np.random.default_rng(3)
    n, n_mobile, period = 300, 280, 12.0
    x, y = rng.uniform(0, period, n), rng.uniform(0, 10, n)
    radius = rng.uniform(0.3, 0.6, n)
    cap = 5000
    law = LJFrictional(100.0, 100.0, 0.5)
    args = (ks.grains(x, y, radius, n_mobile), ks.pairs(cap))
    p = ks.params(period, 0.25, 0.6, radius.max())
    roomy = ks.rows(cap, n, n_mobile)
    found = build_pairs(law, *args, roomy, ks.cells(n, 999), p, np.zeros(1000, np.int64))
    assert 0 < found <= cap
    needed = int(roomy.start[-1])
    cramped = ks.rows(cap, n, n_mobile)
    cramped = cramped._replace(**{f: getattr(cramped, f)[..., :needed - 1]
                                  for f in ("j", "shift", "rc2", "frac", "c", "pair")})
    asked = build_pairs(law, *args, cramped, ks.cells(n, 999), p, np.zeros(1000, np.int64))
    assert asked > cap and asked >= needed


def test_an_engine_whose_layout_outgrows_its_arrays_grows_them_and_gives_the_same_run(
        monkeypatch):
    """The layout's arrays are sized from the pair list's; when a build finds them too
    small the engine grows the list (and with it the layout) and builds again."""
    from sim.kernels import rows as rows_layout

    want = _flowing()
    real = rows_layout.capacity
    calls = []

    def first_too_small(pair_capacity, n_mobile):
        calls.append(pair_capacity)
        return 16 if len(calls) == 1 else real(pair_capacity, n_mobile)

    monkeypatch.setattr(rows_layout, "capacity", first_too_small)
    got = _flowing()
    assert len(calls) >= 2 and got._rows().j.size > 16  # grown
    for name in ("x", "y", "vx", "vy", "omega"):
        np.testing.assert_array_equal(getattr(got.state, name), getattr(want.state, name))
