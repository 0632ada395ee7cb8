"""The kernels' structures (sim.kernels.layout) built from bare arrays, for kernel tests."""

from __future__ import annotations

import numpy as np

from sim.kernels.contact_lj import N_CONSTANTS
from sim.kernels import rows as rows_layout
from sim.kernels.layout import ROW_LANES, Cells, Grains, Pairs, Params, Rows


def grains(x, y, radius, n_mobile, **given) -> Grains:
    """Grains with the given arrays; every other per-grain array zero (image_x int64)."""
    n = x.size
    fields = {f: np.zeros(n) for f in Grains._fields if f != "n_mobile"}
    fields["image_x"] = np.zeros(n, np.int64)
    fields["band_ref"] = np.zeros(n, np.int32)
    fields["band_grain"] = np.zeros(n, np.uint32)
    fields["band_start"] = np.zeros((1, 2), np.int64)  # one band, empty (no build)
    # double precision: no packed partner data (sim.kernels.partners)
    fields.update(x_build=np.zeros(0), y_build=np.zeros(0), pxy=np.zeros(0, np.uint64),
                  pvd=np.zeros(0, np.uint64))
    fields.update(x=x, y=y, radius=radius, n_mobile=n_mobile, **given)
    return Grains(**fields)


def pairs(cap: int, index=np.uint32) -> Pairs:
    return Pairs(np.zeros(cap, index), np.zeros(cap, index), np.zeros(cap), np.zeros(cap),
                 np.zeros(cap), np.zeros((N_CONSTANTS, cap)), np.zeros(1, np.int64))


def rows(pair_cap: int, n: int, n_mobile: int) -> Rows:
    """The row layout's arrays for a list of pair_cap pairs among n grains."""
    chunks = rows_layout.n_chunks(n_mobile)
    slots = rows_layout.capacity(pair_cap, n_mobile)
    return Rows(np.zeros(chunks + 1, np.int64), np.zeros(chunks * ROW_LANES, np.uint32),
                np.zeros(slots, np.uint32), np.zeros(slots), np.zeros(slots), np.zeros(slots),
                np.zeros((N_CONSTANTS, slots)), np.zeros(slots, np.uint32),
                np.zeros(pair_cap, np.bool_), np.zeros(pair_cap, np.uint32), np.zeros(n, np.int64),
                np.zeros(n, np.int64), np.zeros(0), np.zeros(0))


def cells(n: int, n_cells: int) -> Cells:
    return Cells(np.zeros(n, np.int64), np.zeros(n_cells + 1, np.int64),
                 np.zeros(n_cells + 1, np.int64), np.zeros(n, np.int64))


def params(period, skin, small_radius, max_radius) -> Params:
    """What the pair-list build reads (the rest: the base scene's values)."""
    return Params(float(period), 40.0, True, True, 0.0, -10.0, 1e-3, float(skin),
                  float(small_radius), float(max_radius), 0.2, 0.25, False, 0.0, 1.0, 0, 1, 0)
