"""The road's centreline: straight, or bending left or right with a constant curvature (metres, radians).

World axes as in scene.py (X right, Y down, Z forward; the ground is Y = 0). The centreline is the
parabola X = c Z^2 / 2 through the origin, heading +Z there: for the radii a road has (|c| <= 1/150 m)
it is a circular arc to within a few centimetres over the 150 m a camera sees. Everything that stands
along the road (buildings, lamp posts, parked cars, lanes, the camera's path, the movers' tracks) is
placed in road coordinates (lateral offset, distance along Z) and mapped to the world here, so a curved
street keeps its lanes, sidewalks and rows of buildings.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


MAX_CURVATURE = 1.0 / 150.0           # 1/m: the tightest bend a generated street gets (radius 150 m)


@dataclass(frozen=True)
class Road:
    """A centreline of constant curvature (1/m; +: bends right, towards +X; 0: straight along Z)."""

    curvature: float = 0.0

    def centre_x(self, z: np.ndarray | float) -> np.ndarray | float:
        """X (m) of the centreline at distance z (m) along Z."""
        return 0.5 * self.curvature * z * z

    def heading(self, z: float) -> float:
        """Yaw (rad, about +Y; 0 = +Z, +: towards +X) of the road's direction at distance z (m)."""
        return math.atan(self.curvature * z)

    def to_world(self, lateral: float, z: float) -> tuple[float, float]:
        """World (X, Z) in metres of the point `lateral` m right of the centreline at its distance z (m)."""
        theta = self.heading(z)
        return self.centre_x(z) + lateral * math.cos(theta), z - lateral * math.sin(theta)

    def lateral(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Signed offset (m, +: right) of world points (x, z) [N] from the centreline, measured across the
        road (first order in the offset, exact on a straight road)."""
        if self.curvature == 0.0:
            return x
        return (x - self.centre_x(z)) / np.sqrt(1.0 + (self.curvature * z) ** 2)
