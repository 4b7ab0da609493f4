"""The road's centreline and profile: straight or bending left or right with a constant curvature, flat or
changing grade ahead (metres, radians).

World axes as in scene.py (X right, Y down, Z forward; the ground is Y = 0). The centreline is the
parabola X = c Z^2 / 2 through the origin, heading +Z there: for the radii a road has (|c| <= 0.0067/m)
it is a circular arc to within a few centimetres over the 150 m a camera sees. Everything that stands
along the road (buildings, lamp posts, parked cars, lanes, the camera's path, the movers' tracks) is
placed in road coordinates (lateral offset, distance along Z) and mapped to the world here, so a curved
street keeps its lanes, sidewalks and rows of buildings.

The profile: the ground is the plane Y = 0 up to `grade_start` (m along Z), then bends over a parabolic
vertical curve of `grade_length` m into a constant grade (rise per metre; +: climbs), as a road's profile
is built. The rise is a function of Z alone, so a ray meets each of the three pieces in a closed form
(`ground_hits`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


MAX_CURVATURE = 0.0067                # 1/m: the tightest bend a generated street gets (a radius of 149 m)


MAX_GRADE = 0.12                      # rise per metre: the steepest generated grade (12%, a steep city street)


@dataclass(frozen=True)
class Road:
    """A centreline of constant curvature (1/m; +: bends right, towards +X; 0: straight along Z) and a profile
    that changes from flat to `grade` (rise per metre, +: climbs) over Z in grade_start..grade_start+grade_length."""

    curvature: float = 0.0
    grade: float = 0.0
    grade_start: float = 0.0             # m along Z where the vertical curve begins
    grade_length: float = 30.0           # m of vertical curve

    def rise(self, z: np.ndarray | float) -> np.ndarray | float:
        """Height (m, up) of the road surface above the plane Y = 0 at Z = z (m): the ground is Y = -rise(z)."""
        if self.grade == 0.0:
            return np.zeros_like(z) if isinstance(z, np.ndarray) else 0.0
        bend = np.clip(np.asarray(z, np.float64) - self.grade_start, 0.0, self.grade_length)
        beyond = np.maximum(np.asarray(z, np.float64) - self.grade_start - self.grade_length, 0.0)
        out = self.grade * (bend * bend / (2.0 * self.grade_length) + beyond)
        return out if isinstance(z, np.ndarray) else float(out)

    def rise_rate(self, z: np.ndarray | float) -> np.ndarray | float:
        """dRise/dZ (rise per metre) of the road surface at Z = z (m); float32 arrays stay float32."""
        if isinstance(z, np.ndarray):
            g, z0, length = (z.dtype.type(v) for v in (self.grade, self.grade_start, self.grade_length))
            return g * np.clip((z - z0) / length, 0, 1) if self.grade else np.zeros_like(z)
        if self.grade == 0.0:
            return 0.0
        return self.grade * float(np.clip((z - self.grade_start) / self.grade_length, 0.0, 1.0))

    def up_normal(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The road surface's unit up normal (0, ny, nz) at Z = z (m, float32 [N]): ny, nz float32 [N]
        (-rise' / |.| forward component; (-1, 0) on the flat piece)."""
        rate = self.rise_rate(z)
        ny = -np.float32(1.0) / np.sqrt(np.float32(1.0) + rate * rate)
        return ny, ny * rate

    def ground_hits(self, origin: np.ndarray, d: list[np.ndarray]) -> np.ndarray:
        """Ray parameter t (float64 [H, W]; inf: no hit) of the first point C + t d on the ground Y = -rise(Z)
        for rays d = [dx, dy, dz] (each [H, W]) from origin C [3] (m): the flat piece, the vertical curve
        (a quadratic in t) and the constant grade, nearest valid root."""
        cy, cz = float(origin[1]), float(origin[2])
        dy, dz = d[1].astype(np.float64), d[2].astype(np.float64)
        z0, length, g = self.grade_start, self.grade_length, self.grade
        best = np.full(dy.shape, np.inf)

        def keep(t: np.ndarray, lo: float, hi: float) -> None:
            z = cz + t * dz
            ok = np.isfinite(t) & (t > 1e-6) & (z >= lo) & (z < hi)
            np.minimum(best, np.where(ok, t, np.inf), out=best)

        with np.errstate(divide="ignore", invalid="ignore"):
            keep(-cy / dy, -np.inf, z0)                                         # flat: cy + t dy = 0
            k, e = g / (2.0 * length), cz - z0                                  # curve: cy + t dy + k (e + t dz)^2 = 0
            a, b, c = k * dz * dz, 2.0 * k * e * dz + dy, k * e * e + cy
            disc = np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))
            real = b * b - 4.0 * a * c >= 0.0
            q = -0.5 * (b + np.copysign(disc, b))                               # stable roots q / a and c / q
            for t in (q / a, c / q):
                keep(np.where(real, t, np.inf), z0, z0 + length)
            keep(-(cy + g * (e - 0.5 * length)) / (dy + g * dz), z0 + length, np.inf)   # grade: cy + t dy + rise = 0
        return best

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
