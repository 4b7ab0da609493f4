"""Moving-object masks from optical flow with ego-motion compensation (NumPy + OpenCV, no torch).

Pipeline per frame pair (previous frame t-1, current frame t; the runtime and the trainer both call
`estimate_motion`):

1. Dense flow with OpenCV DIS on frame t's grid, pointing into frame t-1:
   ``cur(x) ~ prev(x + flow(x))`` (pixels).
2. Ego-motion: the flow sampled on a grid gives correspondences ``x_cur -> x_prev``; an essential
   matrix by RANSAC with the intrinsics K and its decomposition (cheirality vote) give the relative
   pose ``X_prev = R X_cur + t`` (|t| = 1, scale unknown).
3. Residual (pixels, in the previous image): remove the rotation, ``q = K R K^-1 x`` is where a point
   at infinity lands; a static point of any positive depth lands on the half-line from ``q`` towards
   the epipole ``e = K t`` (for forward motion, on the segment ``[q, e]``). The residual is the
   distance of ``x + flow(x)`` to that half-line:
     * the component across the epipolar line (the epipolar distance; we use the one-sided distance in
       the previous image, not the Sampson distance, because only the flow end point is noisy: the
       start point is an exact pixel centre);
     * the component along the line pointing the wrong way (against the static direction, i.e. away
       from where a static point could be). This is the cue for pure forward translation, where
       epipolar lines are radial and an object moving along its line (a car ahead pulling away) has
       ~zero epipolar distance but flow of the wrong sign.
   Fallbacks: if the camera barely moves (median flow < ``min_parallax``) the raw flow magnitude is
   the residual (paper Sec. 3.1.1); if it only rotates (rotation-compensated parallax <
   ``min_parallax``) the rotation-compensated flow magnitude; if RANSAC fails or finds too few
   inliers, the raw magnitude.
4. Paper Sec. 3.1.1: M_dyn = |F| > T_motion; ours thresholds the ego-compensated residual instead,
   then a morphological open/close and connected components with a minimum area give the objects.

Limitations (see shared/ANCHORS.md, "the hard case"): an object moving exactly with the camera (a car
ahead at the camera's speed) has ~zero flow relative to the camera and is indistinguishable from a
point at infinity, so it cannot be found from two-frame flow alone. An object moving along its own
epipolar line towards the static direction (an oncoming car in a pure forward drive) looks like a
closer static point: without depth its motion is not observable either. Flow is also unreliable in
textureless regions and at occlusion boundaries, which the morphology only partly cleans.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from dimde_infer.errors import InputError

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True)
class MotionConfig:
    """Motion-mask settings; all lengths in pixels of the image passed in (the net size at run time)."""

    dis_preset: str = "fast"          # OpenCV DIS preset: "ultrafast" | "fast" | "medium"
    t_motion: float = 1.25            # threshold on the ego-compensated residual (px) ...
    t_rel: float = 0.15               # ... plus this fraction of the translational parallax |d| (flow error grows with |d|)
    open_px: int = 3                  # morphological opening kernel (px), removes speckles; 0 = off
    close_px: int = 7                 # morphological closing kernel (px), fills holes; 0 = off
    min_area_px: int = 48             # smallest object kept (px) ...
    min_area_frac: float = 0.001      # ... or this fraction of the image, whichever is larger
    ransac_px: float = 1.0            # RANSAC inlier threshold (px, point to epipolar line)
    ransac_prob: float = 0.999        # RANSAC confidence
    ransac_max_iters: int = 500       # RANSAC iteration cap
    ransac_method: str = "usac"       # "usac" (OpenCV USAC: RANSAC with local optimisation) or "ransac"
    max_vote_points: int = 128        # inliers used for the cheirality vote among E's four poses
    grid_step: int = 16               # spacing of the flow correspondences used for the pose (px)
    border_px: int = 8                # margin left out of the correspondence grid (px)
    min_points: int = 24              # fewest correspondences for an essential matrix
    min_inlier_ratio: float = 0.35    # below this the pose is rejected (fallback: raw magnitude)
    min_parallax: float = 0.5         # median flow / parallax (px) below which the camera is "not moving"
    residual_step: int = 2            # residual is computed on step x step blocks, then upsampled
    min_texture: float = 0.5          # weaker structure-tensor direction (grey levels / px) below which
                                      # flow is not trusted (sky, blank walls, straight edges); 0 = off
    connectivity: int = 8             # connected-component connectivity (4 or 8)

    def min_area(self, height: int, width: int) -> int:
        """Smallest kept object area (pixels) for an image of height x width pixels."""
        return int(max(self.min_area_px, round(self.min_area_frac * height * width)))


@dataclass(frozen=True)
class MotionObject:
    """One moving object: its label in `labels`, area (pixels) and bbox (x0, y0, x1, y1) inclusive (pixels)."""

    label: int
    area: int
    bbox: tuple[int, int, int, int]


@dataclass
class MotionResult:
    """Output of `estimate_motion` (all arrays on the current frame's H x W grid)."""

    flow: np.ndarray          # float32 [H, W, 2], pixels, cur(x) ~ prev(x + flow(x))
    residual: np.ndarray      # float32 [H, W], pixels, ego-motion compensated
    mask: np.ndarray          # uint8 [H, W], 0/1, after morphology and the area filter
    labels: np.ndarray        # int32 [H, W], 0 = static, 1..k = objects
    objects: list[MotionObject]
    ego: dict = field(default_factory=dict)     # mode, used, inlier_ratio, median_flow_px, parallax_px, R, t
    timings: dict = field(default_factory=dict)  # milliseconds per stage and "total"


class FlowEstimator:
    """Holds one OpenCV DIS object for a preset (create once per video, not per frame)."""

    def __init__(self, preset: str = "fast") -> None:
        """Create the DIS optical-flow object for `preset` ("ultrafast" | "fast" | "medium")."""
        if preset not in _DIS_PRESETS:
            raise InputError(f"unknown DIS preset {preset!r} (choose from {', '.join(_DIS_PRESETS)})")
        self.preset = preset
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])

    def flow(self, prev_gray: np.ndarray, cur_gray: np.ndarray) -> np.ndarray:
        """Flow float32 [H, W, 2] (pixels) on cur's grid into prev: cur(x) ~ prev(x + flow(x))."""
        _check_pair(prev_gray, cur_gray)
        # DIS calc(I0, I1) returns f with I0(x) ~ I1(x + f(x)): I0 = cur, I1 = prev.
        return self._dis.calc(np.ascontiguousarray(cur_gray), np.ascontiguousarray(prev_gray), None)


def _check_pair(prev_gray: np.ndarray, cur_gray: np.ndarray) -> None:
    """Raise InputError unless both images are uint8 [H, W] of the same size."""
    for name, img in (("previous", prev_gray), ("current", cur_gray)):
        if not isinstance(img, np.ndarray) or img.ndim != 2 or img.dtype != np.uint8:
            raise InputError(f"{name} frame must be a uint8 grey image [H, W]")
    if prev_gray.shape != cur_gray.shape:
        raise InputError(f"frame sizes differ: {prev_gray.shape} vs {cur_gray.shape}")


def to_gray(img: np.ndarray) -> np.ndarray:
    """uint8 grey [H, W] from a uint8 BGR [H, W, 3] or grey [H, W] image."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
        raise InputError("frames must be uint8 images")
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    raise InputError(f"frames must be [H, W] or [H, W, 3], got shape {img.shape}")


def compute_flow(prev_gray: np.ndarray, cur_gray: np.ndarray, cfg: MotionConfig,
                 estimator: FlowEstimator | None = None) -> np.ndarray:
    """DIS flow float32 [H, W, 2] (pixels) on cur's grid pointing into prev: cur(x) ~ prev(x + flow(x))."""
    est = estimator if estimator is not None and estimator.preset == cfg.dis_preset else FlowEstimator(cfg.dis_preset)
    return est.flow(prev_gray, cur_gray)


def _grid_correspondences(flow: np.ndarray, cfg: MotionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Grid points in cur and their flow end points in prev: two float64 [N, 2] arrays (pixels)."""
    h, w = flow.shape[:2]
    b, s = cfg.border_px, max(1, cfg.grid_step)
    ys, xs = np.mgrid[b:max(b + 1, h - b):s, b:max(b + 1, w - b):s]
    ys, xs = ys.ravel(), xs.ravel()
    f = flow[ys, xs].astype(np.float64)
    p_cur = np.stack([xs, ys], axis=1).astype(np.float64)
    p_prev = p_cur + f
    inside = (p_prev[:, 0] >= 0) & (p_prev[:, 0] <= w - 1) & (p_prev[:, 1] >= 0) & (p_prev[:, 1] <= h - 1)
    return p_cur[inside], p_prev[inside]


def _cheirality_count(R: np.ndarray, t: np.ndarray, x_cur: np.ndarray, x_prev: np.ndarray) -> int:
    """Points (normalised homogeneous [N, 3]) with positive depth in both views for X_prev = R X_cur + t."""
    rx = x_cur @ R.T
    c = np.cross(rx, x_prev)
    den = np.maximum(np.einsum("ij,ij->i", c, c), 1e-12)
    # z_prev x_prev = z_cur R x_cur + t, solved by cross products with x_prev and R x_cur.
    z_cur = -np.einsum("ij,ij->i", np.cross(t, x_prev), c) / den
    z_prev = -np.einsum("ij,ij->i", np.cross(t, rx), c) / den
    return int(np.count_nonzero((z_cur > 0) & (z_prev > 0)))


def _pose_from_essential(E: np.ndarray, K: np.ndarray, p_cur: np.ndarray,
                         p_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R 3x3, t unit 3-vector) with X_prev = R X_cur + t, chosen among E's four by a cheirality vote."""
    R1, R2, t = cv2.decomposeEssentialMat(E)
    kinv = np.linalg.inv(K)
    x_cur = np.c_[p_cur, np.ones(len(p_cur))] @ kinv.T
    x_prev = np.c_[p_prev, np.ones(len(p_prev))] @ kinv.T
    t = t.ravel()
    candidates = [(R1, t), (R1, -t), (R2, t), (R2, -t)]
    scores = [_cheirality_count(R, tt, x_cur, x_prev) for R, tt in candidates]
    return candidates[int(np.argmax(scores))]


def estimate_ego(flow: np.ndarray, K: np.ndarray, cfg: MotionConfig) -> dict:
    """Relative camera motion from grid flow: dict(mode, used, inlier_ratio, median_flow_px, parallax_px, R, t, reason).

    mode is "essential" (pose used), "rotation" (camera only rotates: rotation-compensated magnitude)
    or "magnitude" (camera still, or pose estimation failed: raw flow magnitude).
    """
    p_cur, p_prev = _grid_correspondences(flow, cfg)
    info: dict = {"mode": "magnitude", "used": False, "inlier_ratio": 0.0, "n_points": int(len(p_cur)),
                  "median_flow_px": 0.0, "parallax_px": 0.0, "R": None, "t": None, "reason": None}
    if len(p_cur) < cfg.min_points:
        info["reason"] = "too few correspondences"
        return info
    info["median_flow_px"] = float(np.median(np.linalg.norm(p_prev - p_cur, axis=1)))
    if info["median_flow_px"] < cfg.min_parallax:
        info["reason"] = "camera still"
        return info
    method = cv2.USAC_DEFAULT if cfg.ransac_method == "usac" else cv2.RANSAC
    E, inl = cv2.findEssentialMat(p_cur, p_prev, K, method, cfg.ransac_prob, cfg.ransac_px,
                                  cfg.ransac_max_iters)
    if E is None or E.shape[0] < 3 or inl is None:
        info["reason"] = "RANSAC failed"
        return info
    inl = inl.ravel().astype(bool)
    info["inlier_ratio"] = float(inl.mean())
    if info["inlier_ratio"] < cfg.min_inlier_ratio or inl.sum() < 8:
        info["reason"] = "too few inliers"
        return info
    vote = np.flatnonzero(inl)[:: max(1, int(inl.sum()) // max(1, cfg.max_vote_points))]
    R, t = _pose_from_essential(E[:3], K, p_cur[vote], p_prev[vote])
    H = K @ R @ np.linalg.inv(K)
    q = _apply_homography(H, p_cur[inl])
    info["parallax_px"] = float(np.median(np.linalg.norm(p_prev[inl] - q, axis=1)))
    info.update(R=R, t=t, used=True)
    info["mode"] = "essential" if info["parallax_px"] >= cfg.min_parallax else "rotation"
    return info


def _apply_homography(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Map pixel points [N, 2] through the 3x3 homography H: [N, 2] (pixels)."""
    ph = np.c_[p, np.ones(len(p))] @ H.T
    return ph[:, :2] / ph[:, 2:3]


def _block_coords(h: int, w: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates of step x step blocks: x, y float32 [h/step, w/step] (pixels)."""
    hs, ws = -(-h // step), -(-w // step)
    xs = (np.arange(ws, dtype=np.float32) * step + 0.5 * (step - 1))
    ys = (np.arange(hs, dtype=np.float32) * step + 0.5 * (step - 1))
    return np.broadcast_to(xs[None, :], (hs, ws)), np.broadcast_to(ys[:, None], (hs, ws))


def ego_residual(flow: np.ndarray, K: np.ndarray, ego: dict,
                 cfg: MotionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Ego-compensated residual and translational parallax |d|, both float32 [H, W] (pixels, previous image)."""
    h, w = flow.shape[:2]
    step = max(1, cfg.residual_step)
    f = flow if step == 1 else cv2.resize(flow, (-(-w // step), -(-h // step)), interpolation=cv2.INTER_AREA)
    x, y = _block_coords(h, w, step)
    u, v = f[..., 0], f[..., 1]
    x2, y2 = x + u, y + v
    if ego["mode"] == "magnitude":
        res = np.sqrt(u * u + v * v)
        par = res
    else:
        H = (K @ ego["R"] @ np.linalg.inv(K)).astype(np.float32)
        den = H[2, 0] * x + H[2, 1] * y + H[2, 2]
        qx = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / den
        qy = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / den
        dx, dy = x2 - qx, y2 - qy            # translational parallax (px): flow minus the rotation's flow
        par = np.sqrt(dx * dx + dy * dy)
        res = par if ego["mode"] == "rotation" else _half_line_distance(dx, dy, qx, qy, K, ego["t"])
    res, par = res.astype(np.float32), par.astype(np.float32)
    outside = (x2 < 0) | (x2 > w - 1) | (y2 < 0) | (y2 > h - 1)
    res[outside] = 0.0                       # the flow leaves the image: no evidence either way
    if step > 1:
        res = cv2.resize(res, (w, h), interpolation=cv2.INTER_LINEAR)
        par = cv2.resize(par, (w, h), interpolation=cv2.INTER_LINEAR)
    return res, par


def _half_line_distance(dx: np.ndarray, dy: np.ndarray, qx: np.ndarray, qy: np.ndarray,
                        K: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Distance (px) from parallax (dx, dy) to the static half-line from q along the static direction."""
    kt = (K @ t).astype(np.float32)
    # Static direction s = (K t)_xy - (K t)_z q: towards the epipole for forward motion (t_z > 0),
    # away from it for backward motion, along (fx tx, fy ty) for sideways motion.
    sx, sy = kt[0] - kt[2] * qx, kt[1] - kt[2] * qy
    norm = np.maximum(np.sqrt(sx * sx + sy * sy), 1e-6)
    along = (dx * sx + dy * sy) / norm       # + towards where static points go
    across = np.abs(dx * sy - dy * sx) / norm  # epipolar distance in the previous image
    wrong = np.maximum(-along, 0.0)          # forward-translation cue: flow of the wrong sign
    if kt[2] > 1e-6:
        # forward motion: static points stay within the segment [q, e]; beyond the epipole is motion
        wrong = wrong + np.maximum(along - norm / kt[2], 0.0)
    return np.sqrt(across * across + wrong * wrong)


def _kernel(size: int) -> np.ndarray:
    """Elliptic structuring element of size x size pixels."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def texture_strength(gray: np.ndarray, step: int) -> np.ndarray:
    """Weaker structure-tensor direction float32 [H, W] (grey levels per pixel of `gray`), on step x step blocks."""
    h, w = gray.shape
    g = gray if step == 1 else cv2.resize(gray, (-(-w // step), -(-h // step)), interpolation=cv2.INTER_AREA)
    # cornerMinEigenVal (3x3 Sobel, 5x5 window) on uint8 gives sqrt(lambda_min) = 2 g / 255 for a ramp
    # of slope g grey levels per (block) pixel, so g = 127.5 sqrt(lambda_min) / step per image pixel.
    lam = cv2.cornerMinEigenVal(g, 5, 3)
    tex = (127.5 / step) * np.sqrt(np.maximum(lam, 0.0))
    return tex if step == 1 else cv2.resize(tex, (w, h), interpolation=cv2.INTER_LINEAR)


def motion_threshold(parallax: np.ndarray | None, ego_mode: str, cfg: MotionConfig,
                     texture: np.ndarray | None = None) -> np.ndarray | float:
    """Per-pixel threshold (px): t_motion, plus t_rel |d| where the pose is used, infinite where untextured."""
    thr: np.ndarray | float = cfg.t_motion
    if parallax is not None and ego_mode != "magnitude" and cfg.t_rel > 0:
        thr = cfg.t_motion + cfg.t_rel * parallax
    if texture is not None and cfg.min_texture > 0:
        thr = np.where(texture >= cfg.min_texture, thr, np.float32(np.inf)).astype(np.float32)
    return thr


def segment_objects(residual: np.ndarray, threshold: np.ndarray | float,
                    cfg: MotionConfig) -> tuple[np.ndarray, np.ndarray, list[MotionObject]]:
    """Threshold (px, scalar or [H, W]), clean and split the residual float32 [H, W] (px): (mask, labels, objects)."""
    # Paper Sec. 3.1.1: M_dyn(x, y) = 1 if |F(x, y)| > T_motion (ours: on the ego-compensated residual)
    mask = (residual > threshold).astype(np.uint8)
    if cfg.open_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _kernel(cfg.open_px))
    if cfg.close_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _kernel(cfg.close_px))
    n, comp, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=cfg.connectivity, ltype=cv2.CV_32S)
    min_area = cfg.min_area(*residual.shape)
    lut = np.zeros(n, dtype=np.int32)
    objects: list[MotionObject] = []
    for i in range(1, n):
        x0, y0, bw, bh, area = (int(a) for a in stats[i])
        if area < min_area:
            continue
        lut[i] = len(objects) + 1
        objects.append(MotionObject(label=len(objects) + 1, area=area, bbox=(x0, y0, x0 + bw - 1, y0 + bh - 1)))
    labels = lut[comp]
    return (labels > 0).astype(np.uint8), labels, objects


def estimate_motion(prev_bgr: np.ndarray, cur_bgr: np.ndarray, K: np.ndarray, cfg: MotionConfig,
                    estimator: FlowEstimator | None = None) -> MotionResult:
    """Moving objects of the current frame from (previous, current) uint8 BGR [H, W, 3] and K 3x3 (pixels).

    Frame 0 of a video has no previous frame: pass frame 1 as `prev_bgr` (see `reference_index`); the
    mask is then that of frame 0 against frame 1 and the flow points into frame 1. Pass a
    `FlowEstimator` built once per video to avoid re-creating the DIS object.
    """
    t0 = time.perf_counter()
    prev_g, cur_g = to_gray(prev_bgr), to_gray(cur_bgr)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError("intrinsics K must be a finite 3x3 matrix with positive focal lengths")
    flow = compute_flow(prev_g, cur_g, cfg, estimator)
    t1 = time.perf_counter()
    ego = estimate_ego(flow, K, cfg)
    t2 = time.perf_counter()
    residual, parallax = ego_residual(flow, K, ego, cfg)
    texture = texture_strength(cur_g, max(1, cfg.residual_step)) if cfg.min_texture > 0 else None
    t3 = time.perf_counter()
    mask, labels, objects = segment_objects(residual, motion_threshold(parallax, ego["mode"], cfg, texture), cfg)
    t4 = time.perf_counter()
    timings = {"flow": 1e3 * (t1 - t0), "ego": 1e3 * (t2 - t1), "residual": 1e3 * (t3 - t2),
               "segment": 1e3 * (t4 - t3), "total": 1e3 * (t4 - t0)}
    return MotionResult(flow=flow, residual=residual, mask=mask, labels=labels, objects=objects,
                        ego=ego, timings=timings)


def reference_index(index: int, n_frames: int) -> int | None:
    """Index of the frame to pair with frame `index` for motion: index - 1, frame 1 for frame 0, None if alone."""
    if n_frames < 2:
        return None
    return index - 1 if index > 0 else 1


def motion_channels(result: MotionResult, flow_scale: float) -> np.ndarray:
    """Dynamic net's extra input float32 [3, H, W] = (u / flow_scale, v / flow_scale, mask); u, v in pixels."""
    if flow_scale <= 0:
        raise InputError(f"flow_scale must be positive, got {flow_scale}")
    out = np.empty((3,) + result.mask.shape, dtype=np.float32)
    np.divide(result.flow[..., 0], flow_scale, out=out[0])
    np.divide(result.flow[..., 1], flow_scale, out=out[1])
    out[2] = result.mask
    return out
