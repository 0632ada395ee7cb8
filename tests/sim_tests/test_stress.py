"""Layer stresses and base traction (output.stress): exact identities of one sample, the
momentum balance of a static tilted pile, and what a scene without stresses leaves out.

The identity behind the contact part: the force that the grains below a horizontal plane at
height Y exert on those above it is the sum of the contact forces on the grains whose
centre lies above Y (the forces among those cancel). Averaged over the heights Y of a
layer, that method-of-planes traction must equal the layer's pair-virial stress with every
branch vector split over the layers it crosses; it is computed here from the per-grain
forces alone, without the pair list.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from sim_scenes import small_scene_data

from sim.config import scene_from_dict
from datasets import schema
from sim.engine import Engine
from sim.kernels.stress import (C_YX, C_YY, K_M, K_MVX, K_MVXVY, K_MVY, K_MVYVY,
                                N_STRESS_SUMS, sample_stress)


def _engine(beta: float, **output) -> Engine:
    scene = scene_from_dict(small_scene_data(
        output={"stress": True, "stress_stride": 10, **output},
        protocol={"beta_deg": beta, "settle_steps": 3000}))
    eng = Engine(scene)
    eng.accumulate_profiles = False  # as a run settles: no profiles, no stress samples
    eng.advance(3000)  # settle under vertical gravity
    eng.accumulate_profiles = True
    eng.set_gravity(tilted=True)
    return eng


def _one_sample(eng: Engine):
    """Forces at the current positions, then one stress sample of them."""
    eng._evaluate_forces()
    p = eng._params()
    sums = np.zeros((eng.n_layers, N_STRESS_SUMS))
    base = np.zeros(2)
    sample_stress(eng._law(), eng._grains(), eng._rows(), p, np.zeros_like(eng._bufs[0]),
                  sums, base, np.zeros(3))
    return p, sums, base


@pytest.fixture(scope="module")
def flowing():
    eng = _engine(24.0)
    eng.advance(2000)  # flowing, far from any equilibrium
    return eng


def test_contact_stress_is_the_layer_average_of_the_method_of_planes_traction(flowing):
    eng = flowing
    p, sums, _ = _one_sample(eng)
    s = eng.state
    h = eng.scene.output.layer_width
    lo = np.arange(eng.n_layers) * h
    # share of each layer's heights Y below each grain's centre (grains above Y)
    share = np.clip(s.y[:, None] - lo[None, :], 0.0, h)  # (grains incl. base disks, layers)
    planes_x = share.T @ s.fx  # integral over the layer of the traction, times L
    planes_y = share.T @ s.fy
    assert np.abs(planes_y).max() > 10.0  # a loaded pile, not an empty check
    np.testing.assert_allclose(sums[:, C_YX], planes_x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(sums[:, C_YY], planes_y, rtol=1e-9, atol=1e-9)


def test_kinetic_sums_use_the_full_step_velocity(flowing):
    """The sample sees v(t - dt/2); the kinetic sums use v(t), the closing kick's value."""
    eng = flowing
    p, sums, _ = _one_sample(eng)
    s = eng.state
    m = s.n_mobile
    v_x = s.vx[:m] + 0.5 * p.dt * (s.fx[:m] * s.inv_mass[:m] + p.gx)
    v_y = s.vy[:m] + 0.5 * p.dt * (s.fy[:m] * s.inv_mass[:m] + p.gy)
    layer = np.floor(s.y[:m] / eng.scene.output.layer_width).astype(int)
    mass = 1.0 / s.inv_mass[:m]
    for col, values in ((K_M, mass), (K_MVX, mass * v_x), (K_MVY, mass * v_y),
                        (K_MVYVY, mass * v_y * v_y), (K_MVXVY, mass * v_x * v_y)):
        expected = np.bincount(layer, weights=values, minlength=eng.n_layers)
        np.testing.assert_allclose(sums[:, col], expected, rtol=1e-10, atol=1e-10)
    assert sums[:, K_MVX].sum() > 10.0  # flowing downstream


def test_base_traction_is_the_force_on_the_base_disks(flowing):
    eng = flowing
    _, _, base = _one_sample(eng)
    s = eng.state
    np.testing.assert_allclose(base, [s.fx[s.n_mobile:].sum(), s.fy[s.n_mobile:].sum()],
                               rtol=1e-13)
    assert abs(base[1]) > 100.0


def test_steady_creeping_pile_carries_its_overburden():
    """At a small slope the pile creeps slowly and steadily (the transverse force is
    viscous below the Coulomb limit, so there is no static friction): steady and uniform
    along the chute, every layer carries the weight above it, sigma_yx = W sin(beta),
    -sigma_yy = W cos(beta), and the base the whole weight. W is taken from the grain
    centres (each grain's weight at its centre, as the samples count it), averaged over the
    layer's heights. Measured: within 0.5 % in every loaded layer and at the base."""
    beta = 10.0
    eng = _engine(beta)
    eng.advance(3000)  # relax after the tilt
    eng.take_stress()
    s, sc = eng.state, eng.scene
    m = s.n_mobile
    speed = s.vx[:m].mean()
    eng.advance(3000)
    st = eng.take_stress()
    assert st["stress_steps"] == 300
    h, L, g = sc.output.layer_width, sc.chute.length, sc.protocol.g
    assert 0.0 < speed < 1.0 and s.vx[:m].mean() == pytest.approx(speed, rel=0.1)  # steady
    lo = np.arange(eng.n_layers) * h
    share = np.clip(s.y[:m, None] - lo[None, :], 0.0, h) / h
    weight = share.T @ (s.mass[:m] * g) / L  # mean over the layer of the weight above
    b = math.radians(beta)
    loaded = weight > 0.2 * weight.max()
    assert loaded.sum() >= 5
    np.testing.assert_allclose(st["stress_yx_layer"][loaded], weight[loaded] * math.sin(b),
                               rtol=0.02, atol=0.02 * weight.max() * math.sin(b))
    np.testing.assert_allclose(-st["stress_yy_layer"][loaded], weight[loaded] * math.cos(b),
                               rtol=0.02, atol=0.01 * weight.max())
    total = s.mass[:m].sum() * g / L
    assert st["base_traction_x"] == pytest.approx(total * math.sin(b), rel=0.02)
    assert st["base_traction_y"] == pytest.approx(-total * math.cos(b), rel=0.02)
    # far above the pile: nothing
    assert np.all(st["stress_yy_layer"][-3:] == 0.0)


def test_a_scene_without_stress_samples_none():
    eng = Engine(scene_from_dict(small_scene_data()))
    assert not eng.samples_stress and eng._params().stress_stride == 0
    assert eng._stress_sums.size == 0
    eng.advance(200)
    assert eng._stress_steps[0] == 0


def test_take_stress_without_samples_is_nan_and_resets():
    eng = _engine(0.0)
    out = eng.take_stress()
    assert out["stress_steps"] == 0 and math.isnan(out["base_traction_y"])
    assert all(np.isnan(out[name]).all() for name in schema.STRESS_LAYER_VARIABLES)
    eng.advance(25)
    out = eng.take_stress()
    assert out["stress_steps"] == 2  # every 10th step of the run: steps 3010 and 3020
    assert eng._stress_steps[0] == 0


def test_a_run_with_output_stress_writes_valid_stress_variables(tmp_path):
    """sim-run with output.stress: the variables, their CF attributes and values in a file
    the validator accepts; the same scene without it has none of them."""
    from datasets import open_run
    from datasets.validate import problems
    from sim.cli import main
    small = ["--set", "grains.n_small=60", "--set", "grains.n_large=2", "--set",
             "chute.length=12", "--set", "chute.height=30", "--set",
             "protocol.settle_steps=500", "--steps", "400", "--set", "output.interval=200",
             "--quiet", "--set", "beta=10"]
    names = [v.name for v in schema.VARIABLES if v.when == schema.STRESS]
    with_stress, without = tmp_path / "s.nc", tmp_path / "n.nc"
    assert main(["--out", str(with_stress), *small, "--set", "output.stress=true",
                 "--set", "output.stress_stride=5"]) == 0
    assert main(["--out", str(without), *small]) == 0
    assert problems(with_stress) == [] and problems(without) == []
    ds = open_run(with_stress)
    assert set(names) <= set(ds.variables)
    assert list(ds["stress_steps"].values) == [0, 40, 40]
    syy = ds["stress_yy_layer"].values
    assert np.isnan(syy[0]).all() and (syy[1:, :3] < 0).all()  # compressed at the bottom
    assert ds["base_traction_y"].values[-1] < 0
    assert "tension positive" in ds["stress_yy_layer"].attrs["comment"]
    assert not set(names) & set(open_run(without).variables)


def test_elastic_energy_is_the_sum_of_the_contact_potentials(flowing):
    eng = flowing
    s = eng.state
    n = int(eng._pairs().count[0])
    i, j = eng._pair_i[:n].astype(int), eng._pair_j[:n].astype(int)
    dx = s.x[i] - s.x[j] + eng._pair_shift[:n]
    dy = s.y[i] - s.y[j]
    r2 = dx * dx + dy * dy
    touching = r2 < eng._pair_rc2[:n]
    sr6 = (eng._pair_law[0, :n] / r2) ** 3  # sigma_ij**2 / r**2, cubed
    expected = (4.0 * sr6 * (sr6 - 1.0) + 1.0)[touching].sum()
    assert touching.sum() > 100
    assert eng.energies()["elastic_energy"] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("stride, tolerance", [(1, 0.003), (20, 0.04)])
def test_energy_budget_closes_between_records(tmp_path, stride, tolerance):
    """Work of gravity = change of kinetic + rotational + elastic energy + dissipation, per
    interval of 500 steps in a flow at beta = 24. Measured: within 0.12 % with a sample
    every step (the integrator's own error); with the default one every 20 steps (the
    sampling) 2.1 % in the first interval after the tilt, within 0.8 % after it."""
    from analysis.energy import energy_balance
    from datasets import open_run
    from sim.cli import main
    out = tmp_path / "e.nc"
    assert main(["--out", str(out), "--quiet", "--set", "grains.n_small=200", "--set",
                 "grains.n_large=4", "--set", "chute.length=20", "--set", "chute.height=40",
                 "--set", "protocol.settle_steps=3000", "--steps", "4000", "--set",
                 "output.interval=500", "--set", "beta=24", "--set", "output.stress=true",
                 "--set", f"output.stress_stride={stride}"]) == 0
    ds = open_run(out)
    budget = energy_balance(ds).compute()
    rel = budget["relative_residual"].to_numpy().ravel()[1:]
    assert rel.size == 8 and np.isfinite(rel).all()
    assert np.abs(rel).max() < tolerance, rel
    for part in ("dissipated_normal", "dissipated_viscous", "dissipated_coulomb"):
        assert (budget[part].to_numpy().ravel()[1:] > 0).all(), part
    assert (budget["work_gravity"].to_numpy().ravel()[1:] > 0).all()  # flowing downhill


@pytest.mark.slow
def test_steady_flow_at_24_degrees_carries_its_overburden(tmp_path):
    """The base scene at beta = 24 to t = 100 (slow: about a minute): in every bulk layer
    (above the bottom one, below the top two occupied ones) tau and p agree with the weight
    above the layer within 8 % of the local value and 1 % of the pressure at the base, and
    the base carries the weight within 1 %. Measured (t = 150, scripts/bench_rheology.py):
    5.1 % in the highest bulk layer, at most 1.3 % below it, 0.41 % of the base pressure,
    base traction 0.998 and 1.000 of the weight."""
    from analysis import rheology
    from datasets import open_run
    from sim.cli import main
    out = tmp_path / "b24.nc"
    assert main(["--out", str(out), "--quiet", "--set", "beta=24", "--set",
                 "output.stress=true", "--steps", "100000"]) == 0
    ds = open_run(out)
    prof = rheology.stress_profiles(ds).isel(run=0)
    bal = rheology.momentum_balance(prof.expand_dims("run"))
    bulk = prof["bulk"].to_numpy()
    assert bulk.sum() >= 15
    cos_b = math.cos(math.radians(24.0))
    p_base = float(prof["w"][0]) * cos_b
    dp = np.abs(prof["p"].to_numpy() - prof["w"].to_numpy() * cos_b)[bulk]
    assert dp.max() < 0.01 * p_base
    assert float(bal["max_balance_shear"].max()) < 0.08
    assert float(bal["max_balance_pressure"].max()) < 0.08
    assert abs(float(bal["base_balance_x"].max())) < 0.01
    assert abs(float(bal["base_balance_y"].max())) < 0.01


def test_a_killed_run_with_stresses_resumes_to_the_uninterrupted_dataset(tmp_path):
    """Stress sums, base force and dissipation are spent at every record, where checkpoints
    are taken: a run killed mid-interval and resumed writes, bit for bit, the dataset of the
    run that was never stopped, stresses and energies included."""
    import signal

    from kill_stress_module import load_kill_stress
    ks = load_kill_stress()
    args = [*ks.SCENE_ARGS, "--set", "output.stress=true", "--set", "beta=24"]
    (tmp_path / "ref").mkdir()
    ref, _ = ks.reference(tmp_path / "ref", scene_args=args)
    out = tmp_path / "run.nc"  # killed halfway through an interval (records every 100 steps)
    res = ks.run_with_fault(["--out", str(out), *args, "--checkpoint-every",
                             str(ks.CHECKPOINT_EVERY), "-q"], "step@3050:KILL")
    assert res.returncode == -signal.SIGKILL, res.stderr
    res = ks.run_with_fault(["--resume", str(out), "-q"])
    assert res.returncode == 0, res.stderr
    assert ks.compare_runs(ref, out) == []
    from datasets import open_run
    ds = open_run(out)
    assert float(ds["stress_steps"].max()) > 0 and np.isfinite(ds["elastic_energy"]).all()
