"""Nearer static surfaces: depth-path objects that a static surface nearer than the depth says explains.

A net's depth misses thin near structures (a lamp post a few pixels wide before a wall takes the wall's
depth), and the photometric test then flags the post and the wall beside it: the rigid warp at the
wall's depth misplaces the post. Such a region is explained by the same warp at a larger inverse depth
(a surface nearer by a factor f, its match further along the epipolar line), and a static surface
stands on the road where the road is as near as it: the first road pixel below it in each column has
its inverse depth, f times the depth's there (road ratio f). Oncoming traffic is explained by a nearer
surface too (f about 2 at the camera's speed: twice the parallax), but the road below it is at its
depth (road ratio 1). So the road decides between the two hypotheses, the surface's (ratio f) and the
depth's own (ratio 1), by the nearer in log: factors up to the road ratio squared are allowed
(`largest_factor`). An object that the warp at its depth does not explain (mean error over the
photometric test's threshold) but the warps at its depth and at one allowed factor do, each pixel by
the better of the two (a post and the wall beside it often make one object), is dropped; one with too
little road below it, or one its depth already explains (the depth-free test's), is kept.
"""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from .config import MotionObject, NearerConfig
from .ground_bound import RoadHint
from .photometric import _rigid_warps, _window_error, box_grid


def largest_factor(road_ratio: float) -> float:
    """Largest inverse-depth factor f the road below allows (unitless): its ratio (`road_below_ratio`)
    must lie nearer in log to the surface's hypothesis (f) than to the depth's own (1):
    |log(road_ratio / f)| <= |log road_ratio|, for f >= 1 and road_ratio >= 1: f <= road_ratio ** 2."""
    return road_ratio * road_ratio


def _box_error(prev_img: np.ndarray, cur_img: np.ndarray, inv: np.ndarray, H: np.ndarray, kt: np.ndarray,
               box: tuple[int, int, int, int], factor: float, depth_tol: float, smooth_px: int) -> np.ndarray:
    """Rigid-warp error (grey levels) of the box (x0, y0, x1, y1 inclusive, px) with its inverse depth
    inv [H, W] times `factor`, box-filtered over smooth_px: float32 [y1 - y0 + 1, x1 - x0 + 1]."""
    x0, y0, x1, y1 = box
    xc, yc = box_grid(x0, y0, x1 + 1, y1 + 1)
    warps, _, _ = _rigid_warps(prev_img, H, kt, inv[y0:y1 + 1, x0:x1 + 1] * np.float32(factor), xc, yc, depth_tol)
    err = _window_error(np.ascontiguousarray(cur_img[y0:y1 + 1, x0:x1 + 1]), warps).astype(np.float32)
    if smooth_px > 1:
        err = cv2.blur(err, (smooth_px, smooth_px))
    return err


def road_below_ratio(labels: np.ndarray, obj: MotionObject, inv: np.ndarray, road: np.ndarray,
                     min_columns: int) -> float | None:
    """Median over the object's columns of the first road pixel's inverse depth below its lowest pixel
    over the object's own (its median in that column; unitless: 1, the road there is at the object's
    depth; 2, twice as near), or None with fewer than min_columns such columns. labels int [H, W], inv
    float32 [H, W] (1 / depth units), road bool [H, W]."""
    x0, y0, x1, y1 = obj.bbox
    inside = labels[y0:y1 + 1, x0:x1 + 1] == obj.label
    cols = inside.any(axis=0)
    low = y0 + inside.shape[0] - 1 - np.argmax(inside[::-1], axis=0)            # lowest object row
    rows = np.arange(labels.shape[0])[:, None]
    below = road[:, x0:x1 + 1] & (rows > low[None, :])
    found = cols & below.any(axis=0)
    if np.count_nonzero(found) < min_columns:
        return None
    first = np.argmax(below, axis=0)                                              # first road row below
    road_inv = inv[first, np.arange(x0, x1 + 1)]
    obj_inv = np.nanmedian(np.where(inside, inv[y0:y1 + 1, x0:x1 + 1], np.nan)[:, found], axis=0)
    road_inv = road_inv[found]
    ok = (road_inv > 0) & (obj_inv > 0)
    if np.count_nonzero(ok) < min_columns:
        return None
    return float(np.median(road_inv[ok] / obj_inv[ok]))


def drop_nearer_static(prev_img: np.ndarray, cur_img: np.ndarray, inv: np.ndarray, K: np.ndarray, R: np.ndarray,
                       t_depth: np.ndarray, labels: np.ndarray, objects: list[MotionObject], threshold: float,
                       depth_tol: float, road: RoadHint | None,
                       cfg: NearerConfig) -> tuple[np.ndarray, list[MotionObject]]:
    """The objects but those a nearer static surface standing on the road explains (module docstring):
    (labels int32 [H, W], objects), the others' labels and boxes unchanged.

    prev_img, cur_img uint8 [H, W](, 3); inv float32 [H, W] the depth's inverse (1 / depth units); K 3x3
    (px), R, t_depth the depth path's pose (X_prev = R X_cur + t, t in the depth's units); threshold the
    photometric test's (grey levels, block mean), depth_tol its relative depth tolerance; road: the
    depth's road plane hint (any size), None: every object kept.
    """
    if not cfg.enabled or road is None or not objects:
        return labels, objects
    h, w = labels.shape
    on_road = cv2.resize(road.road.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST) > 0.5
    H = K @ R @ np.linalg.inv(K)
    kt = K @ np.asarray(t_depth, dtype=np.float64)
    keep: list[MotionObject] = []
    for o in objects:
        ratio = road_below_ratio(labels, o, inv, on_road, cfg.min_columns)
        allowed = () if ratio is None else tuple(f for f in cfg.factors if f <= largest_factor(ratio))
        if allowed:
            inside = labels[o.bbox[1]:o.bbox[3] + 1, o.bbox[0]:o.bbox[2] + 1] == o.label
            own, *nearer = [_box_error(prev_img, cur_img, inv, H, kt, o.bbox, f, depth_tol, cfg.smooth_px)
                            for f in (1.0,) + allowed]
            # each pixel by its depth or by the nearer surface (a post and the wall beside it in one object)
            errs = [float(own[inside].mean())] + [float(np.minimum(own, e)[inside].mean()) for e in nearer]
            best = int(np.argmin(errs))
            if errs[0] >= threshold > errs[best]:
                continue          # its depth fails, a static surface the road allows with it explains it
        keep.append(o)
    if len(keep) == len(objects):
        return labels, objects
    return _relabelled(labels, keep)


def _relabelled(labels: np.ndarray, keep: list[MotionObject]) -> tuple[np.ndarray, list[MotionObject]]:
    """Labels int32 [H, W] with only the kept objects, numbered 1..k in their order, and their objects."""
    lut = np.zeros(int(labels.max()) + 1, np.int32)
    for k, o in enumerate(keep, start=1):
        lut[o.label] = k
    return lut[labels], [replace(o, label=k) for k, o in enumerate(keep, start=1)]
