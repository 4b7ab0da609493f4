"""Ego-motion from the flow: essential matrix by RANSAC, its cheirality-voted pose (R, t up to scale)."""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError
from .config import EgoMotion, MotionConfig
from .residual import _structure_tensor


def corner_strength(gray: np.ndarray) -> np.ndarray:
    """Square root of the smaller eigenvalue of the block-mean structure tensor of grey uint8 [H, W]
    (residual.py's): float32 [H, W], grey levels / px; large only where the image varies in two
    directions (a corner)."""
    sxx, sxy, syy = _structure_tensor(gray, 1)
    lam = 0.5 * (sxx + syy - np.sqrt((sxx - syy) ** 2 + 4.0 * sxy * sxy))
    return np.sqrt(np.maximum(lam, 0.0))


def _grid_correspondences(flow: np.ndarray, cfg: MotionConfig, gray: np.ndarray | None = None,
                          corners: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Grid points in cur and their flow end points in prev: two float64 [N, 2] arrays (pixels); with
    cur's grey image uint8 [H, W] (or its `corner_strength`, float32 [H, W], computed once for several
    flows into the same frame), only the points at corners (cfg.corner_texture)."""
    h, w = flow.shape[:2]
    b, s = cfg.border_px, max(1, cfg.grid_step)
    ys, xs = np.mgrid[b:max(b + 1, h - b):s, b:max(b + 1, w - b):s]
    ys, xs = ys.ravel(), xs.ravel()
    for name, im in (("grey image", gray), ("corner strength", corners)):
        if im is not None and im.shape[:2] != (h, w):
            raise InputError(f"{name} {im.shape[:2]} and flow {(h, w)} must have the same size")
    if corners is None and gray is not None and cfg.corner_texture > 0 and len(ys) > 0:
        corners = corner_strength(gray)
    if corners is not None and cfg.corner_texture > 0 and len(ys) > 0:
        keep = corners[ys, xs] >= cfg.corner_texture
        ys, xs = ys[keep], xs[keep]
    f = flow[ys, xs].astype(np.float64)
    p_cur = np.stack([xs, ys], axis=1).astype(np.float64)
    p_prev = p_cur + f
    inside = (p_prev[:, 0] >= 0) & (p_prev[:, 0] <= w - 1) & (p_prev[:, 1] >= 0) & (p_prev[:, 1] <= h - 1)
    return p_cur[inside], p_prev[inside]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of [N, 3] arrays (or a [3] vector with an [N, 3] array)."""
    a, b = np.broadcast_arrays(a, b)
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _depth_signs(R: np.ndarray, t: np.ndarray, x_cur: np.ndarray, x_prev: np.ndarray) -> tuple[int, int]:
    """For X_prev = R X_cur + t and normalised points [N, 3]: (points in front of both views, behind both)."""
    rx = x_cur @ R.T
    c = _cross(rx, x_prev)
    # z_prev x_prev = z_cur R x_cur + t, solved by cross products with x_prev and R x_cur.
    z_cur = -np.sum(_cross(t, x_prev) * c, axis=1)
    z_prev = -np.sum(_cross(t, rx) * c, axis=1)
    return int(np.count_nonzero((z_cur > 0) & (z_prev > 0))), int(np.count_nonzero((z_cur < 0) & (z_prev < 0)))


def _pose_from_essential(E: np.ndarray, K: np.ndarray, p_cur: np.ndarray,
                         p_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R 3x3, t unit 3-vector) with X_prev = R X_cur + t from E and inlier pixels [N, 2] (cheirality vote).

    Of E's two rotations the one nearer the identity is kept (consecutive video frames never turn by
    more than 90 degrees; the other differs by a half turn about t); the sign of t puts the points in front.
    """
    R1, R2, t = cv2.decomposeEssentialMat(E)
    R = R1 if np.trace(R1) >= np.trace(R2) else R2
    kinv = np.linalg.inv(K)
    x_cur = np.c_[p_cur, np.ones(len(p_cur))] @ kinv.T
    x_prev = np.c_[p_prev, np.ones(len(p_prev))] @ kinv.T
    t = t.ravel()
    front, behind = _depth_signs(R, t, x_cur, x_prev)
    return R, (t if front >= behind else -t)


def estimate_ego(flow: np.ndarray, K: np.ndarray, cfg: MotionConfig, gray: np.ndarray | None = None,
                 corners: np.ndarray | None = None) -> EgoMotion:
    """Relative camera motion from grid flow (pixels of the flow's image); gray: the current frame's grey
    image uint8 [H, W] at the flow's size, to keep only the grid points at corners (cfg.corner_texture),
    or corners: its `corner_strength` already computed.

    mode is "essential" (pose used), "rotation" (camera only rotates: rotation-compensated magnitude)
    or "magnitude" (camera still, or pose estimation failed: raw flow magnitude).
    """
    p_cur, p_prev = _grid_correspondences(flow, cfg, gray, corners)
    info = EgoMotion(n_points=int(len(p_cur)))
    if len(p_cur) < cfg.min_points:
        info.reason = "too few correspondences"
        return info
    info.median_flow_px = float(np.median(np.linalg.norm(p_prev - p_cur, axis=1)))
    if info.median_flow_px < cfg.min_parallax:
        info.reason = "camera still"
        return info
    method = cv2.USAC_DEFAULT if cfg.ransac_method == "usac" else cv2.RANSAC
    E, inl = cv2.findEssentialMat(p_cur, p_prev, K, method, cfg.ransac_prob, cfg.ransac_px,
                                  cfg.ransac_max_iters)
    if E is None or E.shape[0] < 3 or inl is None:
        info.reason = "RANSAC failed"
        return info
    inl = inl.ravel().astype(bool)
    info.inlier_ratio = float(inl.mean())
    if info.inlier_ratio < cfg.min_inlier_ratio or inl.sum() < 8:
        info.reason = "too few inliers"
        return info
    vote = np.flatnonzero(inl)[:: max(1, int(inl.sum()) // max(1, cfg.max_vote_points))]
    R, t = _pose_from_essential(E[:3], K, p_cur[vote], p_prev[vote])
    H = K @ R @ np.linalg.inv(K)
    q = _apply_homography(H, p_cur[inl])
    info.parallax_px = float(np.median(np.linalg.norm(p_prev[inl] - q, axis=1)))
    info.R, info.t, info.used = R, t, True
    info.mode = "essential" if info.parallax_px >= cfg.min_parallax else "rotation"
    return info


def _apply_homography(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Map pixel points [N, 2] through the 3x3 homography H: [N, 2] (pixels)."""
    ph = np.c_[p, np.ones(len(p))] @ H.T
    return ph[:, :2] / ph[:, 2:3]
