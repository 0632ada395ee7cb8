"""The claim rules on synthetic runs with planted answers: a planted effect is reproduced, a
planted absence is not, and a group of one run gives no verdict."""

from __future__ import annotations

import dataclasses

import pytest

from analysis import claims
from analysis import synthetic as syn

R, NR, INC = claims.REPRODUCED, claims.NOT_REPRODUCED, claims.INCONCLUSIVE

BASE = dict(n_small=40, n_large=4, n_layer=36, n_time=51, t_end=400.0, noise=0.05,
            surface=30.0, grain_fields=())
SEEDS = 2

#: Scenarios: name -> list of (parameters, seeds).
SCENARIOS = {
    # a beta sweep with every effect of Figs. 1-4, 12, 13 planted
    "beta_present": [(dict(beta_deg=b, alpha=a, shear_length=8.0, spin_base_peak=3.0,
                           spin_surface_peak=3.0), SEEDS)
                     for b, a in ((20.0, 0.1), (24.0, 0.8), (28.0, 1.2))],
    # ... and without them: slower for larger beta, steady (not sqrt) climbs, a linear
    # velocity profile, a constant spin
    "beta_absent": [(dict(beta_deg=b, rise_rate=r), SEEDS)
                    for b, r in ((20.0, 0.05), (24.0, 0.03), (28.0, 0.01))],
    # every beta reaches the surface, and only after a slow spin-up
    "beta_all_reach": [(dict(beta_deg=b, alpha=a, spinup_time=150.0), SEEDS)
                       for b, a in ((20.0, 1.0), (24.0, 1.2), (28.0, 1.4))],
    "base_present": [(dict(alpha=1.0), SEEDS)],
    "base_absent": [(dict(alpha=0.05, surface=19.0), SEEDS)],
    "snapshots_present": [(dict(beta_deg=17.0, alpha=1.0, h0=1.5), SEEDS)],
    "snapshots_absent": [(dict(beta_deg=17.0, alpha=0.02, h0=1.5), SEEDS)],
    "rotation_present": [(dict(rise_rate=0.03), SEEDS),
                         (dict(rise_rate=0.08, rotation=False, speed=6.0), SEEDS)],
    "rotation_absent": [(dict(rise_rate=0.08), SEEDS),
                        (dict(rise_rate=0.03, rotation=False, speed=2.0), SEEDS)],
    # the heights do not move during the spin-up: the same with and without rotation, or
    # one diameter apart
    "overlap_present": [(dict(rise_rate=0.0, noise=0.02), SEEDS),
                        (dict(rise_rate=0.0, noise=0.02, rotation=False, speed=6.0), SEEDS)],
    "overlap_absent": [(dict(rise_rate=0.0, noise=0.02), SEEDS),
                       (dict(rise_rate=0.0, noise=0.02, rotation=False, speed=6.0, h0=9.0),
                        SEEDS)],
    "poly_present": [(dict(alpha=0.3), SEEDS),
                     (dict(alpha=0.5, d_small_min=0.75, surface=27.0), SEEDS)],
    "poly_absent": [(dict(alpha=0.3), SEEDS),
                    (dict(alpha=0.2, d_small_min=0.75, surface=31.0), SEEDS)],
    "single_present": [(dict(n_large=1, d_large=d, rise_rate=r, h0=3.0, noise=0.3), SEEDS)
                       for d, r in ((2.0, 0.0), (3.0, 0.03), (4.0, 0.05))],
    "single_absent": [(dict(n_large=1, d_large=d, rise_rate=r, h0=3.0, noise=0.3), SEEDS)
                      for d, r in ((2.0, 0.05), (3.0, 0.03), (4.0, 0.01))],
}


@pytest.fixture(scope="module")
def scenario_files(tmp_path_factory):
    """Write each scenario once (its own folder); `one_seed` picks the first run of each
    group."""
    written = {}

    def get(name: str, one_seed: bool = False):
        if name not in written:
            runs = []
            for params, seeds in SCENARIOS[name]:
                base = syn.SyntheticRun(**{**BASE, **params})
                runs += [dataclasses.replace(base, seed=s) for s in range(seeds)]
            written[name] = syn.write_runs(tmp_path_factory.mktemp(name), runs)
        return written[name][::SEEDS] if one_seed else written[name]

    return get


@pytest.fixture
def scenario(scenario_files, opened):
    def open_(name: str, one_seed: bool = False):
        return opened.runs(scenario_files(name, one_seed))
    return open_


def _check(claim: claims.Claim, expected: str):
    assert claim.verdict == expected, (claim.key, claim.verdict, claim.measured)
    assert claim.rule and claim.claim and claim.figures
    assert any(ch.isdigit() for ch in claim.measured), claim.measured


BETA_SWEEP = [claims.rise_to_surface, claims.smallest_unfinished, claims.faster_for_larger,
              claims.saturates_first, claims.sqrt_law, claims.velocity_profile_shape,
              claims.spin_profile_shape]


@pytest.mark.parametrize("func", BETA_SWEEP, ids=lambda f: f.__name__)
def test_beta_sweep_claims_reproduced_where_planted(scenario, func):
    _check(func(scenario("beta_present")), R)


@pytest.mark.parametrize("func,name", [
    (claims.rise_to_surface, "beta_absent"), (claims.faster_for_larger, "beta_absent"),
    (claims.sqrt_law, "beta_absent"), (claims.velocity_profile_shape, "beta_absent"),
    (claims.spin_profile_shape, "beta_absent"), (claims.smallest_unfinished, "beta_all_reach"),
    (claims.saturates_first, "beta_all_reach")], ids=lambda v: getattr(v, "__name__", v))
def test_beta_sweep_claims_not_reproduced_where_absent(scenario, func, name):
    _check(func(scenario(name)), NR)


@pytest.mark.parametrize("func", BETA_SWEEP, ids=lambda f: f.__name__)
def test_beta_sweep_claims_need_two_runs_a_group(scenario, func):
    assert func(scenario("beta_present", one_seed=True)).verdict == INC


def test_smallest_unfinished_is_inconclusive_when_the_larger_slopes_do_not_finish(scenario):
    # beta_absent: only the smallest beta reaches the surface
    assert claims.smallest_unfinished(scenario("beta_absent")).verdict == INC


@pytest.mark.parametrize("func", [claims.layer_height, claims.lowest_reaches_top],
                         ids=lambda f: f.__name__)
def test_base_slope_claims(scenario, func):
    _check(func(scenario("base_present")), R)
    _check(func(scenario("base_absent")), NR)
    assert func(scenario("base_present", one_seed=True)).verdict == INC


def test_layer_height_measures_the_planted_surface(scenario):
    c = claims.layer_height(scenario("base_absent"))
    assert c.numbers["surface"] == pytest.approx(19.0)


def test_snapshot_claim(scenario):
    _check(claims.snapshots_rise(scenario("snapshots_present")), R)
    _check(claims.snapshots_rise(scenario("snapshots_absent")), NR)
    assert claims.snapshots_rise(scenario("snapshots_present", one_seed=True)).verdict == INC


@pytest.mark.parametrize("func", [claims.norotation_completes, claims.norotation_faster_rise,
                                  claims.norotation_faster_flow], ids=lambda f: f.__name__)
def test_rotation_claims(scenario, func):
    _check(func(scenario("rotation_present")), R)
    _check(func(scenario("rotation_absent")), NR)
    assert func(scenario("rotation_present", one_seed=True)).verdict == INC


def test_norotation_flow_ratio(scenario):
    c = claims.norotation_faster_flow(scenario("rotation_present"))
    assert c.numbers["ratio"] == pytest.approx(2.0, rel=0.02)


def test_fig9_overlap(scenario):
    _check(claims.fig9_overlap(scenario("overlap_present")), R)
    c = claims.fig9_overlap(scenario("overlap_absent"))
    _check(c, NR)
    assert not any(c.numbers["agree"])  # the planted offset of one diameter, at every level
    assert claims.fig9_overlap(scenario("overlap_present", one_seed=True)).verdict == INC


@pytest.mark.parametrize("func", [claims.polydisperse_faster,
                                  claims.polydisperse_lower_surface], ids=lambda f: f.__name__)
def test_polydisperse_claims(scenario, func):
    _check(func(scenario("poly_present")), R)
    _check(func(scenario("poly_absent")), NR)
    assert func(scenario("poly_present", one_seed=True)).verdict == INC


@pytest.mark.parametrize("func", [claims.single_grain_steady, claims.single_grain_faster],
                         ids=lambda f: f.__name__)
def test_single_grain_claims(scenario, func):
    _check(func(scenario("single_present")), R)
    _check(func(scenario("single_absent")), NR)
    assert func(scenario("single_present", one_seed=True)).verdict == INC


def test_single_grain_first_steady_size(scenario):
    c = claims.single_grain_steady(scenario("single_present"))
    assert c.numbers["first_steady"] == 3.0


def test_rates_follow_the_plants(scenario):
    c = claims.faster_for_larger(scenario("beta_absent"))
    for beta, rate in (("20.0", 0.05), ("24.0", 0.03), ("28.0", 0.01)):
        assert c.numbers["rate"][beta] == pytest.approx(rate, rel=0.05)


def test_claims_serialise(scenario):
    import json

    c = claims.faster_for_larger(scenario("beta_present"))
    assert json.loads(json.dumps(c.to_json()))["verdict"] == R
