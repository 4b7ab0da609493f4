"""Ground bound on static parallax (plane + parallax): below the horizon nothing static lies beyond the road.

A viewing ray below the horizon meets the road at the plane's depth Z_road = h / (n . K^-1 x); anything
static that the ray shows stands on the road in front of that point, so its inverse depth is at least the
road's, and its translational parallax at least the road's at that pixel. Two-frame flow alone cannot
tell a car at the camera's speed from a static point at infinity (both stay put in the image), nor a car
ahead pulling away slowly from a static point farther away; below the horizon the road rules both out:
flow that falls short of the road's parallax at its own pixel is a mover (Sawhney 1994, "3D geometry from
planar parallax"; Irani & Anandan 1998).

The road plane comes from the flow itself: each block's inverse depth along its epipolar line (units of
|t| = 1, from the essential matrix) back-projects to a point cloud whose lower part the RANSAC road fit
of `dimde_infer.ground` explains. Its normal is scale-free and its offset is in the same |t| units as the
parallax, so no depth net is needed and the test runs in the flow-only path. Where no plane passes the
fit (no road in view, the camera barely moving) there is no bound and the half-line test is as before.
"""
from __future__ import annotations

import numpy as np

from dimde_infer.ground import GroundConfig, GroundFit, fit_ground

from .config import EgoMotion, GroundBoundConfig


def fit_config(cfg: GroundBoundConfig) -> GroundConfig:
    """The road-plane fit this bound runs (`dimde_infer.ground.fit_ground`): flow depth is noisier than a
    net's, so a looser tolerance and a single try."""
    return GroundConfig(top=cfg.top, inlier_tol=cfg.inlier_tol, min_inliers=cfg.min_inliers, fallback_tol=None,
                        max_tilt=cfg.max_tilt, max_roll=cfg.max_roll, use_travel=False)


def flow_inverse_depth(along: np.ndarray, norm: np.ndarray, mz: np.ndarray, kt_z: float) -> np.ndarray:
    """Inverse depth (units of |t| = 1) of blocks whose parallax runs `along` px of the static half-line
    (`norm` px per unit of rho' = 1 / (Z m_z)); NaN where the position is not on the line's open part.

    On the half-line the position of a static point is along = rho' norm / (1 + rho' (K t)_z), inverted
    here: rho' = along / (norm - along (K t)_z), and 1 / Z = rho' m_z."""
    den = norm - along * np.float32(kt_z)
    rho = np.where((along > 0) & (den > 1e-6), along / np.maximum(den, 1e-6), np.nan) * mz
    return rho.astype(np.float32)


def road_plane(inv: np.ndarray, x: np.ndarray, y: np.ndarray, K: np.ndarray, step: int,
               cfg: GroundBoundConfig) -> GroundFit | None:
    """Road plane (offset in units of |t|) fitted to the flow's inverse depth on blocks inv float32 [h, w]
    (NaN unknown) at block centres x, y (pixels); K 3x3 in pixels of the full image."""
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(np.isfinite(inv) & (inv > 0), 1.0 / inv, 0.0).astype(np.float32)
    Kb = K.astype(np.float64).copy()
    Kb[0, 2] = (K[0, 2] - float(x[0, 0])) / step       # block (i, j) sits at pixel (x[0, 0] + j step, ...)
    Kb[1, 2] = (K[1, 2] - float(y[0, 0])) / step
    Kb[0, 0] /= step
    Kb[1, 1] /= step
    return fit_ground(depth, Kb, None, fit_config(cfg))


def ground_floor(dx: np.ndarray, dy: np.ndarray, m: tuple[np.ndarray, np.ndarray, np.ndarray],
                 q: tuple[np.ndarray, np.ndarray], x: np.ndarray, y: np.ndarray, K: np.ndarray, ego: EgoMotion,
                 step: int, max_px: float, cfg: GroundBoundConfig) -> tuple[np.ndarray | None, GroundFit | None]:
    """Least distance (px) along the static half-line from q that a static point of each block can lie at
    (float32 like dx; 0 where the road gives no bound), and the plane; (None, None) without one.

    dx, dy: parallax after removing the rotation (px); m: the rotated rays K R K^-1 x (homogeneous);
    q: their image (the position of a point at infinity); x, y: block centres (pixels); max_px: the
    largest parallax (px) DIS follows (`MotionConfig.max_parallax_frac` x the width)."""
    if not cfg.enabled or ego.t is None:
        return None, None
    kt = (K @ ego.t).astype(np.float32)
    if kt[2] <= 1e-6:                   # not moving forward: the road's parallax bound is not used
        return None, None
    sx, sy = kt[0] - kt[2] * q[0], kt[1] - kt[2] * q[1]
    norm = np.maximum(np.sqrt(sx * sx + sy * sy), 1e-6)
    along = (dx * sx + dy * sy) / norm
    inv = flow_inverse_depth(along, norm, m[2], float(kt[2]))
    plane = road_plane(inv, x, y, K, step, cfg)
    if plane is None:
        return None, None
    n = np.asarray(plane.normal, dtype=np.float32)
    ray = n[0] * (x - K[0, 2]) / K[0, 0] + n[1] * (y - K[1, 2]) / K[1, 1] + n[2]     # n . K^-1 x
    rho = np.maximum(ray, 0.0) / np.float32(plane.height) * np.float32(1.0 - cfg.margin)
    rho_p = rho / m[2]
    floor = rho_p * norm / (1.0 + rho_p * kt[2])          # the road's position on the half-line (px)
    # too small to measure (near the horizon) or too large for DIS to follow (the image bottom)
    floor = np.where((floor >= cfg.min_parallax_px) & (floor <= max_px), floor, 0.0)
    return floor.astype(np.float32), plane
