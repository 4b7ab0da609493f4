"""Growing declared objects over their own depth: a motion test's blocks rarely cover a whole mover.

The flow and photometric tests fire where a mover's image motion shows: its textured edges, the side
whose parallax is largest, the blocks the threshold lets through. A box car's flat face, a same-speed
car's inside or a slow car's far half stay below the threshold, so a found object is often a sliver of
the mover (generator tune seeds 20003-20005, depth-aware masks: a found object covers 30-45% of its
mover). The static depth already draws the mover as one surface standing on the road (or, where the
net dug a hole, as one too-far surface below the road's plane): each object takes the pixels connected
to it, through no other object, whose inverse depth lies within `tol` of its own median, inside its box
grown by `margin` of its size, and never the road (pixels within `road_tol` camera heights of the
fitted plane, above or below it), so the growth cannot run along the road it stands on. The runtime
grows the declared objects (after persistence and the bonnet cut) at the labels' size, the net size.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dimde_infer.ground import GroundFit, height_above_road

from .config import MotionObject
from .rigid import inverse_depth
from .segment import objects_from_labels


@dataclass(frozen=True)
class GrowConfig:
    """Object growth settings: tolerances relative (inverse depth) or in camera heights, margins as a
    share of the object's box size, with a floor in pixels of the labels' grid."""

    # True: every declared object grows; None: those of the depth-aware masks only (the default before:
    # growth had grown the flow-only masks' false blobs on the Udacity clip). Flow-only masks measured
    # with and without growth: generator tune seeds 20003-20005 (`dimde-eval --no-depth-gate`) mask IoU
    # 0.269 -> 0.310 mixed, higher precision and recall in each of the ten scenarios; the Udacity clip 8 ->
    # 11 of 30 labelled cars found (near 8 -> 11 of 14) at 0.16 -> 0.29% of the frame outside them; the
    # KITTI raw drive 0 -> 0 of 32 at 0.49 -> 0.51%, YOLOP's clip 0 -> 0 of 19 at 0.38 -> 0.44%
    enabled: bool | None = True
    tol: float = 0.1          # relative inverse-depth tolerance around the object's median
    margin: float = 0.5       # the box grows by this share of its width / height on each side ...
    min_margin_px: int = 3    # ... and at least this many pixels; downwards only by below_px: a mover's
    below_px: int = 2         # foot is what the tests see best (the road bound), and below it lies road
    road_tol: float = 0.08    # pixels within this many camera heights of the road plane are never taken ...
    max_height: float = 2.5   # ... nor those higher than this above it (tree tops, buildings behind)
    max_ratio: float = 2.0    # an object grows ring by ring up to this multiple of its detected area


def _grown_box(bbox: tuple[int, int, int, int], hw: tuple[int, int], cfg: GrowConfig) -> tuple[int, int, int, int]:
    """(xa, ya, xb, yb), exclusive ends: the inclusive bbox grown by its margins, clipped to the grid hw."""
    x0, y0, x1, y1 = bbox
    mx = max(cfg.min_margin_px, int(cfg.margin * (x1 - x0 + 1) + 0.5))
    my = max(cfg.min_margin_px, int(cfg.margin * (y1 - y0 + 1) + 0.5))
    return max(0, x0 - mx), max(0, y0 - my), min(hw[1], x1 + mx + 1), min(hw[0], y1 + cfg.below_px + 1)


def _free(depth: np.ndarray, inv: np.ndarray, K: np.ndarray, plane: GroundFit, box: tuple[int, int, int, int],
          cfg: GrowConfig) -> np.ndarray:
    """bool [yb - ya, xb - xa]: the box's pixels growth may take (known depth, off the road, under max_height)."""
    xa, ya, xb, yb = box
    free = inv[ya:yb, xa:xb] > 0
    rows, cols = np.nonzero(free)
    up = height_above_road(depth, K, plane, rows + ya, cols + xa)
    free[rows, cols] = (np.abs(up) > cfg.road_tol) & (up < cfg.max_height)
    return free


def _geodesic_growth(seed: np.ndarray, allowed: np.ndarray, max_ratio: float) -> np.ndarray:
    """bool [h, w]: seed grown ring by ring (4-connected steps) inside `allowed`, until it stops changing
    or would exceed max_ratio x the seed's area (the last ring that fits is kept)."""
    cap = max_ratio * np.count_nonzero(seed)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    cur, ok = seed.astype(np.uint8), allowed.astype(np.uint8)
    while True:
        nxt = cv2.dilate(cur, cross) & ok
        n = np.count_nonzero(nxt)
        if n > cap or n == np.count_nonzero(cur):
            return cur > 0
        cur = nxt


def grow_objects(labels: np.ndarray, objects: list[MotionObject], depth: np.ndarray, K: np.ndarray,
                 plane: GroundFit, cfg: GrowConfig) -> tuple[np.ndarray, list[MotionObject]]:
    """Each object grown over the depth-consistent, off-road pixels connected to it: (labels int32 [H, W],
    objects with areas and boxes recounted; labels and order kept; a pixel goes to the first object
    that reaches it, and no object grows through another). depth float32 [H, W] (the static depth, any
    global scale; <= 0 or NaN unknown), K 3x3 in its pixels, plane: the road plane in that depth."""
    if not objects:
        return labels, objects
    d = np.asarray(depth, dtype=np.float32)
    inv = inverse_depth(d)
    out = labels.copy()
    for ob in objects:
        box = _grown_box(ob.bbox, labels.shape, cfg)
        xa, ya, xb, yb = box
        view = out[ya:yb, xa:xb]
        own = view == ob.label
        free = _free(d, inv, K, plane, box, cfg)
        seen = own & free
        if not seen.any():
            continue
        ref = float(np.median(inv[ya:yb, xa:xb][seen]))
        cand = free & (np.abs(inv[ya:yb, xa:xb] - ref) <= cfg.tol * ref) & (view == 0)
        view[_geodesic_growth(own, own | cand, cfg.max_ratio) & (view == 0)] = ob.label
    return out, objects_from_labels(out, [o.label for o in objects])
