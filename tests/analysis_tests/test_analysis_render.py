"""Snapshots draw every disk to scale, wrapped periodically; animations are written."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.collections import EllipseCollection

from analysis import AnalysisError, render, synthetic


def test_snapshot_draws_disks_in_data_units(opened, exact_run):
    path, run = exact_run
    ds = opened.run(path)
    ax = render.snapshot(ds, 100.0)
    colls = [c for c in ax.collections if isinstance(c, EllipseCollection)]
    assert len(colls) == 3  # small, large, base
    n_drawn = sum(len(c.get_offsets()) for c in colls)
    assert n_drawn >= run.n_grain + run.base_x.size  # plus periodic images
    f = render.frame(ds, 100.0)
    assert np.all((f["x"] >= 0) & (f["x"] < run.chute_length))
    assert f["time"] == pytest.approx(100.0)
    assert f["large"].sum() == run.n_large
    assert np.mean(f["y"][f["large"]]) == pytest.approx(float(run.mean_height(100.0)))
    assert ax.get_xlim() == (0.0, run.chute_length)
    assert ax.get_aspect() == 1.0


def test_periodic_images_of_disks_cut_by_the_boundary(opened, exact_run):
    f = render.frame(opened.run(exact_run[0]), 400.0)
    ax = render.snapshot(opened.run(exact_run[0]), 400.0, show_base=False)
    small = ax.collections[0]
    near = np.sum((f["x"][~f["large"]] < 0.5) | (f["x"][~f["large"]] > f["L"] - 0.5))
    assert len(small.get_offsets()) == (~f["large"]).sum() + near


def test_snapshots_of_one_run_among_many(opened, beta_runs):
    axes = render.snapshots(opened.runs(beta_runs[:2]), [0.0, 400.0], run=1)
    assert len(axes) == 2 and "s1" in axes[0].get_title()
    with pytest.raises(AnalysisError, match="out of range"):
        render.snapshot(opened.runs(beta_runs[:2]), run=5)


def test_snapshot_needs_grain_fields(opened, tmp_path):
    run = synthetic.SyntheticRun(n_small=10, n_large=1, n_time=3, grain_fields=())
    with pytest.raises(AnalysisError, match="grain_fields"):
        render.snapshot(opened.run(run.write(tmp_path / "nogr.nc")))


def test_animation_gif_and_mp4_fallback(opened, tmp_path, exact_run):
    ds = opened.run(exact_run[0])
    out = render.animate(ds, tmp_path / "a.gif", times=[0.0, 200.0], dpi=30)
    assert out.exists() and out.stat().st_size > 0
    from matplotlib import animation

    if not animation.writers.is_available("ffmpeg"):
        with pytest.warns(UserWarning, match="ffmpeg"):
            out = render.animate(ds, tmp_path / "b.mp4", times=[0.0], dpi=30)
        assert out.suffix == ".gif" and out.exists()


def test_polydisperse_disks_are_drawn_to_scale(opened, tmp_path):
    run = synthetic.SyntheticRun(n_small=30, n_large=2, n_time=3, d_small_min=0.75,
                                 d_large=3.0)
    ds = opened.run(run.write(tmp_path / "p.nc"))
    ax = render.snapshot(ds, show_base=False)
    small, large = ax.collections[:2]
    f = render.frame(ds)
    d_small = f["d"][~f["large"]]
    assert d_small.min() >= 0.75 and d_small.max() <= 1.0 and d_small.std() > 0.01
    # Widths are diameters in data units (the first n entries are the unshifted disks).
    np.testing.assert_allclose(small.get_widths()[: d_small.size], d_small)
    np.testing.assert_allclose(large.get_widths(), 3.0)
