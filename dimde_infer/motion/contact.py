"""Ground contact: where in the image each object seen in a depth map stands on the road.

A static surface standing on the road at the foot row v_f of its column is at the road's depth there,
whatever its own row: its inverse depth is the road's at v_f (a pole, a wall, a parked car; Sec. "ground
contact" of issue #11). The road's bound on static parallax (`ground_bound`) uses a pixel's own ray, which
above the foot meets the road far behind the object, so it sees only an object's lowest rows; with the
foot, every pixel of an object that stands on the road is bounded by the road's parallax at its foot.

Which pixels stand at a foot comes from the depth map: scanning each column upwards from a road pixel
(within `tol` camera heights of the plane), the pixels whose inverse depth stays within `contact_tol`
(relative) of the foot pixel's belong to what stands there (its face towards the camera); the first pixel that
does not (the sky, a farther building seen over a car's roof) ends the run. The depth is used only to
say which pixels stand where, never for how far they are: that comes from the road plane.
"""
from __future__ import annotations

import numpy as np

from dimde_infer.ground import GroundFit


def foot_rows(depth: np.ndarray, K: np.ndarray, fit: GroundFit, road: np.ndarray, contact_tol: float,
              min_ray: float) -> np.ndarray:
    """Row (pixels of depth, float32 [H, W]) of the road pixel below that each pixel stands on; NaN for
    road pixels, pixels standing on nothing in view, and feet nearer the horizon than min_ray (n . K^-1 x).
    contact_tol: relative inverse-depth difference from the foot pixel's that still stands there.

    depth float32 [H, W] (any scale; <= 0 or non-finite unknown), K 3x3 in its pixels, fit the road plane
    in that depth (its height in the depth's units), road float32 / bool [H, W] (1 = on the plane)."""
    h, w = depth.shape
    n0, n1, n2 = fit.normal
    u = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    good = np.isfinite(depth) & (depth > 0)
    inv = np.where(good, 1.0 / np.where(good, depth, 1.0), 0.0)
    on_road = road > 0
    out = np.full((h, w), np.nan, np.float32)
    foot = np.full(w, np.nan)
    foot_inv = np.zeros(w)                # the depth's own inverse depth at the foot pixel
    for v in range(h - 1, -1, -1):
        ray = n0 * u + n1 * (v - K[1, 2]) / K[1, 1] + n2       # n . K^-1 [u, v, 1]
        r = on_road[v]
        # a road pixel is a new foot (when it is far enough below the horizon to bound anything). An
        # object's lowest rows pass the road's tolerance too, so the foot may sit a little up the object:
        # what stands is judged against the foot pixel's own depth, not the plane's there
        new = r & (ray > min_ray) & good[v]
        foot = np.where(r, np.where(new, float(v), np.nan), foot)
        foot_inv = np.where(new, inv[v], np.where(r, 0.0, foot_inv))
        stands = ~r & np.isfinite(foot) & good[v] & (np.abs(inv[v] / np.maximum(foot_inv, 1e-12) - 1.0) < contact_tol)
        out[v] = np.where(stands, foot, np.nan)
        foot = np.where(r | stands, foot, np.nan)               # a pixel that does not stand ends the run
    return out
