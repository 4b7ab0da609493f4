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
   The residual vector is measured through the local structure tensor (only its component across
   image edges counts: along a straight edge flow is not observable, the aperture problem), and
   pixels with too little texture (sky, blank walls) or a static parallax too large for DIS are not
   judged. It is computed on ``residual_step`` blocks (DIS "fast" works at 1/4 size anyway).
   Fallbacks: if the camera barely moves (median flow < ``min_parallax``) the raw flow magnitude is
   the residual (paper Sec. 3.1.1); if it only rotates (rotation-compensated parallax <
   ``min_parallax``) the rotation-compensated flow magnitude; if RANSAC fails or finds too few
   inliers, the raw magnitude.
   Optional: with a depth map of the current frame (any scale, e.g. the static net's), each static
   pixel must move by the parallax its depth predicts (a rigid-flow test; the unknown translation
   length is the median over textured pixels), which also finds objects moving along their epipolar
   line.
4. Paper Sec. 3.1.1: M_dyn = |F| > T_motion; ours thresholds the ego-compensated residual instead
   (T = t_motion + t_rel |d|, flow error grows with the parallax), then a morphological open/close
   and connected components with a minimum area give the objects.

Limitations (see shared/ANCHORS.md, "the hard case"): an object moving exactly with the camera (a car
ahead at the camera's speed) has ~zero flow relative to the camera and is indistinguishable from a
point at infinity, so it cannot be found from two-frame flow alone. More generally, without depth any
object moving along its own epipolar line in the static direction (in a forward drive: oncoming
traffic, or traffic ahead slower than the camera) looks like a static point at another depth and is
not found; only crossing objects and objects pulling away are. DIS also loses small fast objects
(it follows the background there) and large displacements near the image bottom.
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
    dis_finest_scale: int | None = None  # override the preset's finest pyramid level (0 = full size)
    t_motion: float = 1.0             # threshold on the ego-compensated residual (px) ...
    t_rel: float = 0.15               # ... plus this fraction of the static parallax |d| (flow error grows with |d|)
    t_rel_depth: float = 0.3          # the same fraction when a depth map predicts the parallax
    max_parallax_frac: float = 0.04   # static parallax above this fraction of the width is not judged
                                      # (DIS loses such large motions, e.g. the road at the image bottom)
    open_px: int = 3                  # morphological opening kernel (px), removes speckles; 0 = off
    close_px: int = 7                 # morphological closing kernel (px), fills holes; 0 = off
    min_area_px: int = 48             # smallest object kept (px) ...
    min_area_frac: float = 0.001      # ... or this fraction of the image, whichever is larger
    ransac_px: float = 1.0            # RANSAC inlier threshold (px, point to epipolar line)
    ransac_prob: float = 0.999        # RANSAC confidence
    ransac_max_iters: int = 500       # RANSAC iteration cap
    ransac_method: str = "usac"       # "usac" (OpenCV USAC: RANSAC with local optimisation) or "ransac"
    max_vote_points: int = 64         # inliers used for the cheirality vote among E's four poses
    grid_step: int = 16               # spacing of the flow correspondences used for the pose (px)
    border_px: int = 8                # margin left out of the correspondence grid (px)
    min_points: int = 24              # fewest correspondences for an essential matrix
    min_inlier_ratio: float = 0.35    # below this the pose is rejected (fallback: raw magnitude)
    min_parallax: float = 0.5         # median flow / parallax (px) below which the camera is "not moving"
    residual_step: int = 4            # residual and mask are computed on step x step blocks (DIS "fast"
                                      # estimates flow at 1/4 size anyway), then upsampled
    aperture: bool = True             # count only the residual across image edges (structure tensor)
    min_texture: float = 1.0          # gradient strength (grey levels / px) below which flow is not
                                      # trusted (sky, blank walls); 0 = off (needs aperture)
    connectivity: int = 8             # connected-component connectivity (4 or 8)
    fit_max_points: int = 1500        # blocks used for the depth-based translation fit
    fit_iters: int = 6                # Gauss-Newton iterations of that fit
    fit_cauchy_px: float = 1.0        # Cauchy scale (px) of its robust weights
    rigid_blur_blocks: float = 1.0    # with depth: DIS's smoothing modelled as a blur of the rigid flow (blocks)
    rigid_tol_blocks: int = 1         # with depth: flow may match the rigid flow of blocks this far away
    photometric: bool = True          # with depth: also the rigid-warp photometric residual
    photo_scale: int = 1              # it is computed at 1 / photo_scale resolution
    photo_tol_px: int = 1             # misalignment (px) the photometric test tolerates
    occlusion_margin: float = 0.1     # relative inverse-depth margin of the occlusion test
    t_photo: float = 3.0              # threshold on the photometric error (grey levels, block mean)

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

    def __init__(self, preset: str = "fast", finest_scale: int | None = None) -> None:
        """Create the DIS optical-flow object for `preset` ("ultrafast" | "fast" | "medium")."""
        if preset not in _DIS_PRESETS:
            raise InputError(f"unknown DIS preset {preset!r} (choose from {', '.join(_DIS_PRESETS)})")
        self.preset = preset
        self.finest_scale = finest_scale
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
        if finest_scale is not None:
            self._dis.setFinestScale(int(finest_scale))

    def matches(self, cfg: MotionConfig) -> bool:
        """Whether this estimator was built for cfg's DIS settings."""
        return self.preset == cfg.dis_preset and self.finest_scale == cfg.dis_finest_scale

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
    est = estimator if estimator is not None and estimator.matches(cfg) else FlowEstimator(cfg.dis_preset,
                                                                                          cfg.dis_finest_scale)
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


def _residual_blocks(flow: np.ndarray, K: np.ndarray, ego: dict, cfg: MotionConfig, gray: np.ndarray | None,
                     depth: np.ndarray | None = None, prev_gray: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Residual, expected static parallax (px) and texture (grey levels / px) on blocks: float32 [h/step, w/step].

    Sets ego["depth_scale"] when `depth` (float [H, W], any scale; <= 0 or non-finite = unknown) is used.
    """
    h, w = flow.shape[:2]
    step = max(1, cfg.residual_step)
    small = (-(-w // step), -(-h // step))
    f = flow if step == 1 else cv2.resize(flow, small, interpolation=cv2.INTER_AREA)
    x, y = _block_coords(h, w, step)
    u, v = f[..., 0], f[..., 1]
    x2, y2 = x + u, y + v
    texture = sxx = sxy = syy = lam_max = None
    if gray is not None:
        g = gray if step == 1 else cv2.resize(gray, small, interpolation=cv2.INTER_AREA)
        sxx, sxy, syy = _structure_tensor(g, step)
        lam_max = 0.5 * (sxx + syy + np.sqrt((sxx - syy) ** 2 + 4.0 * sxy * sxy))
        texture = np.sqrt(lam_max).astype(np.float32)
    photo = None
    if ego["mode"] == "magnitude":
        rx, ry = u, v
        par = np.sqrt(u * u + v * v)
    else:
        H = (K @ ego["R"] @ np.linalg.inv(K)).astype(np.float32)
        mx = H[0, 0] * x + H[0, 1] * y + H[0, 2]
        my = H[1, 0] * x + H[1, 1] * y + H[1, 2]
        den = H[2, 0] * x + H[2, 1] * y + H[2, 2]
        qx, qy = mx / den, my / den
        dx, dy = x2 - qx, y2 - qy            # translational parallax (px): flow minus the rotation's flow
        par = np.sqrt(dx * dx + dy * dy)
        kt = None
        if ego["mode"] == "essential" and depth is not None:
            inv = _inverse_depth_blocks(depth, small)
            metric = None if lam_max is None else (sxx, sxy, syy, lam_max)
            kt = fit_translation(x2, y2, (mx, my, den), inv, K @ ego["t"],
                                 _fit_mask(inv, par, texture, x2, y2, w, h, cfg), metric, cfg)
        ego["depth_scale"] = None if kt is None else float(np.linalg.norm(np.linalg.solve(K, kt)))
        ego["kt"] = kt
        if ego["mode"] == "rotation":
            rx, ry = dx, dy
        elif kt is not None:
            px, py = _rigid_points((mx, my, den), inv, kt)
            rx, ry = _blend_offset(x2, y2, px, py, cfg.rigid_blur_blocks)
            par = np.sqrt((px - qx) ** 2 + (py - qy) ** 2)
            if prev_gray is not None and cfg.photometric:
                photo, occ = photometric_residual(prev_gray[0], prev_gray[1], depth, H, kt, step, cfg)
                ego["occluded"] = occ
        else:
            rx, ry = _half_line_offset(dx, dy, qx, qy, K, ego["t"])
    if lam_max is not None:
        quad = (sxx * rx * rx + 2.0 * sxy * rx * ry + syy * ry * ry) / np.maximum(lam_max, 1e-6)
        res = np.sqrt(np.maximum(quad, 0.0))
    else:
        res = np.sqrt(rx * rx + ry * ry)
    res = res.astype(np.float32)
    res[(x2 < 0) | (x2 > w - 1) | (y2 < 0) | (y2 > h - 1)] = 0.0   # flow leaves the image: no evidence
    if photo is not None:
        res[ego["occluded"] > 0.25] = 0.0    # uncovered since the previous frame: flow there is a guess
    ego["photo"] = None if photo is None else photo[: res.shape[0], : res.shape[1]]
    return res, par.astype(np.float32), texture


def _inverse_depth_blocks(depth: np.ndarray, small: tuple[int, int]) -> np.ndarray:
    """Block means of inverse depth float32 [h/step, w/step] (1 / depth units; 0 where depth is unknown)."""
    d = np.asarray(depth, dtype=np.float32)
    inv = np.where(np.isfinite(d) & (d > 0), 1.0 / np.maximum(d, 1e-6), 0.0).astype(np.float32)
    return inv if inv.shape[::-1] == small else cv2.resize(inv, small, interpolation=cv2.INTER_AREA)


def _envelope_offset(x2: np.ndarray, y2: np.ndarray, px: np.ndarray, py: np.ndarray,
                     radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Offset (px) of the flow end points (x2, y2) from the range of rigid end points (px, py) nearby.

    Each component is compared with the min..max of the rigid prediction over a (2 radius + 1)^2 block
    neighbourhood, so a flow that blends both sides of a depth edge (DIS smooths over ~ a patch) or a
    depth edge a block off is not motion; inside an object every nearby prediction is wrong. float32 [h, w].
    """
    if radius <= 0:
        return x2 - px, y2 - py
    ker = np.ones((2 * radius + 1,) * 2, np.uint8)
    px, py = px.astype(np.float32), py.astype(np.float32)
    ox = x2 - np.clip(x2, cv2.erode(px, ker), cv2.dilate(px, ker))
    oy = y2 - np.clip(y2, cv2.erode(py, ker), cv2.dilate(py, ker))
    return ox, oy


def _blend_offset(x2: np.ndarray, y2: np.ndarray, px: np.ndarray, py: np.ndarray,
                  sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Offset (px) of the flow end points from the rigid ones or from their blur, whichever is nearer: float32 [h, w].

    DIS smooths the flow over about a patch, so beside a depth edge the flow blends both sides; the rigid
    end points blurred by `sigma` blocks model that blend. Inside a moving object neither fits.
    """
    ox, oy = x2 - px, y2 - py
    if sigma <= 0:
        return ox, oy
    bx = x2 - cv2.GaussianBlur(px.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    by = y2 - cv2.GaussianBlur(py.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    nearer = bx * bx + by * by < ox * ox + oy * oy
    return np.where(nearer, bx, ox), np.where(nearer, by, oy)


def _fit_mask(inv: np.ndarray, par: np.ndarray, texture: np.ndarray | None, x2: np.ndarray, y2: np.ndarray,
              w: int, h: int, cfg: MotionConfig) -> np.ndarray:
    """Blocks that may enter the translation fit: known depth, textured, flow inside, parallax DIS can follow."""
    ok = (inv > 0) & (x2 >= 0) & (x2 <= w - 1) & (y2 >= 0) & (y2 <= h - 1)
    if cfg.max_parallax_frac > 0:
        ok &= par <= cfg.max_parallax_frac * w
    if texture is not None and cfg.min_texture > 0:
        ok &= texture >= cfg.min_texture
    return ok


def _rigid_points(m: tuple[np.ndarray, np.ndarray, np.ndarray], inv: np.ndarray,
                  kt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where static points land in the previous image (px): x' ~ K R K^-1 x + rho K t, any array shapes."""
    mx, my, mz = m
    # Paper Sec. 3.1 (rigid flow): x_prev = pi(K (R D K^-1 x + t)), divided by D: K R K^-1 x + (1 / D) K t
    den = np.maximum(mz + inv * np.float32(kt[2]), 1e-6)
    return (mx + inv * np.float32(kt[0])) / den, (my + inv * np.float32(kt[1])) / den


def fit_translation(x2: np.ndarray, y2: np.ndarray, m: tuple[np.ndarray, np.ndarray, np.ndarray],
                    inv: np.ndarray, kt_dir: np.ndarray, ok: np.ndarray,
                    metric: tuple[np.ndarray, ...] | None, cfg: MotionConfig) -> np.ndarray | None:
    """Robust fit of K t (px x depth units) so that static points of inverse depth `inv` land on the flow end points.

    x2, y2: flow end points in the previous image (px); m: K R K^-1 x (homogeneous, 3 arrays); inv: inverse
    depth of the current frame (1 / depth units, any global scale); kt_dir: K t of the essential-matrix pose
    (unit t, its direction starts the fit); ok: blocks that may enter the fit. The scale along kt_dir comes
    first (median of per-block scales), then Gauss-Newton with Cauchy weights refines all three components
    (absorbing a small error of the epipole), each residual measured across image edges when `metric`
    (Sxx, Sxy, Syy, lambda_max) is given. None when too few blocks or a degenerate fit.
    """
    idx = np.flatnonzero(ok.ravel())
    if len(idx) < cfg.min_points:
        return None
    if len(idx) > cfg.fit_max_points:
        idx = idx[:: -(-len(idx) // cfg.fit_max_points)]
    X2, Y2, rho = (a.ravel()[idx].astype(np.float64) for a in (x2, y2, inv))
    mx, my, mz = (a.ravel()[idx].astype(np.float64) for a in m)
    if metric is not None:
        sxx, sxy, syy, lam = (a.ravel()[idx].astype(np.float64) for a in metric)
        lam = np.maximum(lam, 1e-9)
        wxx, wxy, wyy = sxx / lam, sxy / lam, syy / lam
    else:
        wxx, wxy, wyy = np.ones_like(rho), np.zeros_like(rho), np.ones_like(rho)
    a0 = np.asarray(kt_dir, dtype=np.float64)
    # Scale along kt_dir: x2 (mz + s rho c) = mx + s rho a  =>  s rho (a - x2 c) = x2 mz - mx (and for y)
    gx, gy = rho * (a0[0] - X2 * a0[2]), rho * (a0[1] - Y2 * a0[2])
    bx, by = X2 * mz - mx, Y2 * mz - my
    nn = gx * gx + gy * gy
    good = nn > 1e-9 * max(1.0, float(np.max(nn)))
    if np.count_nonzero(good) < cfg.min_points:
        return None
    s_i = (gx * bx + gy * by)[good] / nn[good]
    s = float(np.median(s_i[s_i > 0])) if np.any(s_i > 0) else 0.0
    if not s > 0:
        return None
    kt = s * a0
    for _ in range(cfg.fit_iters):
        den = mz + rho * kt[2]
        if np.any(den <= 1e-6):
            keep = den > 1e-6
            if keep.sum() < cfg.min_points:
                return None
        den = np.maximum(den, 1e-6)
        px, py = (mx + rho * kt[0]) / den, (my + rho * kt[1]) / den
        ex, ey = px - X2, py - Y2
        r2 = wxx * ex * ex + 2 * wxy * ex * ey + wyy * ey * ey
        wt = 1.0 / (1.0 + r2 / cfg.fit_cauchy_px ** 2)
        # Jacobians of (px, py) wrt (a, b, c)
        g = rho / den
        jx = np.stack([g, np.zeros_like(g), -g * px], axis=1)
        jy = np.stack([np.zeros_like(g), g, -g * py], axis=1)
        wjx = (wxx * jx.T + wxy * jy.T) * wt
        wjy = (wxy * jx.T + wyy * jy.T) * wt
        A = wjx @ jx + wjy @ jy
        b = wjx @ ex + wjy @ ey
        try:
            delta = -np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(3), b)
        except np.linalg.LinAlgError:
            return None
        kt = kt + delta
        if np.linalg.norm(delta) < 1e-4 * np.linalg.norm(kt):
            break
    return kt if np.all(np.isfinite(kt)) else None


def occluded_in_previous(px: np.ndarray, py: np.ndarray, inv: np.ndarray, r: int, margin: float) -> np.ndarray:
    """Pixels (on a 1/r grid) whose rigid end point in the previous image is covered by a nearer surface: bool.

    px, py: rigid end points (image pixels) of the grid's cells, inv: their inverse depth. Each cell's
    inverse depth is splatted (maximum) at its end point, the z-buffer is dilated by one cell to close the
    gaps of an expanding surface, and a cell is occluded when a surface nearer by more than `margin`
    (relative) lands where it does: the background just uncovered beside a pole or a building corner.
    """
    hs, ws = inv.shape
    ix = np.rint((px - 0.5 * (r - 1)) / r).astype(np.int64)
    iy = np.rint((py - 0.5 * (r - 1)) / r).astype(np.int64)
    ok = (ix >= 0) & (ix < ws) & (iy >= 0) & (iy < hs)
    cell = np.where(ok, iy * ws + ix, 0)
    zbuf = np.zeros(hs * ws, np.float32)
    np.maximum.at(zbuf, cell[ok], inv[ok])
    zbuf = cv2.dilate(zbuf.reshape(hs, ws), np.ones((3, 3), np.uint8)).ravel()
    return ok & (zbuf[cell] > inv * (1.0 + margin) + 1e-6)


def photometric_residual(prev_gray: np.ndarray, cur_gray: np.ndarray, depth: np.ndarray, H: np.ndarray,
                         kt: np.ndarray, step: int, cfg: MotionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Rigid-warp photometric error (grey levels) and occluded fraction on step x step blocks: float32 [h/step, w/step].

    The previous frame is warped by the rigid flow that depth and pose predict (not by DIS: DIS follows the
    background over small moving objects). The error is sampling-insensitive (Birchfield-Tomasi style): a
    pixel counts only by how far it lies outside the grey range of the other image's k x k neighbourhood
    (k = 2 photo_tol_px + 1), both ways, so misalignment up to photo_tol_px pixels (pose and depth
    errors, resampling) costs nothing while a moving textured surface does. Pixels whose rigid end point
    leaves the image or is hidden by a nearer surface (`occluded_in_previous`) have no error.
    """
    h, w = cur_gray.shape[:2]
    r = max(1, cfg.photo_scale)
    hs, ws = -(-h // r), -(-w // r)
    d = np.asarray(depth, dtype=np.float32)
    d = d if r == 1 else cv2.resize(d, (ws, hs), interpolation=cv2.INTER_NEAREST)
    inv = np.where(np.isfinite(d) & (d > 0), 1.0 / np.maximum(d, 1e-6), 0.0).astype(np.float32)
    x, y = _block_coords(h, w, r)
    mx = H[0, 0] * x + H[0, 1] * y + H[0, 2]
    my = H[1, 0] * x + H[1, 1] * y + H[1, 2]
    mz = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    px, py = _rigid_points((mx, my, mz), inv, kt)
    inside = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
    occluded = occluded_in_previous(px, py, inv, r, cfg.occlusion_margin)
    if r > 1:   # end points are linear in x, so bilinear upsampling of them is exact away from depth edges
        px = cv2.resize(px.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        py = cv2.resize(py.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    warped = cv2.remap(prev_gray, px.astype(np.float32), py.astype(np.float32), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    ker = np.ones((2 * cfg.photo_tol_px + 1,) * 2, np.uint8)
    # Birchfield-Tomasi: distance of each image to the other's local grey range, the smaller of both ways
    e1 = cv2.max(cv2.subtract(cur_gray, cv2.dilate(warped, ker)), cv2.subtract(cv2.erode(warped, ker), cur_gray))
    e2 = cv2.max(cv2.subtract(warped, cv2.dilate(cur_gray, ker)), cv2.subtract(cv2.erode(cur_gray, ker), warped))
    err = cv2.min(e1, e2)
    err = (err if err.ndim == 2 else err.max(axis=2)).astype(np.float32)
    out = (-(-w // step), -(-h // step))
    bad = (occluded | ~inside).astype(np.float32)
    if r > 1:
        bad = cv2.resize(bad, (w, h), interpolation=cv2.INTER_NEAREST)
    err[bad > 0] = 0.0
    return (cv2.resize(err, out, interpolation=cv2.INTER_AREA),
            cv2.resize(bad, out, interpolation=cv2.INTER_AREA))


def _upsample(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bilinear resize of a float32 block map to [h, w] (a no-op at full size)."""
    return a if a.shape == (h, w) else cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)


def ego_residual(flow: np.ndarray, K: np.ndarray, ego: dict, cfg: MotionConfig,
                 gray: np.ndarray | None = None,
                 depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Ego-compensated residual, static parallax |d| and texture, float32 [H, W] (pixels; grey levels / px).

    With `gray` (the current frame, uint8 [H, W]) the residual vector r is measured through the local
    structure tensor S: sqrt(r^T S r / lambda_max(S)), so only the flow component across image edges
    counts (along a straight edge the flow is not observable: the aperture problem); texture is
    sqrt(lambda_max) (grey levels per pixel), the gradient strength used by the texture gate.
    """
    h, w = flow.shape[:2]
    res, par, tex = _residual_blocks(flow, K, ego, cfg, gray, depth)
    return _upsample(res, h, w), _upsample(par, h, w), None if tex is None else _upsample(tex, h, w)


def _structure_tensor(gray: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Structure tensor (Sxx, Sxy, Syy) float32 [h, w] of uint8 `gray`, in (grey levels per image pixel)^2."""
    # 3x3 Sobel = 8 x the gradient per (block) pixel; a block pixel is `step` image pixels
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / (8 * step))
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / (8 * step))
    box = (5, 5)
    return cv2.blur(gx * gx, box), cv2.blur(gx * gy, box), cv2.blur(gy * gy, box)


def _half_line_offset(dx: np.ndarray, dy: np.ndarray, qx: np.ndarray, qy: np.ndarray,
                      K: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vector (px) from the nearest static position to the observed parallax (dx, dy): (rx, ry).

    Static positions form the half-line from q (the point at infinity) along s = (K t)_xy - (K t)_z q:
    towards the epipole for forward motion (t_z > 0, where they also stop at the epipole), away from
    it for backward motion, along (fx tx, fy ty) for sideways motion. The offset's component across
    the line is the epipolar distance in the previous image; along the line, flow of the wrong sign
    (towards where no static point can go) is the cue for pure forward translation.
    """
    kt = (K @ t).astype(np.float32)
    sx, sy = kt[0] - kt[2] * qx, kt[1] - kt[2] * qy
    norm = np.maximum(np.sqrt(sx * sx + sy * sy), 1e-6)
    ex, ey = sx / norm, sy / norm
    along = dx * ex + dy * ey                # + towards where static points go
    hi = norm / kt[2] if kt[2] > 1e-6 else np.float32(np.inf)
    nearest = np.clip(along, 0.0, hi)        # nearest feasible static position on the half-line
    return dx - nearest * ex, dy - nearest * ey


def half_line_distance(dx: np.ndarray, dy: np.ndarray, qx: np.ndarray, qy: np.ndarray,
                       K: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Distance (px) from parallax (dx, dy) to the static half-line from q (see `_half_line_offset`)."""
    rx, ry = _half_line_offset(dx, dy, qx, qy, K, t)
    return np.sqrt(rx * rx + ry * ry)


def _kernel(size: int) -> np.ndarray:
    """Elliptic structuring element of size x size pixels."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def motion_threshold(parallax: np.ndarray | None, ego: dict, cfg: MotionConfig, width: int,
                     texture: np.ndarray | None = None) -> np.ndarray | float:
    """Per-pixel threshold (px): t_motion + t_rel |d| where the pose is used; infinite where untextured
    or where the static parallax |d| exceeds max_parallax_frac * width (image pixels)."""
    thr: np.ndarray | float = cfg.t_motion
    if parallax is not None and ego["mode"] != "magnitude":
        rel = cfg.t_rel_depth if ego.get("depth_scale") is not None else cfg.t_rel
        thr = cfg.t_motion + rel * parallax
        if cfg.max_parallax_frac > 0:
            thr = np.where(parallax <= cfg.max_parallax_frac * width, thr, np.float32(np.inf))
    if texture is not None and cfg.min_texture > 0:
        thr = np.where(texture >= cfg.min_texture, thr, np.float32(np.inf))
    return thr if np.isscalar(thr) else np.asarray(thr, dtype=np.float32)


def segment_objects(residual: np.ndarray, threshold: np.ndarray | float, cfg: MotionConfig,
                    step: int = 1, out_shape: tuple[int, int] | None = None, seeds: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, list[MotionObject]]:
    """Threshold, clean and split a residual map (px, on step x step blocks): (mask uint8, labels int32, objects).

    residual and threshold (scalar or same shape) are float32 [h, w] on blocks of `step` image pixels;
    the outputs are on the image grid `out_shape` (default h*step x w*step), with areas and boxes in
    image pixels; kernel sizes and the minimum area in `cfg` are in image pixels too.
    """
    hs, ws = residual.shape
    H, W = out_shape if out_shape is not None else (hs * step, ws * step)
    # Paper Sec. 3.1.1: M_dyn(x, y) = 1 if |F(x, y)| > T_motion (ours: on the ego-compensated residual)
    mask = (residual > threshold).astype(np.uint8)
    k_open, k_close = (max(1, int(round(k / step))) for k in (cfg.open_px, cfg.close_px))
    if cfg.open_px > 1 and k_open > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _kernel(k_open))
    if cfg.close_px > 1 and k_close > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _kernel(k_close))
    n, comp, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=cfg.connectivity, ltype=cv2.CV_32S)
    min_blocks = cfg.min_area(H, W) / float(step * step)
    lut = np.zeros(n, dtype=np.int32)
    boxes: list[tuple[int, int, int, int]] = []
    seeded = None
    if seeds is not None:
        seeded = np.zeros(n, bool)
        seeded[comp[seeds & (mask > 0)]] = True
    for i in range(1, n):
        x0, y0, bw, bh, area = (int(a) for a in stats[i])
        if area < min_blocks or (seeded is not None and not seeded[i]):
            continue
        lut[i] = len(boxes) + 1
        boxes.append((x0 * step, y0 * step, min(W, (x0 + bw) * step) - 1, min(H, (y0 + bh) * step) - 1))
    labels = lut[comp]
    if step > 1:
        labels = cv2.resize(labels, (ws * step, hs * step), interpolation=cv2.INTER_NEAREST)
    labels = np.ascontiguousarray(labels[:H, :W])
    areas = np.bincount(labels.ravel(), minlength=len(boxes) + 1)
    objects = [MotionObject(label=k + 1, area=int(areas[k + 1]), bbox=box) for k, box in enumerate(boxes)]
    return (labels > 0).astype(np.uint8), labels, objects


def estimate_motion(prev_bgr: np.ndarray, cur_bgr: np.ndarray, K: np.ndarray, cfg: MotionConfig,
                    estimator: FlowEstimator | None = None, depth: np.ndarray | None = None) -> MotionResult:
    """Moving objects of the current frame from (previous, current) uint8 BGR [H, W, 3] and K 3x3 (pixels).

    Frame 0 of a video has no previous frame: pass frame 1 as `prev_bgr` (see `reference_index`); the
    mask is then that of frame 0 against frame 1 and the flow points into frame 1. Pass a
    `FlowEstimator` built once per video to avoid re-creating the DIS object.

    `depth` (optional, float [H, W] of the current frame in any scale, e.g. the static net's depth;
    <= 0 or non-finite = unknown) turns the half-line test into a rigid-flow test: each static pixel
    must move by the parallax its depth predicts, which also finds objects moving along their
    epipolar line (oncoming, or slower than the camera), as long as the depth there is not already
    corrupted by the motion (the static net's "holes" for same-speed cars are not).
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
    h, w = cur_g.shape
    if depth is not None and np.shape(depth) != cur_g.shape:
        raise InputError(f"depth shape {np.shape(depth)} differs from the frame's {cur_g.shape}")
    res_b, par_b, tex_b = _residual_blocks(flow, K, ego, cfg, cur_g if cfg.aperture else None, depth,
                                           (prev_bgr, cur_bgr))
    t3 = time.perf_counter()
    thr = motion_threshold(par_b, ego, cfg, w, tex_b)
    photo = ego.pop("photo", None)
    score = res_b / thr
    seeds = None
    if photo is not None:
        import os
        mode = os.environ.get("XCOMB", "hyst")
        ps = photo / cfg.t_photo
        if mode == "max":
            score = np.maximum(score, ps)
        elif mode == "photo":
            score = ps
        elif mode == "hyst":
            lo = float(os.environ.get("XLO", "0.5"))
            seeds = ps > 1.0
            score = np.maximum(score, ps / lo)
    mask, labels, objects = segment_objects(score, 1.0, cfg, max(1, cfg.residual_step), (h, w), seeds)
    residual = _upsample(res_b, h, w)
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
