"""The depth path: translation-scale fit of the rigid flow, the depth's measured error, the z-buffer test."""
from __future__ import annotations

import cv2
import numpy as np

from .config import MotionConfig


def _block_coords(h: int, w: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates of step x step blocks: x, y float32 [h/step, w/step] (pixels)."""
    hs, ws = -(-h // step), -(-w // step)
    xs = (np.arange(ws, dtype=np.float32) * step + 0.5 * (step - 1))
    ys = (np.arange(hs, dtype=np.float32) * step + 0.5 * (step - 1))
    return np.broadcast_to(xs[None, :], (hs, ws)), np.broadcast_to(ys[:, None], (hs, ws))


def _rotated_rays(H: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """m = H (x, y, 1) for the rotation homography H = K R K^-1: three float32 arrays like x (homogeneous px)."""
    Hf = H.astype(np.float32)
    return (Hf[0, 0] * x + Hf[0, 1] * y + Hf[0, 2], Hf[1, 0] * x + Hf[1, 1] * y + Hf[1, 2],
            Hf[2, 0] * x + Hf[2, 1] * y + Hf[2, 2])


def _rigid_points(m: tuple[np.ndarray, np.ndarray, np.ndarray], inv: np.ndarray,
                  kt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where static points of inverse depth `inv` land in the previous image (px), float32 like inv."""
    mx, my, mz = m
    # Paper Sec. 3.1 (rigid flow): x_prev = pi(K (R D K^-1 x + t)) = pi(K R K^-1 x + (1 / D) K t)
    den = np.maximum(mz + inv * np.float32(kt[2]), np.float32(1e-6))
    return (mx + inv * np.float32(kt[0])) / den, (my + inv * np.float32(kt[1])) / den


def inverse_depth(depth: np.ndarray) -> np.ndarray:
    """Inverse depth float32 [H, W] (1 / depth units) of a depth map; 0 where depth is <= 0 or NaN."""
    d = np.asarray(depth, dtype=np.float32)
    inv = np.zeros_like(d)
    np.divide(np.float32(1.0), d, out=inv, where=d > 0)
    return inv


def _fit_mask(inv: np.ndarray, par: np.ndarray, texture: np.ndarray | None, x2: np.ndarray, y2: np.ndarray,
              w: int, h: int, cfg: MotionConfig) -> np.ndarray:
    """Blocks that may enter the translation fit: known depth, textured, flow inside, parallax DIS can follow."""
    ok = (inv > 0) & (x2 >= 0) & (x2 <= w - 1) & (y2 >= 0) & (y2 <= h - 1)
    if cfg.max_parallax_frac > 0:
        ok &= par <= cfg.max_parallax_frac * w
    if texture is not None and cfg.min_texture > 0:
        ok &= texture >= cfg.min_texture
    return ok


def fit_translation(x2: np.ndarray, y2: np.ndarray, m: tuple[np.ndarray, np.ndarray, np.ndarray],
                    inv: np.ndarray, kt_dir: np.ndarray, ok: np.ndarray,
                    metric: tuple[np.ndarray, ...] | None, cfg: MotionConfig) -> np.ndarray | None:
    """Robust fit of K t (px x depth units) so that static points of inverse depth `inv` land on the flow end points.

    x2, y2: flow end points in the previous image (px); m: K R K^-1 (x, y, 1) (3 arrays); inv: inverse
    depth of the current frame (1 / depth units, any global scale); kt_dir: K t of the essential-matrix
    pose (unit t: its direction starts the fit); ok: blocks that may enter the fit. First the scale s
    along kt_dir, the median of the per-block least-squares scales (this absorbs the depth's unknown
    global scale); then Gauss-Newton with Cauchy weights refines all three components (absorbing a small
    error of the epipole), each residual measured across image edges when `metric` (Sxx, Sxy, Syy,
    lambda_max) is given. Returns float64 [3], or None when too few blocks fit.
    """
    idx = np.flatnonzero(ok.ravel())
    if len(idx) > cfg.fit_max_points:
        idx = idx[:: -(-len(idx) // cfg.fit_max_points)]
    X2, Y2, rho, mx, my, mz = (a.ravel()[idx].astype(np.float64) for a in (x2, y2, inv, *m))
    if metric is not None:
        sxx, sxy, syy, lam = (a.ravel()[idx].astype(np.float64) for a in metric)
        lam = np.maximum(lam, 1e-9)
        wxx, wxy, wyy = sxx / lam, sxy / lam, syy / lam
    else:
        wxx, wxy, wyy = np.ones_like(rho), np.zeros_like(rho), np.ones_like(rho)
    a0 = np.asarray(kt_dir, dtype=np.float64)
    # Scale along kt_dir: x2 (mz + s rho c) = mx + s rho a  =>  s rho (a - x2 c) = x2 mz - mx (and for y)
    gx, gy = rho * (a0[0] - X2 * a0[2]), rho * (a0[1] - Y2 * a0[2])
    nn = gx * gx + gy * gy
    good = nn > 1e-12
    s_i = (gx * (X2 * mz - mx) + gy * (Y2 * mz - my))[good] / nn[good]
    s_i = s_i[s_i > 0]
    if len(s_i) < cfg.min_points:
        return None
    kt = float(np.median(s_i)) * a0
    for _ in range(cfg.fit_iters):
        den = mz + rho * kt[2]
        front = den > 1e-6                     # points that stay in front of the previous camera
        if np.count_nonzero(front) < cfg.min_points:
            return None
        den = np.where(front, den, 1.0)
        px, py = (mx + rho * kt[0]) / den, (my + rho * kt[1]) / den
        ex, ey = px - X2, py - Y2
        mex, mey = wxx * ex + wxy * ey, wxy * ex + wyy * ey        # metric times residual
        g = rho / den                                              # J = g [[1, 0, -px], [0, 1, -py]]
        w_irls = np.where(front, 1.0 / (1.0 + (ex * mex + ey * mey) / cfg.fit_cauchy_px ** 2), 0.0)
        c, cg = w_irls * g * g, w_irls * g
        mpx, mpy = wxx * px + wxy * py, wxy * px + wyy * py
        A = np.array([[c @ wxx, c @ wxy, -(c @ mpx)],
                      [c @ wxy, c @ wyy, -(c @ mpy)],
                      [-(c @ mpx), -(c @ mpy), c @ (px * mpx + py * mpy)]])
        rhs = np.array([cg @ mex, cg @ mey, -(cg @ (px * mex + py * mey))])
        try:
            delta = -np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(3), rhs)
        except np.linalg.LinAlgError:
            return None
        kt = kt + delta
        if np.linalg.norm(delta) < 1e-4 * np.linalg.norm(kt):
            break
    return kt if np.all(np.isfinite(kt)) else None


RATIO_MIN_PARALLAX_PX = 3.0   # depth_error_ratio: blocks with less rigid parallax (px) say little


def depth_error_ratio(x2: np.ndarray, y2: np.ndarray, px: np.ndarray, py: np.ndarray, qx: np.ndarray,
                      qy: np.ndarray, ok: np.ndarray, min_parallax: float = RATIO_MIN_PARALLAX_PX) -> float:
    """Median relative error of the depth-predicted parallax along the epipolar line, over `ok` blocks (unitless).

    Along its epipolar line a static point's flow end point x2 differs from the rigid one p by
    (delta rho / rho) |p - q| for an inverse-depth error delta rho, so |(x2 - p) . e| / |p - q| measures
    the depth's relative error (plus the flow's: about 0.05 for DIS); blocks with a parallax under
    min_parallax px are left out. 0.0 when no block qualifies.
    """
    dx, dy = px - qx, py - qy
    par = np.sqrt(dx * dx + dy * dy)
    sel = ok & (par > min_parallax)
    if not np.any(sel):
        return 0.0
    along = ((x2 - px) * dx + (y2 - py) * dy)[sel] / par[sel]
    return float(np.median(np.abs(along) / par[sel]))


def occluded_in_previous(px: np.ndarray, py: np.ndarray, inv: np.ndarray, r: int, margin: float) -> np.ndarray:
    """Cells of the grid x = r j, y = r i (image pixels) whose rigid end point is hidden by a nearer surface: bool.

    px, py: rigid end points (image pixels) of the grid's cells, inv: their inverse depth, all [h, w].
    Each cell's inverse depth is splatted (maximum) at its end point, the z-buffer is dilated by one
    cell to close the gaps of an expanding surface, and a cell is occluded when a surface nearer by
    more than `margin` (relative) lands where it does: the background just uncovered in the current
    frame beside a pole or a building corner (in the previous frame it was behind it).
    """
    hs, ws = inv.shape
    inv_r = np.float32(1.0 / r)
    ix = np.floor(px * inv_r + np.float32(0.5)).astype(np.int32)
    iy = np.floor(py * inv_r + np.float32(0.5)).astype(np.int32)
    ok = (ix >= 0) & (ix < ws) & (iy >= 0) & (iy < hs)
    cell = iy * ws + ix
    cell[~ok] = 0
    zbuf = np.zeros(hs * ws, np.float32)
    np.maximum.at(zbuf, cell[ok], inv[ok])
    zbuf = cv2.dilate(zbuf.reshape(hs, ws), np.ones((3, 3), np.uint8)).ravel()
    return ok & (zbuf[cell] > inv * np.float32(1.0 + margin) + np.float32(1e-6))
