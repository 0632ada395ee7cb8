"""Periodic geometry shared by the pair-list build and the observers (the contact law
itself is `sim.kernels.contact_lj`)."""

import math

from sim.kernels._jit import inline


@inline
def nearest_image(dx, period):
    """Nearest periodic image of any separation along x."""
    return dx - period * math.floor(dx / period + 0.5)


@inline
def min_image(dx, period):
    """Nearest periodic image along x for |dx| < 1.5 period (positions wrapped into the box)."""
    half = 0.5 * period
    if dx > half:
        return dx - period
    if dx < -half:
        return dx + period
    return dx
