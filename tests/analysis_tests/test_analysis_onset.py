"""The onset slope of each ingredient, and the layering of the pile, on synthetic runs with
planted answers: the large grains rise from a planted slope on, the density profile has a
planted layering."""

from __future__ import annotations

import dataclasses

import pytest

from analysis import onset
from analysis import synthetic as syn

BASE = dict(n_small=40, n_large=4, n_time=41, t_end=400.0, noise=0.05, grain_fields=(),
            layer_width=0.25, n_layer=130)
#: one ingredient at a time: (chute length, smallest small grain, D) -> (first slope that
#: rises, layering); the base case is the first
PLANTS = {(75.0, 1.0, 2.0): (24.0, 0.3), (150.0, 1.0, 2.0): (22.0, 0.2),
          (75.0, 0.75, 2.0): (None, 0.4), (75.0, 1.0, 3.0): (20.0, 0.0)}
BETAS = (20.0, 22.0, 24.0)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    runs = []
    for (length, dmin, d), (first, lay) in PLANTS.items():
        for beta in BETAS:
            rises = first is not None and beta >= first
            base = syn.SyntheticRun(**BASE, chute_length=length, d_small_min=dmin, d_large=d,
                                    beta_deg=beta, layering=lay,
                                    rise_rate=0.03 if rises else 0.0)
            runs += [dataclasses.replace(base, seed=s) for s in range(2)]
    return syn.write_runs(tmp_path_factory.mktemp("onset"), runs)


def _key(ing) -> tuple:
    return (ing.params.get("chute.length", 75.0), ing.params.get("d_small_min", 1.0),
            ing.params.get("d_large", 2.0))


def test_onset_table_finds_the_planted_onsets(opened, study):
    table = onset.onset_table(opened.runs(study), ignore=("synthetic",))
    assert table[0].name == "base case" and table[0].params == {}
    got = {_key(ing): ing for ing in table}
    assert set(got) == set(PLANTS)
    for key, (first, _) in PLANTS.items():
        assert got[key].onset == first, (key, got[key].onset_text)
    assert got[(75.0, 1.0, 2.0)].onset_text == "24 (not at 22)"
    assert got[(75.0, 0.75, 2.0)].onset_text == "> 24"
    assert got[(75.0, 1.0, 3.0)].onset_text == "≤ 20"
    assert got[(150.0, 1.0, 2.0)].name == "length = 150"
    p = got[(75.0, 1.0, 2.0)].at(24.0)
    assert p.n_runs == 2 and p.n_rose == 2 and p.rate == pytest.approx(0.03, rel=0.05)
    assert got[(75.0, 1.0, 2.0)].at(20.0).n_rose == 0


def test_layering_orders_as_planted(opened, study):
    table = onset.onset_table(opened.runs(study), ignore=("synthetic",))
    lay = {_key(ing): ing.at(20.0).layering for ing in table}
    assert sorted(lay, key=lay.get) == sorted(PLANTS, key=lambda k: PLANTS[k][1])
    assert lay[(75.0, 1.0, 3.0)] == pytest.approx(0.0, abs=0.01)


def test_follows_reports_the_rank_correlation(opened, study):
    table = onset.onset_table(opened.runs(study), ignore=("synthetic",))
    res = onset.follows(table, 20.0)
    assert res["n"] == 4
    assert res["onset"]["rho"] == pytest.approx(1.0)  # planted: more layering, later onset
