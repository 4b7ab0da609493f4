"""Ground bound on static parallax (plane + parallax): below the horizon nothing static lies beyond the road.

A viewing ray below the horizon meets the road at the plane's depth Z_road = h / (n . K^-1 x); anything
static that the ray shows stands on the road in front of that point, so its inverse depth is at least the
road's, and its translational parallax at least the road's at that pixel. Two-frame flow alone cannot
tell a car at the camera's speed from a static point at infinity (both stay put in the image), nor a car
ahead pulling away slowly from a static point farther away; below the horizon the road rules both out:
flow that falls short of the road's parallax at its own pixel is a mover (Sawhney 1994, "3D geometry from
planar parallax"; Irani & Anandan 1998).

The road plane, in the parallax's units (|t| = 1, from the essential matrix):
- with a `RoadHint` (the runtime: the plane fitted to the static net's depth, and which pixels lie on
  it), its normal, which is scale-free, and its offset from the flow of the road's own textured blocks
  (a median of inverse depth over n . K^-1 x). Only the net's road is used, never its depth of objects;
  real roads are too bare for flow alone (the Udacity clip: a plane from the flow in 4% of its frames);
- without one, from the flow itself: each block's inverse depth along its epipolar line back-projects to
  a point cloud whose lower part the RANSAC road fit of `dimde_infer.ground` explains.
Where neither gives a plane (no road in view, the camera barely moving) there is no bound and the
half-line test is as before.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dimde_infer.ground import GroundConfig, GroundFit, fit_ground, height_above_road, travel_held_normal

from .config import EgoMotion, GroundBoundConfig
from .contact import foot_rows


@dataclass(frozen=True)
class RoadHint:
    """A road plane seen in a depth map: its unit normal (camera frame, pointing down; any depth scale)
    and which pixels lie on it, float32 [H, W] 1 / 0 at the depth's size (resampled to blocks, a share)."""

    normal: tuple[float, float, float]
    road: np.ndarray
    # the row (pixels of the depth, float32 [H, W], NaN none) of the road pixel each pixel stands on
    # (`contact.foot_rows`); None: not computed
    foot: np.ndarray | None = None


def road_hint(depth: np.ndarray, K: np.ndarray, fit: GroundFit | None, tol: float,
              contact_tol: float | None = None, min_ray: float = GroundBoundConfig.min_ray) -> RoadHint | None:
    """The hint of plane `fit` in depth float32 [H, W] (K 3x3 in its pixels): pixels within tol camera
    heights of the plane are road, and with contact_tol each pixel's foot (`contact.foot_rows`, feet
    at least min_ray below the horizon); None without a plane."""
    if fit is None:
        return None
    rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
    road = np.zeros(depth.shape, np.float32)
    road[rows, cols] = np.abs(height_above_road(depth, K, fit, rows, cols)) < tol
    foot = None if contact_tol is None else foot_rows(depth, K, fit, road, contact_tol, min_ray)
    return RoadHint(fit.normal, road, foot)


def bound_hint(depth: np.ndarray, K: np.ndarray, cfg: GroundBoundConfig) -> RoadHint | None:
    """The road hint the runtime gives the bound from the static depth float32 [H, W] (any scale; K 3x3 in
    its pixels): `depth_road_hint` with cfg's fit, road tolerance and, with cfg.contact, its feet."""
    return depth_road_hint(depth, K, cfg.hint_fit, cfg.road_tol, cfg.contact_tol if cfg.contact else None,
                           cfg.min_ray)


def depth_road_hint(depth: np.ndarray, K: np.ndarray, fit_cfg: GroundConfig, tol: float,
                    contact_tol: float | None = None,
                    min_ray: float = GroundBoundConfig.min_ray) -> RoadHint | None:
    """The road hint of a depth map float32 [H, W] (any scale; K 3x3 in its pixels): its plane fitted with
    `fit_cfg` (`dimde_infer.ground.fit_ground`; the runtime passes `GroundBoundConfig.hint_fit`), its road
    pixels within tol camera heights and, with contact_tol, its feet; None without a plane."""
    return road_hint(depth, K, fit_ground(depth, K, None, fit_cfg), tol, contact_tol, min_ray)


def _hint_height(hint: RoadHint, inv: np.ndarray, ray: np.ndarray, trusted: np.ndarray, texture: np.ndarray | None,
                 cfg: GroundBoundConfig, min_texture: float) -> float | None:
    """The hint's plane offset in units of |t| from the flow's inverse depth inv [h, w] (NaN unknown) on
    the road's textured blocks below the horizon (ray = n . K^-1 x) whose flow DIS follows (`trusted`,
    bool [h, w]); None with too few of them."""
    hb, wb = inv.shape
    road = cv2.resize(hint.road, (wb, hb), interpolation=cv2.INTER_AREA) > 0.75
    sel = road & trusted & np.isfinite(inv) & (ray > cfg.min_ray)
    if texture is not None:
        sel &= texture >= min_texture
    if int(sel.sum()) < cfg.min_road_blocks:
        return None
    return float(np.median(ray[sel] / inv[sel]))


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


def half_line(K: np.ndarray, t: np.ndarray, qx: np.ndarray, qy: np.ndarray
              ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], np.ndarray]:
    """The static half-line of each pixel whose rotated position is (qx, qy) (px): K t (float32 [3]), its
    unit direction (ex, ey) along s = (K t)_xy - (K t)_z q, and |s| (px per unit of 1 / (Z m_z))."""
    kt = (K @ t).astype(np.float32)
    sx, sy = kt[0] - kt[2] * qx, kt[1] - kt[2] * qy
    norm = np.maximum(np.sqrt(sx * sx + sy * sy), 1e-6)
    return kt, (sx / norm, sy / norm), norm


def _held_normal(normal: tuple[float, float, float], ego: EgoMotion,
                 cfg: GroundBoundConfig) -> tuple[float, float, float]:
    """The hint's normal turned to contain the camera's direction of travel (`ground.travel_held_normal`)
    when cfg.along_travel; the normal itself otherwise."""
    return travel_held_normal(normal, ego, cfg.hint_fit.horizon) if cfg.along_travel else normal


def _foot_ray(foot: np.ndarray, normal: tuple[float, float, float], x: np.ndarray, y: np.ndarray, K: np.ndarray,
              image_hw: tuple[int, int]) -> np.ndarray:
    """n . K^-1 x at the foot (`RoadHint.foot`, rows of its own grid) below each block centre x, y (pixels
    of an image of image_hw, K 3x3 in them); 0 where a block stands on nothing."""
    fh, fw = foot.shape
    sy, sx = fh / image_hw[0], fw / image_hw[1]
    r = np.clip(((y + 0.5) * sy).astype(np.int64), 0, fh - 1)
    c = np.clip(((x + 0.5) * sx).astype(np.int64), 0, fw - 1)
    f = foot[r, c]
    fy = (f + 0.5) / sy - 0.5                        # the foot's row in pixels of the image
    return np.where(np.isfinite(f), _ray(normal, x, np.where(np.isfinite(fy), fy, y), K), 0.0).astype(np.float32)


def _ray(normal: tuple[float, float, float], x: np.ndarray, y: np.ndarray, K: np.ndarray) -> np.ndarray:
    """n . K^-1 (x, y, 1) at pixels x, y (float32 like x): > 0 below the plane's horizon."""
    n = np.asarray(normal, dtype=np.float32)
    return n[0] * (x - K[0, 2]) / K[0, 0] + n[1] * (y - K[1, 2]) / K[1, 1] + n[2]


def ground_bounds(dx: np.ndarray, dy: np.ndarray, m: tuple[np.ndarray, np.ndarray, np.ndarray],
                 q: tuple[np.ndarray, np.ndarray], x: np.ndarray, y: np.ndarray, K: np.ndarray, ego: EgoMotion,
                 step: int, max_px: float, cfg: GroundBoundConfig, hint: RoadHint | None = None,
                 texture: np.ndarray | None = None, min_texture: float = 0.0,
                 image_hw: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Least and greatest distance (px) along the static half-line from q that a static point of each
    block can lie at (float32 like dx; 0 and inf where the road gives no bound); None without a road
    plane. The greatest is finite only where a block stands on the road (`RoadHint.foot`): a static
    point there is at its foot's depth, so no nearer than (1 + margin) x the road's inverse depth there.

    dx, dy: parallax after removing the rotation (px); m: the rotated rays K R K^-1 x (homogeneous);
    q: their image (the position of a point at infinity); x, y: block centres (pixels); max_px: the
    largest parallax (px) DIS follows (`MotionConfig.max_parallax_frac` x the width); hint: the road
    plane of a depth map (else the plane comes from the flow); texture: the blocks' gradient strength
    (grey levels / px), the road's blocks below min_texture left out of the hint's offset; image_hw: the
    image's size (pixels), which with the hint's feet (`RoadHint.foot`) bounds a standing pixel by the
    road at its foot."""
    if not cfg.enabled or ego.t is None:
        return None
    kt, (ex, ey), norm = half_line(K, ego.t, q[0], q[1])
    if kt[2] <= 1e-6:                   # not moving forward: the road's parallax bound is not used
        return None
    along = dx * ex + dy * ey
    inv = flow_inverse_depth(along, norm, m[2], float(kt[2]))
    height = ray = foot_ray = None
    if hint is not None:
        normal = _held_normal(hint.normal, ego, cfg)
        ray = _ray(normal, x, y, K)
        height = _hint_height(hint, inv, ray, np.hypot(dx, dy) <= max_px, texture, cfg, min_texture)
        if height is not None and hint.foot is not None and image_hw is not None:
            # what stands on the road is bounded by the road at its foot, not behind it along its own ray
            foot_ray = _foot_ray(hint.foot, normal, x, y, K, image_hw)
    if height is None:
        plane = road_plane(inv, x, y, K, step, cfg)
        if plane is None:
            return None
        ray, height = _ray(plane.normal, x, y, K), plane.height

    def position(r: np.ndarray, gain: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (px) on the half-line of gain x the road's inverse depth along rays r, and whether it
        can be used: not too small to measure (near the horizon), not too large for DIS (the image bottom)."""
        p = _position(np.maximum(r, 0.0) / np.float32(height) * np.float32(gain), m[2], norm, kt)
        return p, (p >= cfg.min_parallax_px) & (p <= max_px)

    def gated(r: np.ndarray) -> np.ndarray:
        """The floor of rays r (0 where it cannot be used)."""
        f, ok = position(r, 1.0 - cfg.margin)
        return np.where(ok, f, 0.0).astype(np.float32)

    # a standing block takes its foot's floor where DIS can follow that, else its own ray's
    floor = gated(ray) if foot_ray is None else np.maximum(gated(ray), gated(foot_ray))
    ceil = np.full(floor.shape, np.inf, np.float32)
    if foot_ray is not None and cfg.contact_ceiling:
        c, ok = position(foot_ray, 1.0 + cfg.margin)
        ceil = np.where((foot_ray > 0) & ok & (c > floor), c, np.inf).astype(np.float32)
    return floor, ceil


def _position(rho: np.ndarray, mz: np.ndarray, norm: np.ndarray, kt: np.ndarray) -> np.ndarray:
    """Position (px) on the static half-line of a point of inverse depth rho (units of |t| = 1)."""
    rho_p = rho / mz
    return rho_p * norm / (1.0 + rho_p * kt[2])
