"""A synthetic smoke plume of Gaussian particles: the half-angle splatter's test scene (§3.1).

Smoke leaves a round inlet and rises (towards superior, +S), drifting with a seeded random walk
whose spread grows with height; particles swell and thin out as they rise, as dispersing smoke
does. Positions in LPS mm; the same seed gives the same bytes.
"""

from __future__ import annotations

import numpy as np

from ..rendering import Particles
from .errors import PhantomError

__all__ = ["smoke_plume"]


def smoke_plume(seed: int, *, n: int = 20000, height_mm: float = 120.0, inlet_radius_mm: float = 6.0,
                radius_mm: float = 2.0, density: float = 0.4, wind_lps: tuple[float, float, float] = (0.25, 0.0, 0.0)
                ) -> Particles:  # fmt: skip
    """``n`` particles of a plume rising ``height_mm`` above an inlet at the origin.

    Parameters
    ----------
    seed : int
        The random walk's seed.
    radius_mm, density : float
        A particle's radius and peak extinction (per mm) at the inlet; at the top the radius is 2.5
        times larger and the density a sixth.
    wind_lps : (3,) float
        Horizontal drift per mm of rise (the plume bends with it).
    """
    if int(n) != n or n < 0:
        raise PhantomError(f"n must be a non-negative whole number, got {n!r}")
    for name, value in (("height_mm", height_mm), ("inlet_radius_mm", inlet_radius_mm), ("radius_mm", radius_mm)):
        if not (np.isfinite(value) and value > 0):
            raise PhantomError(f"{name} must be positive, got {value!r}")
    if not (np.isfinite(density) and density >= 0):
        raise PhantomError(f"density must be non-negative, got {density!r}")
    rng = np.random.default_rng(seed)
    rise = height_mm * rng.random(n) ** 1.3  # more smoke near the inlet, where it is young
    share = rise / height_mm
    angle = rng.uniform(0.0, 2 * np.pi, n)
    spread = inlet_radius_mm * (1.0 + 3.0 * share)  # the plume widens as it rises
    radial = spread * np.sqrt(rng.random(n))
    # A random walk's lateral wander grows as the square root of the height climbed.
    wander = rng.normal(size=(n, 2)) * (0.15 * np.sqrt(rise * inlet_radius_mm))[:, None]
    wind = np.asarray(wind_lps, dtype=np.float64)
    x = radial * np.cos(angle) + wander[:, 0] + wind[0] * rise
    y = radial * np.sin(angle) + wander[:, 1] + wind[1] * rise
    positions = np.stack([x, y, rise + wind[2] * rise], axis=1)
    return Particles(positions, radius_mm * (1.0 + 1.5 * share), density * (1.0 - 5.0 / 6.0 * share))
