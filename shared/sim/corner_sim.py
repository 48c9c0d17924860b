"""Simulated corner measurements: the corner feature as the segmenter would report it.

The touch world gives the corner in view exactly (``TouchWorld.sense``'s ``corner``); a frame's
measured corner is that, with white noise on the vertex's pixel and depth and on the two angles.
The default noise is about what the segmenter's corner extraction showed on rendered frames of
the `square` scenario's corner (within 2 px and 0.02 rad away from the image border;
tests/test_corners.py holds it to 3 px and 0.05 rad). Every call draws the same amount of
randomness, so a seeded run is reproducible whatever is in view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.sim.touch_world import CornerReading

__all__ = ["CornerNoise", "measure_corner"]


@dataclass(frozen=True)
class CornerNoise:
    """Standard deviations of a measured corner's vertex (pixel, depth) and angles."""

    position_px: float = 2.0
    depth_m: float = 5e-5
    angle_rad: float = 0.03

    def __post_init__(self) -> None:
        for name in ("position_px", "depth_m", "angle_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"CornerNoise.{name} must be >= 0, got {value}")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def measure_corner(
    corner: CornerReading | None, rng: np.random.Generator, noise: CornerNoise | None = None
) -> np.ndarray | None:
    """The measured corner (u, v, Z, turn, heading) of a true one, or None without one."""
    n = noise or CornerNoise()
    e = rng.standard_normal(5)
    if corner is None:
        return None
    u = corner.uv_px[0] + n.position_px * e[0]
    v = corner.uv_px[1] + n.position_px * e[1]
    z = max(corner.depth_m + n.depth_m * e[2], 1e-6)
    return np.array(
        [u, v, z, _wrap(corner.turn_rad + n.angle_rad * e[3]), _wrap(corner.heading_rad + n.angle_rad * e[4])]
    )
