"""The simulation state: a structure of float64 arrays, mobile grains first, then base disks.

Fixed base disks are ordinary entries with zero inverse mass and inertia (MercuryDPM's
"fixed particle"), so the pair law needs no branch for them. A scene without rotation has
no angular arrays at all (``omega``, ``torque`` and ``inv_inertia`` are None).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.build import InitialGrains


@dataclass(eq=False)
class State:
    x: np.ndarray            # (n,) wrapped into [0, L)
    y: np.ndarray            # (n,) height above the base line
    vx: np.ndarray
    vy: np.ndarray
    fx: np.ndarray           # contact forces of the last evaluation (part of the state:
    fy: np.ndarray           # the leapfrog's first half kick needs them)
    image_x: np.ndarray      # (n,) int64 periodic crossings: unwrapped x = x + image_x * L
    radius: np.ndarray
    inv_mass: np.ndarray     # 0 for base disks
    is_large: np.ndarray     # (n,) float64 0/1, for the large-grain layer counts
    n_mobile: int
    omega: np.ndarray | None = None
    torque: np.ndarray | None = None
    inv_inertia: np.ndarray | None = None

    @property
    def n(self) -> int:
        return self.x.size

    @property
    def mass(self) -> np.ndarray:
        """Masses of the mobile grains: m = d**2 (same density, 2D; docs/model.md)."""
        d = 2 * self.radius[: self.n_mobile]
        return d * d


def allocate_state(grains: InitialGrains, base_x: np.ndarray, base_diameter: float,
                   period: float, rotating: bool) -> State:
    n_mobile = grains.x.size
    n = n_mobile + base_x.size
    f8 = np.float64
    x = np.concatenate([grains.x, base_x]).astype(f8)
    # wrap explicit positions into [0, L) and remember the images
    image = np.floor(x / period).astype(np.int64)
    image[n_mobile:] = 0
    x[:n_mobile] -= image[:n_mobile] * period
    y = np.concatenate([grains.y, np.zeros(base_x.size)]).astype(f8)
    d = np.concatenate([grains.diameter, np.full(base_x.size, base_diameter)]).astype(f8)
    m = d * d
    inv_mass = np.zeros(n)
    inv_mass[:n_mobile] = 1.0 / m[:n_mobile]
    state = State(
        x=x, y=y,
        vx=np.concatenate([grains.vx, np.zeros(base_x.size)]).astype(f8),
        vy=np.concatenate([grains.vy, np.zeros(base_x.size)]).astype(f8),
        fx=np.zeros(n), fy=np.zeros(n), image_x=image, radius=0.5 * d, inv_mass=inv_mass,
        is_large=np.concatenate([(grains.species == 1).astype(f8), np.zeros(base_x.size)]),
        n_mobile=n_mobile)
    if rotating:
        inv_inertia = np.zeros(n)
        inv_inertia[:n_mobile] = 8.0 / (m[:n_mobile] * d[:n_mobile] ** 2)  # I = m d^2 / 8
        state.omega = np.concatenate([grains.omega, np.zeros(base_x.size)]).astype(f8)
        state.torque = np.zeros(n)
        state.inv_inertia = inv_inertia
    return state
