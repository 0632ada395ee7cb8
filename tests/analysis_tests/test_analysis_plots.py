"""Figures for a slide: quantities with units, β in degrees, the number of runs in the legend,
the time window in the title, occupied layers only, fit windows drawn."""

from __future__ import annotations

import numpy as np
from analysis_plants import N_SEEDS
from matplotlib.patches import Polygon, Rectangle

from analysis import fits, plots, profiles, segregation


def _legend_texts(ax) -> list[str]:
    leg = ax.get_legend()
    return [t.get_text() for t in leg.get_texts()] if leg else []


def test_curve_axes_legend_and_title(opened, beta_runs):
    ds = opened.runs(beta_runs)
    ax = plots.plot_curve(segregation.flow_speed(ds, t_max=300, by="beta"))
    assert ax.get_xlabel() == "time t since the tilt [√(m d²/ε)]"
    assert ax.get_ylabel() == "mean flow speed ⟨v_x⟩ [d/√(m d²/ε)]"
    assert ax.get_title() == "t ∈ [0, 300]"
    texts = _legend_texts(ax)
    assert any(t.startswith("β = 20°") and t.endswith(f"(n = {N_SEEDS} runs)") for t in texts)
    assert not any("beta_deg" in t for t in texts)
    assert "n ≥ 2" in ax.get_legend().get_title().get_text()


def test_profile_draws_occupied_layers_only(opened, exact_run):
    path, run = exact_run
    res = profiles.velocity_profile(opened.run(path), t_min=100.0)
    ax = plots.plot_profile(res)
    z = ax.lines[0].get_ydata()
    assert z.max() < run.surface and z.size == int((res["count"] > 0).sum())
    assert ax.get_ylabel() == "height z above the base [d]"
    assert "[d/√(m d²/ε)]" in ax.get_xlabel() and "t ∈ [100, 400]" in ax.get_title()
    assert "time blocks" in ax.get_legend().get_title().get_text()


def test_fit_figure_shades_the_window_and_marks_runs_without_a_rise(opened, beta_runs):
    ds = opened.runs(beta_runs)
    sq = fits.sqrt_law(ds, by="beta", n_boot=20)
    ax = plots.plot_fit(sq, fits.fit_data(ds))
    spans = [p for p in ax.patches if isinstance(p, (Polygon, Rectangle))]
    assert len(spans) == 2  # one window per group
    assert "fit windows (shaded)" in ax.get_title()
    assert any("α = 0.9" in t for t in _legend_texts(ax))
    assert ax.get_xlabel() == "mean downstream distance x [d]"


def test_speed_against_height_is_a_binned_curve(opened, beta_runs):
    res = segregation.speed_vs_height(opened.runs(beta_runs[:N_SEEDS]))
    ax = plots.plot_curve(res, x="height", title=False)
    x = ax.lines[0].get_xdata()
    assert np.all(np.diff(x) > 0)  # ordered in height, not in time
    np.testing.assert_allclose(np.diff(x), 1.0)
    assert ax.get_xlabel() == "mean large-grain height [d]"
