"""Initial configuration: the base row and the grains (random placement or explicit)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datasets.schema import LARGE, SMALL
from sim.config import Scene
from sim.kernels.placement import place_disks

# Clearance above the base disk tops for the random placement; grains then fall onto it.
_BASE_CLEARANCE = 0.05


@dataclass
class InitialGrains:
    """Mobile grains in placement order (large first when they start at the base)."""

    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    omega: np.ndarray
    diameter: np.ndarray
    species: np.ndarray


def base_positions(scene: Scene) -> np.ndarray:
    """x of the fixed base disks (their centres lie on y = 0), evenly spaced over the period."""
    ch = scene.chute
    return (np.arange(ch.n_base) + 0.5) * ch.base_pitch


def grain_diameters(scene: Scene, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Diameters and species of the random-placement grains (large first)."""
    g = scene.grains
    d_large = np.full(g.n_large, g.d_large)
    if g.polydisperse:
        d_small = rng.uniform(g.d_small_min, g.d_small, g.n_small)
    else:
        d_small = np.full(g.n_small, g.d_small)
    diameter = np.concatenate([d_large, d_small])
    species = np.concatenate([np.full(g.n_large, LARGE, np.int8), np.full(g.n_small, SMALL, np.int8)])
    return diameter, species


def initial_grains(scene: Scene, rng: np.random.Generator) -> InitialGrains:
    g = scene.grains
    if g.explicit:
        e = g.explicit
        diameter = np.array([k.diameter for k in e], dtype=np.float64)
        species = np.where(diameter > g.d_small * (1 + 1e-9), LARGE, SMALL).astype(np.int8)
        return InitialGrains(
            x=np.array([k.x for k in e], np.float64), y=np.array([k.y for k in e], np.float64),
            vx=np.array([k.vx for k in e], np.float64), vy=np.array([k.vy for k in e], np.float64),
            omega=np.array([k.omega for k in e], np.float64), diameter=diameter, species=species)
    diameter, species = grain_diameters(scene, rng)
    x, y = random_placement(scene, diameter, species, rng)
    zeros = np.zeros_like(x)
    return InitialGrains(x=x, y=y, vx=zeros.copy(), vy=zeros.copy(), omega=zeros.copy(),
                         diameter=diameter, species=species)


def random_placement(scene: Scene, diameter: np.ndarray, species: np.ndarray,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random sequential addition in a band above the base, chute horizontal.

    The band is tall enough for the grains to cover ``grains.fill_fraction`` of it; with
    ``large_placement = "base"`` the large grains get their own low band first (Figs. 5/6).
    """
    g, ch = scene.grains, scene.chute
    L = ch.length
    floor = (ch.base_diameter / 2 if ch.base else 0.0) + _BASE_CLEARANCE
    area = math.pi / 4 * diameter ** 2
    band = area.sum() / (g.fill_fraction * L)
    y_lo = floor + diameter / 2
    y_hi = np.full_like(diameter, floor + band)
    if g.large_placement == "base":
        large = species == LARGE
        large_band = max(area[large].sum() / (g.fill_fraction * L), g.d_large)
        y_hi[large] = floor + large_band
    y_hi = np.maximum(y_hi - diameter / 2, y_lo + 1e-9)
    top_limit = ch.height - diameter / 2 if ch.top_wall else np.inf
    if np.any(y_hi > top_limit):
        raise ValueError(
            f"chute.height = {ch.height:g} is too low for the initial placement: the grains need "
            f"a band up to y = {float(y_hi.max() + diameter.max() / 2):.4g}; raise chute.height "
            f"or grains.fill_fraction")

    d_min = float(diameter.min())
    cell0 = d_min / math.sqrt(2.0) * 0.999
    grid_cols = max(int(math.ceil(L / cell0)), 1)
    cell = L / grid_cols
    grid_rows = int(math.ceil(float(y_hi.max() + diameter.max()) / cell)) + 1
    grid = np.full(grid_rows * grid_cols, -1, dtype=np.int64)
    x = np.zeros(diameter.size)
    y = np.zeros(diameter.size)
    placed = 0
    n = diameter.size
    for _attempt in range(200):
        batch = max(20 * (n - placed), 1000)
        u = rng.random(batch)
        v = rng.random(batch)
        placed, _used = place_disks(diameter, y_lo, y_hi, u, v, 0, L, grid, grid_rows, grid_cols,
                                    cell, x, y, placed)
        if placed == n:
            return x, y
    raise ValueError(
        f"could not place {n} grains without overlap ({placed} placed); lower "
        f"grains.fill_fraction (now {g.fill_fraction:g}) or the number of grains")
