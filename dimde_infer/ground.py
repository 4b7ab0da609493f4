"""Road plane from a depth map: metric scale from a known camera height, and a steady scale over time.

A monocular net's depth has an unknown global scale that also wobbles from frame to frame. The road
just ahead of a driving camera is a plane at a fixed distance below it, so fitting that plane in each
frame's depth (RANSAC over the back-projected pixels of the lower image, moving objects left out) gives
the camera's height in the depth's own units, h_fit. Rescaling by camera_height / h_fit makes the depth
metric (`--camera-height`); without a known height, rescaling to the clip's running height removes the
frame-to-frame scale wobble. The scale is smoothed in log space over time; a frame with no plane keeps
the running scale and is flagged, not guessed.

A car drives along its road, so in a video the direction of travel (from the ego-motion) lies in the
road plane: given it, the plane's normal is held perpendicular to it and the net's depth decides only
the sideways lean and the height. A net's road leans forward or back by several degrees where its depth
drifts with distance, and that lean, extrapolated to the camera, is what made the fitted height wrong.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from .errors import DimdeError
from .horizon import HorizonConfig, RoadDirection, plausible_road

if TYPE_CHECKING:   # annotations only: the motion package imports this module (motion.ground_bound, screen)
    from .motion.config import EgoMotion


@dataclass(frozen=True)
class GroundConfig:
    """Road-plane fit settings; rows as shares of the image height, angles in degrees, depths relative."""

    camera_height: float | None = None   # metres; None: keep the clip's own scale, only steadied
    enabled: bool = True                 # False: no plane fit (scale 1, nothing recorded)
    top: float = 0.55                    # rows below top * H (and below the principal point) are candidates
    max_samples: int = 2000              # pixels sampled for RANSAC
    iterations: int = 150                # RANSAC hypotheses
    inlier_tol: float = 0.04             # point-to-plane distance over the plane's height that counts as in
    # degrees between the plane's normal and the camera's down axis: a car's camera is mounted level
    # (roll ~0, pitch a few degrees) and roads climb under ~6 degrees, so a steeper plane is the net's
    # depth leaning, not the road (25 admitted a 17-degree roll on a KITTI frame and doubled its height)
    max_tilt: float = 10.0
    # degrees the normal may lean sideways (about the optical axis): camera roll plus road camber, each a
    # degree or two on a car, while the pitch (max_tilt) also carries the mount's angle and the grade.
    # A net's depth leans sideways where a road cannot (KITTI frames: 5-8 degrees, and the camera height
    # it gives 29-42% too high); None: max_tilt alone bounds it
    max_roll: float | None = 3.0
    # hold the normal perpendicular to the road's direction: its vanishing point in the frame (horizon.py),
    # else the ego-motion's direction of travel (videos); False: the net's depth alone sets the pitch
    use_travel: bool = True
    horizon: HorizonConfig = field(default_factory=HorizonConfig)
    min_inliers: float = 0.25            # share of the candidates the plane must explain
    # when no plane passes: one more fit at a looser tolerance / share (a net's road is noisier than 4%
    # of the height, and cars fill the lower image in traffic). Tuned on the KITTI raw drive (a plane in
    # 0 of 14 frames strict, 14 of 14 with the fallback), the KITTI odometry stereo frame (strict: SGBM
    # depth / ours 0.98) and generator tune seeds; None: strict only
    fallback_tol: float | None = 0.08
    fallback_min_inliers: float = 0.15
    momentum: float = 0.7                # log-scale EMA over frames (0: no smoothing)
    seed: int = 0

    def __post_init__(self) -> None:
        """One-line errors for values that cannot work."""
        if self.camera_height is not None and not (0.05 <= self.camera_height <= 50.0):
            raise DimdeError(f"camera height must be in 0.05..50 m, got {self.camera_height}")
        if not 0.0 <= self.momentum < 1.0:
            raise DimdeError(f"ground momentum must be in [0, 1), got {self.momentum}")
        if not 0.0 < self.top < 1.0 or not 0.0 < self.min_inliers < 1.0 or self.inlier_tol <= 0:
            raise DimdeError("ground config: top and min_inliers must be in (0, 1), inlier_tol > 0")
        if self.fallback_tol is not None and not (self.fallback_tol > 0 and 0.0 < self.fallback_min_inliers < 1.0):
            raise DimdeError("ground config: fallback_tol must be > 0 and fallback_min_inliers in (0, 1)")
        if not 0.0 < self.max_tilt < 90.0 or (self.max_roll is not None and not 0.0 <= self.max_roll < 90.0):
            raise DimdeError("ground config: max_tilt must be in (0, 90) degrees and max_roll in [0, 90)")


@dataclass(frozen=True)
class GroundFit:
    """A fitted road plane n . X = h in camera coordinates (X right, Y down, Z forward; n unit, pointing
    down), h in the depth's units; inlier share of the candidate pixels; candidate count."""

    normal: tuple[float, float, float]
    height: float
    inlier_share: float
    candidates: int
    fallback: bool = False               # found by the looser fallback fit
    travel: bool = False                 # the normal was held perpendicular to the direction of travel

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {"normal": [round(v, 5) for v in self.normal], "height": round(self.height, 5),
                "inlier_share": round(self.inlier_share, 4), "candidates": self.candidates,
                "fallback": self.fallback, "travel": self.travel}


def backproject(depth: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Camera-frame points float64 [N, 3] of pixels (rows, cols) with depth [H, W] (z) and K 3x3 (pixels)."""
    z = depth[rows, cols].astype(np.float64)
    x = (cols - K[0, 2]) / K[0, 0] * z
    y = (rows - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def along_travel(normal: tuple[float, float, float], t: np.ndarray) -> tuple[float, float, float]:
    """The road normal made perpendicular to the camera's direction of travel t [3] (the frame the normal is
    in; either sign; e.g. `travel_direction`): the car drives on the road, so the road plane contains t,
    which fixes the plane's pitch and puts its horizon through the epipole; its roll (about t) is kept."""
    n = np.asarray(normal, np.float64)
    u = np.asarray(t, np.float64) / max(float(np.linalg.norm(t)), 1e-12)
    n = n - float(n @ u) * u
    n /= max(float(np.linalg.norm(n)), 1e-12)
    return float(n[0]), float(n[1]), float(n[2])


def height_above_road(depth: np.ndarray, K: np.ndarray, fit: GroundFit, rows: np.ndarray,
                      cols: np.ndarray) -> np.ndarray:
    """Height of pixels (rows, cols) above the road plane, float64 [N], in camera heights (road = 0)."""
    pts = backproject(depth, K, rows, cols)
    n = np.asarray(fit.normal, dtype=np.float64)
    return (fit.height - pts @ n) / fit.height


def within_bounds(n: np.ndarray, cfg: GroundConfig) -> np.ndarray:
    """Whether unit normals n [..., 3] (pointing down, +Y) lie within cfg's tilt and roll bounds (bool [...])."""
    ok = n[..., 1] >= math.cos(math.radians(cfg.max_tilt))
    if cfg.max_roll is not None:
        ok &= np.abs(n[..., 0]) <= math.tan(math.radians(cfg.max_roll)) * n[..., 1]
    return ok


def _ransac_inliers(pts: np.ndarray, rng: np.random.Generator, iterations: int, cfg: GroundConfig,
                    tol: float, travel: np.ndarray | None = None) -> np.ndarray | None:
    """Inlier mask [N] of the best of `iterations` planes through random point triplets of pts [N, 3]
    (through point pairs and containing the unit direction `travel` [3] when given; normals within cfg's
    tilt and roll bounds; inlier: distance < tol x the plane's offset); all hypotheses scored at once.
    None if no sample gives a usable plane."""
    tri = pts[rng.integers(0, len(pts), size=(iterations, 3))]          # [I, 3 points, 3]
    second = tri[:, 2] - tri[:, 0] if travel is None else np.broadcast_to(travel, tri[:, 0].shape)
    n = np.cross(tri[:, 1] - tri[:, 0], second)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12                                                  # repeated or collinear points: none
    n = n[ok] / norm[ok, None]
    n *= np.where(n[:, 1] < 0, -1.0, 1.0)[:, None]                     # normals point down (+Y)
    off = np.einsum("ij,ij->i", n, tri[ok, 0])
    keep = within_bounds(n, cfg)
    n, off = n[keep], off[keep]
    if len(n) == 0:
        return None
    inl = np.abs(pts @ n.T - off) < tol * off                          # [N, I]
    return inl[:, int(np.argmax(inl.sum(0)))]


def travel_direction(ego: EgoMotion) -> np.ndarray | None:
    """Unit direction [3] the camera moved in, in the current frame's coordinates, from the pair's
    ego-motion (X_prev = R X_cur + t); None unless its essential-matrix pose was used."""
    if ego.mode != "essential" or ego.R is None or ego.t is None:
        return None
    d = np.asarray(ego.R, np.float64).T @ np.asarray(ego.t, np.float64)
    norm = float(np.linalg.norm(d))
    return None if norm < 1e-9 else d / norm


def travel_held_normal(normal: tuple[float, float, float], ego: EgoMotion | None,
                       cfg: HorizonConfig) -> tuple[float, float, float]:
    """The road normal turned to contain the camera's direction of travel (`along_travel` on
    `travel_direction`) when the pair's ego-motion gives one a road can have (`horizon.plausible_road`:
    a noisy pose at a crawl is not followed); the normal itself otherwise."""
    d = None if ego is None else travel_direction(ego)
    return normal if d is None or not plausible_road(d, cfg) else along_travel(normal, d)


def fit_ground(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None, cfg: GroundConfig,
               travel: np.ndarray | None = None) -> GroundFit | None:
    """RANSAC road plane in depth float32 [H, W] (any scale; 0 / non-finite invalid) with K 3x3 (pixels of
    depth's size); mask [H, W] (nonzero = moving object) is left out; travel: the unit direction of travel
    [3] (camera coordinates), which the plane then contains (cfg.use_travel). None when no plane explains
    enough, at the strict tolerance nor at the fallback one."""
    travel = travel if cfg.use_travel else None
    fit = _fit_plane(depth, K, mask, cfg, cfg.inlier_tol, cfg.min_inliers, travel)
    if fit is None and cfg.fallback_tol is not None:
        fit = _fit_plane(depth, K, mask, cfg, cfg.fallback_tol, cfg.fallback_min_inliers, travel)
        if fit is not None:
            fit = dataclasses.replace(fit, fallback=True)
    return fit if fit is None or travel is None else dataclasses.replace(fit, travel=True)


def _fit_plane(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None, cfg: GroundConfig, tol: float,
               min_inliers: float, travel: np.ndarray | None = None) -> GroundFit | None:
    """One RANSAC + least-squares plane fit at inlier tolerance `tol` (share of the height) needing a
    `min_inliers` share of the candidates (see `fit_ground`)."""
    h, w = depth.shape
    row0 = int(max(cfg.top * h, K[1, 2] + 0.02 * h))
    valid = np.isfinite(depth) & (depth > 0)
    valid[:row0] = False
    if mask is not None:
        valid &= mask == 0
    rows, cols = np.nonzero(valid)
    if rows.size < 50:
        return None
    rng = np.random.default_rng(cfg.seed)
    if rows.size > cfg.max_samples:
        pick = rng.choice(rows.size, cfg.max_samples, replace=False)
        rows, cols = rows[pick], cols[pick]
    pts = backproject(depth, K, rows, cols)
    best = _ransac_inliers(pts, rng, cfg.iterations, cfg, tol, travel)
    if best is None or int(best.sum()) < min_inliers * len(pts):
        return None
    n, off = _refit(pts[best], travel)
    if n[1] < 0:
        n = -n
        off = -off
    if off <= 0 or not within_bounds(n, cfg):
        return None
    share = float((np.abs(pts @ n - off) < tol * off).mean())
    return GroundFit(normal=(float(n[0]), float(n[1]), float(n[2])), height=off, inlier_share=share,
                     candidates=int(len(pts)))


def _refit(q: np.ndarray, travel: np.ndarray | None) -> tuple[np.ndarray, float]:
    """Least-squares plane (unit normal [3], offset) through inlier points q [N, 3]; with a unit travel
    direction [3], the best plane containing that direction (a line fit in the plane normal to it)."""
    c = q.mean(0)
    d = q - c
    if travel is None:
        n = np.linalg.svd(d, full_matrices=False)[2][-1]
    else:
        basis = np.linalg.svd(travel[None, :])[2][1:]                   # [2, 3] orthonormal, normal to travel
        v = np.linalg.svd(d @ basis.T, full_matrices=False)[2][-1]      # the line's normal in that plane
        n = v @ basis
    return n, float(n @ c)


class GroundScale:
    """Per-clip running scale from the road plane: metric with a camera height, else the clip's own."""

    def __init__(self, cfg: GroundConfig) -> None:
        self.cfg = cfg
        self._log_scale: float | None = None
        self._ref_height: float | None = None

    def reset(self) -> None:
        """Start of a new clip."""
        self._log_scale = None
        self._ref_height = None

    def state(self) -> dict[str, float | None]:
        """The running values, exact (JSON floats round-trip): what a resumed run restores."""
        return {"log_scale": self._log_scale, "ref_height": self._ref_height}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Continue from `state()` of the frame before (e.g. read back from frames.jsonl on --resume)."""
        self._log_scale = None if state.get("log_scale") is None else float(state["log_scale"])
        self._ref_height = None if state.get("ref_height") is None else float(state["ref_height"])

    def step(self, depth: np.ndarray, K: np.ndarray, keep_out: np.ndarray | None, road: RoadDirection | None,
             ego: EgoMotion | None) -> tuple[dict[str, Any], float]:
        """Fit this frame's plane in depth float32 [H, W] with K (pixels of depth's size) outside keep_out,
        containing the road's direction (its vanishing point, else the ego-motion's travel; when no plane
        contains it, the free fit), and update the running scale: (the frame's JSON record, the scale)."""
        travel = None if ego is None else travel_direction(ego)
        tries = [("vanishing_point", None if road is None else road.direction),
                 ("ego_motion", travel if travel is not None and plausible_road(travel, self.cfg.horizon) else None)]
        tries = [(name, d) for name, d in tries if d is not None and self.cfg.use_travel] + [(None, None)]
        fit, source = None, None
        for source, direction in tries:
            fit = fit_ground(depth, K, keep_out, self.cfg, direction)   # no plane along it: the next, then free
            if fit is not None:
                break
        scale, used = self.update(fit)
        state = self.state()             # exact: --resume restores it from frames.jsonl (`restore`)
        if fit is None:
            return {"found": False, "scale": scale, "state": state}, scale
        extra = {"travel_source": source if fit.travel else None}
        if road is not None:
            extra["vanishing_point"] = [round(road.point[0], 2), round(road.point[1], 2)]
        return {"found": True, **fit.to_dict(), **extra, "used": used, "scale": round(scale, 6),
                "camera_height": round(fit.height * scale, 4), "state": state}, scale

    def update(self, fit: GroundFit | None) -> tuple[float, bool]:
        """(scale to multiply this frame's depth by, whether this frame's plane was used)."""
        if fit is None:
            return (1.0 if self._log_scale is None else math.exp(self._log_scale)), False
        if self.cfg.camera_height is not None:
            target = self.cfg.camera_height
        else:
            if self._ref_height is None:
                self._ref_height = fit.height
            target = self._ref_height
        log_s = math.log(target / fit.height)
        if self._log_scale is None:
            self._log_scale = log_s
        else:
            m = self.cfg.momentum
            self._log_scale = m * self._log_scale + (1 - m) * log_s
        return math.exp(self._log_scale), True


def run_summary(g: GroundConfig, records: list[Mapping[str, Any]]) -> dict[str, Any] | None:
    """Road-plane scale over a run (summary.json's `ground`) from its frames' records (`GroundScale`'s,
    frames.jsonl): camera height asked for, frames with a plane, median fitted height and inlier share,
    a warning when most planes are fallback fits; None when the road-plane scale is off."""
    if not g.enabled:
        return None
    found = [r for r in records if r.get("found")]
    med = (lambda k: round(float(np.median([r[k] for r in found])), 4) if found else None)
    loose = sum(bool(r.get("fallback")) for r in found)
    out = {"camera_height_m": g.camera_height, "metric": g.camera_height is not None,
            "frames": len(records), "frames_with_plane": len(found), "frames_without_plane": len(records) - len(found),
            "frames_with_fallback_plane": loose,
            "frames_with_travel_plane": sum(bool(r.get("travel")) for r in found),
            "median_camera_height": med("camera_height"), "median_inlier_share": med("inlier_share"),
            "median_plane_height_model_units": med("height"),
            "note": ("depth scaled so the fitted road plane lies camera_height_m below the camera" if g.camera_height
                     else "depth scaled to the clip's first road-plane height (steady scale, not metric)")}
    if found and 2 * loose > len(found):
        # the net's road is not a plane: the scale holds where the fit's inliers are (near the camera)
        out["warning"] = (f"the depth's road fits a plane only at the looser tolerance on {loose} of {len(found)} "
                          f"frames (median inlier share {out['median_inlier_share']:.2f}): the scale holds near the "
                          f"camera, the depth farther along the road may be compressed or stretched")
    return out
