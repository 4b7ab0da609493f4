"""Screening detected objects against the road plane: markings, shadows and sky are not movers.

The motion tests flag pixels whose image motion the static depth does not explain. Where that depth is
slightly wrong on flat, weakly textured ground, lane markings and shadows light up (they sit on the road
and move fast in the image); where it is wrong in the sky or the tree tops, blobs appear there. Two
facts of driving scenes sort them out, once the road plane n . X = h is fitted in the static depth
(`dimde_infer.ground.fit_ground`, camera frame X right, Y down, Z forward):

- a mover stands on the ground: the lowest row of its blob lies below the horizon, the image of the
  plane's vanishing line (row v_h(u) where n . K^-1 [u, v, 1] = 0), held through the camera's direction
  of travel where the pair's ego-motion gives a plausible one (the car drives on its road; a net's
  leaning depth of a real frame pitches and rolls its plane until the horizon leaves the image: KITTI
  raw, the overpass's blobs);
- a mover rises above the ground: the height of its pixels above the road, (h - n . X) / h in units
  of the camera height, reaches more than a marking's or a shadow's (about 0) at its upper pixels;
- and what lies on the road is not part of it: a kept object loses its pixels within `trim_road` camera
  heights of the plane (the road the flow smeared it onto, its shadow, the markings beside it).

Without a fitted plane (no road in view, or a depth the fit does not trust) nothing is dropped. Everything is computed at the size of the labels (the net size at run time).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from dimde_infer.ground import GroundConfig, GroundFit, fit_ground, height_above_road, travel_held_normal

from .config import EgoMotion, MotionObject, MotionResult
from .grow import GrowConfig, grow_objects
from .segment import keep_objects, objects_from_labels


@dataclass(frozen=True)
class ScreenConfig:
    """Object screening settings: margins as shares of the image height, heights in camera heights."""

    enabled: bool = True
    horizon_margin: float = 0.03   # a blob whose lowest row is above horizon - margin x H is not a mover
    flat_height: float = 0.15  # a blob whose pixels rise less than this above the road lies on it ...
    flat_percentile: float = 90.0  # ... measured at this percentile of its pixels' heights
    snap_road: float = 0.08        # depth-aware masks: road pixels (within this many camera heights of the
                                   # plane) take the plane's exact depth for the rigid test; 0 = off
    # kept objects lose their pixels within this many camera heights of the plane (DIS smears a mover's
    # flow onto the road below it; tune seeds: mixed-scenario precision 0.53 -> 0.85); 0 = off
    trim_road: float = 0.08
    # the road-plane fit (its camera_height / momentum are not used here: only the plane is); strict
    # only and up to 25 degrees of tilt: screening was tuned on those planes (Udacity clip: outside-the-
    # cars mask 0.38% with them, 1.21% at the metric fit's 10 degrees), and no plane means nothing is dropped
    ground: GroundConfig = field(default_factory=lambda: GroundConfig(fallback_tol=None, max_tilt=25.0, max_roll=None))
    # the horizon test's plane normal turned to contain the direction of travel (`ground.travel_held_normal`,
    # with `ground.horizon`'s bounds on a road's direction); False: the fitted plane's own horizon
    hold_travel: bool = True
    # declared objects then grow over their own depth, off the road (`grow_motion`, motion.grow)
    grow: GrowConfig = field(default_factory=GrowConfig)


@dataclass(frozen=True)
class ScreenResult:
    """Labels int32 [H, W] relabelled 1..k after screening, the kept objects, the plane, and what was
    dropped: {"sky": n, "flat": n}."""

    labels: np.ndarray
    objects: list[MotionObject]
    plane: GroundFit | None
    dropped: dict[str, int]


def horizon_rows(fit: GroundFit | None, K: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Row (pixels, float64) of the road plane's vanishing line at columns `cols`; cy without a plane."""
    cols = np.asarray(cols, dtype=np.float64)
    if fit is None or abs(fit.normal[1]) < 1e-6:
        return np.full(cols.shape, K[1, 2])
    n0, n1, n2 = fit.normal
    # n . [(u - cx) / fx, (v - cy) / fy, 1] = 0, solved for v
    return K[1, 2] - K[1, 1] * (n2 + n0 * (cols - K[0, 2]) / K[0, 0]) / n1


def road_horizon(depth: np.ndarray, K: np.ndarray, objects: np.ndarray, cfg: GroundConfig,
                 plane: GroundFit | None = None) -> np.ndarray | None:
    """Row (pixels of depth's size, float64 [W]) of the road plane's vanishing line per column, for DSA's
    ground-contact samples (`dsa.contact_log_ratios`): `plane` when given, else a plane fitted in depth
    float [H, W] (metres) with K 3x3 (pixels) without the objects (bool [H, W]); None without a plane.
    The runtime (`DepthEngine._foot_horizon`) and the training L_scale (`dimde_models.losses`) both call it."""
    plane = plane if plane is not None else fit_ground(depth, K, objects, cfg)
    return None if plane is None else horizon_rows(plane, K, np.arange(depth.shape[1]))


def plane_depth(fit: GroundFit, K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Depth (z, the fit's units) of the road plane at every pixel, float32 [H, W]; 0 at and above the horizon."""
    h, w = hw
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    n0, n1, n2 = fit.normal
    denom = n0 * (u - K[0, 2]) / K[0, 0] + n1 * (v - K[1, 2]) / K[1, 1] + n2   # n . K^-1 [u, v, 1]
    z = np.where(denom > 1e-6, fit.height / np.maximum(denom, 1e-6), 0.0)
    return z.astype(np.float32)


def snap_to_road(depth: np.ndarray, K: np.ndarray, fit: GroundFit, tol: float) -> np.ndarray:
    """depth float32 [H, W] with the pixels within tol camera heights of the road plane set to the plane's
    exact depth (the road's depth without the net's noise); other pixels unchanged."""
    z = plane_depth(fit, K, depth.shape)
    rows, cols = np.nonzero((z > 0) & np.isfinite(depth) & (depth > 0))
    out = np.array(depth, dtype=np.float32, copy=True)
    above = height_above_road(depth, K, fit, rows, cols)
    near = np.abs(above) < tol
    out[rows[near], cols[near]] = z[rows[near], cols[near]]
    return out


def road_snapped(depth: np.ndarray, K: np.ndarray, cfg: ScreenConfig) -> np.ndarray:
    """The depth the depth-aware motion test uses: road pixels on the plane fitted in depth float32
    [H, W] (K 3x3 in its pixels), per cfg.snap_road; depth itself when off or when no plane is found."""
    if not cfg.enabled or cfg.snap_road <= 0:
        return depth
    fit = fit_ground(depth, K, None, cfg.ground)
    return depth if fit is None else snap_to_road(depth, K, fit, cfg.snap_road)


def screen_objects(labels: np.ndarray, objects: list[MotionObject], depth: np.ndarray, K: np.ndarray,
                   cfg: ScreenConfig, plane: GroundFit | None = None, ego: EgoMotion | None = None) -> ScreenResult:
    """Drop objects that float above the horizon or lie flat on the road.

    labels int [H, W] (0 = static), depth float32 [H, W] (the static depth, any global scale), K 3x3 in
    pixels of that size; `plane` a road plane already fitted to this depth (else it is fitted here,
    leaving the objects out); `ego` the pair's ego-motion, whose direction of travel the horizon holds
    (cfg.hold_travel).
    """
    h = labels.shape[0]
    if plane is None:
        plane = fit_ground(depth, K, labels > 0, cfg.ground)
    horizon = plane
    if plane is not None and cfg.hold_travel:
        horizon = replace(plane, normal=travel_held_normal(plane.normal, ego, cfg.ground.horizon))
    keep: list[int] = []
    dropped = {"sky": 0, "flat": 0}
    for ob in objects:
        x0, _, x1, y1 = ob.bbox
        if horizon is not None and y1 < horizon_rows(horizon, K, np.array([0.5 * (x0 + x1)]))[0] - cfg.horizon_margin * h:
            dropped["sky"] += 1
            continue
        if plane is not None:
            rows, cols = np.nonzero(labels == ob.label)
            ok = np.isfinite(depth[rows, cols]) & (depth[rows, cols] > 0)
            if ok.any():
                above = height_above_road(depth, K, plane, rows[ok], cols[ok])
                if abs(float(np.percentile(above, cfg.flat_percentile))) < cfg.flat_height:
                    dropped["flat"] += 1
                    continue
        keep.append(ob.label)
    new, kept = keep_objects(labels, objects, keep)
    if plane is not None and cfg.trim_road > 0 and kept:
        new, kept = _trim_road(new, kept, depth, K, plane, cfg.trim_road)
    return ScreenResult(new, kept, plane, dropped)


def _trim_road(labels: np.ndarray, objects: list[MotionObject], depth: np.ndarray, K: np.ndarray, plane: GroundFit,
               tol: float) -> tuple[np.ndarray, list[MotionObject]]:
    """Labels int32 [H, W] without the object pixels whose depth lies within tol camera heights of the
    road plane, relabelled 1..k (an object left with no pixel is gone), and their objects (`objects`
    themselves when nothing lies on the road)."""
    rows, cols = np.nonzero(labels > 0)
    d = depth[rows, cols]
    ok = np.isfinite(d) & (d > 0)
    on_road = np.zeros(rows.shape, bool)
    on_road[ok] = np.abs(height_above_road(depth, K, plane, rows[ok], cols[ok])) < tol
    if not on_road.any():
        return labels, objects
    out = labels.copy()
    out[rows[on_road], cols[on_road]] = 0
    present = [int(v) for v in np.unique(out) if v > 0]
    lut = np.zeros(int(labels.max()) + 1, dtype=np.int32)
    lut[present] = np.arange(1, len(present) + 1, dtype=np.int32)
    out = lut[out]
    return out, objects_from_labels(out)


def screen_motion(motion: MotionResult, depth: np.ndarray, K: np.ndarray, cfg: ScreenConfig,
                  ego: EgoMotion | None = None) -> tuple[MotionResult, GroundFit | None]:
    """`motion` (at the size of depth float32 [H, W], K 3x3 in its pixels) without the screened objects,
    and the road plane it was screened on (None: no plane, nothing dropped); `ego`: the pose of the pair
    the masks came from (default motion.ego), whose travel the sky test's horizon holds."""
    res = screen_objects(motion.labels, motion.objects, depth, K, cfg, ego=motion.ego if ego is None else ego)
    if res.objects is motion.objects:
        return motion, res.plane
    return replace(motion, labels=res.labels, objects=res.objects, mask=(res.labels > 0).astype(np.uint8)), res.plane


def grows(cfg: ScreenConfig, motion_depth: bool) -> bool:
    """Whether the runtime grows objects: with screening on, cfg.grow.enabled, or when it is None the
    depth-aware masks only."""
    return cfg.enabled and (motion_depth if cfg.grow.enabled is None else cfg.grow.enabled)


def with_grow(cfg: ScreenConfig, grow: bool | None) -> ScreenConfig:
    """cfg with growth switched on or off as a command line asked (None: cfg's own setting)."""
    return cfg if grow is None else replace(cfg, grow=replace(cfg.grow, enabled=grow))


def grow_motion(motion: MotionResult, depth: np.ndarray, K: np.ndarray, cfg: ScreenConfig,
                plane: GroundFit | None = None) -> MotionResult:
    """`motion` (at the size of depth float32 [H, W], K 3x3 in its pixels) with each object grown over its
    depth-consistent, off-road pixels (`motion.grow`) on `plane` (the screening's; fitted here around the
    objects when None, e.g. for a track coasting through a frame that detected nothing); the runtime
    calls it after persistence, which judges the detections themselves; unchanged without a plane."""
    if not motion.objects:
        return motion
    plane = plane if plane is not None else fit_ground(depth, K, motion.labels > 0, cfg.ground)
    if plane is None:
        return motion
    labels, objects = grow_objects(motion.labels, motion.objects, depth, K, plane, cfg.grow)
    return replace(motion, labels=labels, objects=objects, mask=(labels > 0).astype(np.uint8))
