"""Moving-object masks from optical flow with ego-motion compensation (NumPy + OpenCV, no torch).

Pipeline per frame pair (previous frame t-1, current frame t; the runtime and the trainer both call
`estimate_motion`):

1. Dense flow with OpenCV DIS on frame t's grid, pointing into frame t-1:
   ``cur(x) ~ prev(x + flow(x))`` (pixels).
2. Ego-motion: the flow sampled on a grid gives correspondences ``x_cur -> x_prev``; an essential
   matrix by RANSAC with the intrinsics K and its decomposition (cheirality vote) give the relative
   pose ``X_prev = R X_cur + t`` (|t| = 1, scale unknown).
3. Residual without depth (pixels, in the previous image): remove the rotation, ``q = K R K^-1 x`` is
   where a point at infinity lands; a static point of any positive depth lands on the half-line from
   ``q`` towards the epipole ``e = K t`` (for forward motion, on the segment ``[q, e]``). The residual
   is the distance of ``x + flow(x)`` to that half-line: its component across the epipolar line (the
   one-sided epipolar distance in the previous image: only the flow end point is noisy) and its
   component along the line pointing the wrong way (the cue for a car ahead pulling away). It is
   measured through the local structure tensor (only the component across image edges counts: the
   aperture problem); untextured pixels and static parallax too large for DIS are not judged. It is
   computed on ``residual_step`` blocks (DIS "fast" works at 1/4 size anyway).
   Fallbacks: camera barely moving (median flow < ``min_parallax``): raw flow magnitude (paper
   Sec. 3.1.1); camera only rotating: rotation-compensated magnitude; RANSAC failing: raw magnitude.
4. With a depth map of the current frame (any global scale, e.g. the static net's depth):
   a. scale: the translation K t in the depth's units is fitted robustly (median scale along the
      essential-matrix translation, then Gauss-Newton with Cauchy weights) so that the rigid flow of
      the depth matches the observed flow on the static majority; this absorbs the depth's global
      scale exactly (depth x 1.7 gives the same mask);
   b. the depth's own error is measured on the static scene (`depth_error_ratio`: ~0.05 with exact
      depth, the flow's own error; more with a net's depth) and sets the tolerance of c.;
   c. photometric test (the cue that decides): the previous frame, sampled where the *rigid* flow sends
      each pixel, must match the current frame (colour, sampling-insensitive, tolerant to the measured
      depth error along the epipolar line; disocclusions beside poles and corners masked by a z-buffer;
      every 2nd pixel first, then full size around candidates). DIS cannot provide this: it follows the
      background over small moving objects (their DIS flow error is ~7 px median on the generator), so
      their flow looks static although their pixels do not move as their depth predicts. The DIS flow
      against the rigid flow is still the `residual` output (and decides with photometric=False), but
      it fires at depth edges, where DIS smooths, and added nothing on the generator;
   d. after segmentation each object snaps to the depth-consistent pixels connected to its detection
      (`refine_with_depth`): fills untextured insides, trims the background the block grid added.
5. Paper Sec. 3.1.1: M_dyn = |F| > T_motion; ours thresholds the ego-compensated residual (or the
   photometric error) instead, then a morphological open/close and connected components with a
   minimum area give the objects.

Measured at 192 x 640 on the generator (DIS flow, seeds 0-5, frames 1-7, mask IoU pooled over frames,
against all true moving objects): without depth 0.10 (mixed), 0.04 (targets5), 0.18 (speed-high), 0.00
(same-speed); with the generator's depth (identical with depth x 1.7) 0.48, 0.49, 0.61, 0.48; with that
depth blurred, 10 % wrong (smooth field) and x 1.7, 0.30, 0.25, 0.36, 0.20. Static scenario: 0.07 % of
static pixels flagged with depth (objects on 7 % of frames), 0.12 % without. About 40 % of the object
frames move less than 1 px against their rigid flow (slow or far objects), which two frames cannot
show; on the others the IoU is 0.52 / 0.61 / 0.63 / 0.48.

Limitations (see shared/ANCHORS.md, "the hard case"): without depth, an object moving along its own
epipolar line in the static direction (oncoming traffic, traffic ahead slower than the camera, a car
at the camera's speed) looks like a static point at another depth and is not found; only crossing
objects and objects pulling away are. With depth, an object's image motion must differ from its
rigid motion by more than about a pixel and it must be textured enough for the photometric test;
where the depth itself is wrong (a net's "hole" at a same-speed car) the test sees what the depth says.
DIS also loses large displacements near the image bottom.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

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
    # --- with a depth map (estimate_motion(..., depth=...)) ---
    t_motion_depth: float = 2.0       # photometric=False only: threshold on the DIS-vs-rigid flow residual
    t_rel_depth: float = 0.15         # (px) plus this fraction of the rigid parallax (or the depth's error)
    fit_max_points: int = 1000        # blocks used for the translation-scale fit
    fit_iters: int = 4                # its Gauss-Newton iterations (0 = scale along the E translation only)
    fit_cauchy_px: float = 1.0        # Cauchy scale (px) of its robust weights
    depth_tol_min: float = 0.03       # relative depth error tolerated at least (photometric test) ...
    depth_tol_gain: float = 1.5       # ... or this multiple of the error measured on the static scene
    depth_tol_max: float = 0.3        # ... at most
    photometric: bool = True          # the rigid-warp photometric test (needs depth)
    t_photo: float = 1.0              # its threshold: block-mean error (grey levels) ...
    photo_noise_gain: float = 3.0     # ... or this multiple of the median block error (image noise)
    photo_scale: int = 2              # first pass: every photo_scale-th pixel (tolerates photo_scale / 2 px)
    photo_screen: float = 0.7         # second pass at full size where the first exceeds this x the threshold
    photo_screen_blocks: int = 6      # ... in at least this many blocks close together
    occlusion_margin: float = 0.1     # relative inverse-depth margin of the occlusion (z-buffer) test
    depth_refine: bool = True         # snap each object to its depth-consistent pixels ...
    refine_grow_px: int = 8           # ... within this margin (px) of its box
    refine_tol: float = 0.05          # ... and this relative inverse-depth tolerance

    def __post_init__(self) -> None:
        """Reject settings the block and grid arithmetic cannot use, with a one-line message."""
        if self.residual_step < 1 or self.photo_scale < 1 or self.residual_step % self.photo_scale:
            raise InputError(f"photo_scale ({self.photo_scale}) must be >= 1 and divide residual_step "
                             f"({self.residual_step})")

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
    residual: np.ndarray      # float32 [H, W], pixels, ego-motion compensated (flow test)
    mask: np.ndarray          # uint8 [H, W], 0/1, after morphology and the area filter
    labels: np.ndarray        # int32 [H, W], 0 = static, 1..k = objects
    objects: list[MotionObject]
    ego: dict = field(default_factory=dict)     # mode, used, inlier_ratio, median_flow_px, parallax_px, R, t,
                                                # depth_scale, t_depth, depth_rel_err, depth_tol, photo_threshold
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


class _Blocks(NamedTuple):
    """Per-block geometry (float32 [h/step, w/step]): centres, flow end points, structure tensor, texture."""

    x: np.ndarray
    y: np.ndarray
    x2: np.ndarray
    y2: np.ndarray
    tensor: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None   # Sxx, Sxy, Syy, lambda_max
    texture: np.ndarray | None                                            # sqrt(lambda_max), grey levels / px


def _blocks(flow: np.ndarray, gray: np.ndarray | None, step: int) -> _Blocks:
    """Block means of the flow (end points, px) and of the grey image's structure tensor."""
    h, w = flow.shape[:2]
    small = (-(-w // step), -(-h // step))
    f = flow if step == 1 else cv2.resize(flow, small, interpolation=cv2.INTER_AREA)
    x, y = _block_coords(h, w, step)
    tensor = texture = None
    if gray is not None:
        g = gray if step == 1 else cv2.resize(gray, small, interpolation=cv2.INTER_AREA)
        sxx, sxy, syy = _structure_tensor(g, step)
        lam = 0.5 * (sxx + syy + np.sqrt((sxx - syy) ** 2 + 4.0 * sxy * sxy))
        tensor, texture = (sxx, sxy, syy, lam), np.sqrt(lam).astype(np.float32)
    return _Blocks(x, y, x + f[..., 0], y + f[..., 1], tensor, texture)


def _aperture_norm(rx: np.ndarray, ry: np.ndarray, tensor: tuple[np.ndarray, ...] | None) -> np.ndarray:
    """Length (px) of offsets (rx, ry), counting only their part across image edges when `tensor` is given."""
    if tensor is None:
        return np.sqrt(rx * rx + ry * ry).astype(np.float32)
    sxx, sxy, syy, lam = tensor
    quad = (sxx * rx * rx + 2.0 * sxy * rx * ry + syy * ry * ry) / np.maximum(lam, 1e-6)
    return np.sqrt(np.maximum(quad, 0.0)).astype(np.float32)


class _Residual(NamedTuple):
    """Block maps (float32 [h/step, w/step]): flow residual (px), parallax (px), texture, photometric error."""

    residual: np.ndarray
    parallax: np.ndarray
    texture: np.ndarray | None
    photo: np.ndarray | None        # grey levels (block mean), only with depth
    judged: np.ndarray | None       # fraction of each block the photometric test judged


def _residual_blocks(flow: np.ndarray, K: np.ndarray, ego: dict, cfg: MotionConfig, gray: np.ndarray | None,
                     depth: np.ndarray | None = None,
                     images: tuple[np.ndarray, np.ndarray] | None = None) -> _Residual:
    """Residual, static parallax (px), texture and (with depth and images) photometric error on blocks.

    images: (previous, current) uint8 BGR or grey frames for the photometric test. Sets ego["depth_scale"]
    (None unless `depth`, float [H, W] of any scale, <= 0 or NaN = unknown, was used) and its companions.
    """
    h, w = flow.shape[:2]
    step = max(1, cfg.residual_step)
    b = _blocks(flow, gray, step)
    ego["depth_scale"] = None
    photo = judged = None
    if ego["mode"] == "magnitude":
        rx, ry = b.x2 - b.x, b.y2 - b.y
        par = np.sqrt(rx * rx + ry * ry)
    else:
        H = K @ ego["R"] @ np.linalg.inv(K)
        m = _rotated_rays(H, b.x, b.y)
        qx, qy = m[0] / m[2], m[1] / m[2]
        dx, dy = b.x2 - qx, b.y2 - qy            # translational parallax (px): flow minus the rotation's flow
        par = np.sqrt(dx * dx + dy * dy)
        rigid = None
        if ego["mode"] == "essential" and depth is not None:
            rigid = _rigid_residual(b, m, (qx, qy), par, K, H, ego, cfg, depth, images, (h, w, step))
        if rigid is not None:
            rx, ry, par, photo, judged = rigid
        elif ego["mode"] == "rotation":
            rx, ry = dx, dy
        else:
            rx, ry = _half_line_offset(dx, dy, qx, qy, K, ego["t"])
    res = _aperture_norm(rx, ry, b.tensor)
    res[(b.x2 < 0) | (b.x2 > w - 1) | (b.y2 < 0) | (b.y2 > h - 1)] = 0.0   # flow leaves the image: no evidence
    if judged is not None:
        res[judged < 0.75] = 0.0     # mostly uncovered since the previous frame: the flow there is a guess
    return _Residual(res, par.astype(np.float32), b.texture, photo, judged)


def _rigid_residual(b: _Blocks, m: tuple[np.ndarray, ...], q: tuple[np.ndarray, np.ndarray], par: np.ndarray,
                    K: np.ndarray, H: np.ndarray, ego: dict, cfg: MotionConfig, depth: np.ndarray,
                    images: tuple[np.ndarray, np.ndarray] | None, size: tuple[int, int, int]) -> tuple | None:
    """Depth path: fit the translation scale, then (rx, ry, rigid parallax, photo, judged) on blocks; None if no fit."""
    h, w, step = size
    inv_full = inverse_depth(depth)
    small = (-(-w // step), -(-h // step))
    inv = inv_full if step == 1 else cv2.resize(inv_full, small, interpolation=cv2.INTER_AREA)
    ok = _fit_mask(inv, par, b.texture, b.x2, b.y2, w, h, cfg)
    kt = fit_translation(b.x2, b.y2, m, inv, K @ ego["t"], ok, b.tensor, cfg)
    if kt is None:
        return None
    px, py = _rigid_points(m, inv, kt)
    rel = depth_error_ratio(b.x2, b.y2, px, py, q[0], q[1], ok)
    tol = float(np.clip(cfg.depth_tol_gain * rel, cfg.depth_tol_min, cfg.depth_tol_max))
    t_depth = np.linalg.solve(K, kt)
    ego.update(depth_scale=float(np.linalg.norm(t_depth)), t_depth=t_depth, depth_rel_err=rel, depth_tol=tol)
    rx, ry = b.x2 - px, b.y2 - py
    rigid_par = np.sqrt((px - q[0]) ** 2 + (py - q[1]) ** 2)
    photo = judged = None
    if images is not None and cfg.photometric:
        prev_img, cur_img = images
        photo, judged = photometric_residual(prev_img, cur_img, inv_full, H, kt, step, cfg, tol)
    return rx, ry, rigid_par, photo, judged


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


def depth_error_ratio(x2: np.ndarray, y2: np.ndarray, px: np.ndarray, py: np.ndarray, qx: np.ndarray,
                      qy: np.ndarray, ok: np.ndarray, min_parallax: float = 3.0) -> float:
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


def _half_sample_range(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range (lo, hi) of each pixel and the half-way samples towards its 4 neighbours, uint8 like img."""
    pad = cv2.copyMakeBorder(img, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    c = pad[1:-1, 1:-1]
    lo = hi = c
    for dy, dx in ((0, -1), (0, 1), (-1, 0), (1, 0)):
        nb = pad[1 + dy: pad.shape[0] - 1 + dy, 1 + dx: pad.shape[1] - 1 + dx]
        half = cv2.addWeighted(c, 0.5, nb, 0.5, 0.0)
        lo, hi = cv2.min(lo, half), cv2.max(hi, half)
    return lo, hi


def _half_sample_error(cur: np.ndarray, warps: list[np.ndarray]) -> np.ndarray:
    """Birchfield-Tomasi error (grey levels) of `cur` against warped images, uint8 [h, w](, C): uint8 [h, w].

    Images on a grid of spacing s pixels; each pixel's range spans the half-way samples to its neighbours,
    s / 2 pixels away. `cur` is compared with the range spanned by all warps and the warps' span with
    cur's range; the smaller excess is kept, the largest over colour channels.
    """
    wmin = wmax = warps[0]
    for wp in warps[1:]:
        wmin, wmax = cv2.min(wmin, wp), cv2.max(wmax, wp)
    lo, _ = _half_sample_range(wmin)
    _, hi = _half_sample_range(wmax)
    clo, chi = _half_sample_range(cur)
    e1 = cv2.max(cv2.subtract(cur, hi), cv2.subtract(lo, cur))
    e2 = cv2.max(cv2.subtract(wmin, chi), cv2.subtract(clo, wmax))
    return _channel_max(cv2.min(e1, e2))


def _brightness_offset(cur: np.ndarray, warped: np.ndarray, good: np.ndarray, stride: int = 4) -> tuple:
    """Median grey-level offset cur - warped per channel over `good` pixels, sampled every `stride` pixels
    (a gain change between the frames): a 4-tuple for cv2.subtract."""
    sel = good[::stride, ::stride] > 0
    if np.count_nonzero(sel) < 100:
        return (0.0, 0.0, 0.0, 0.0)
    diff = (cur[::stride, ::stride].astype(np.int16) - warped[::stride, ::stride].astype(np.int16))[sel]
    med = np.median(diff, axis=0) if diff.ndim == 2 else np.array([np.median(diff)])
    return tuple(float(v) for v in med) + (0.0,) * (4 - len(med))


def _window_error(cur: np.ndarray, warps: list[np.ndarray]) -> np.ndarray:
    """Birchfield-Tomasi style error (grey levels) of full-size `cur` against warps, uint8 [h, w](, C): uint8 [h, w].

    Each image is compared with the range of the other over its 3 x 3 neighbourhood (all warps pooled),
    both ways, and the smaller excess is kept (the largest over colour channels): a misalignment up to
    1 px costs nothing.
    """
    ker = np.ones((3, 3), np.uint8)
    wmin = wmax = warps[0]
    for wp in warps[1:]:
        wmin, wmax = cv2.min(wmin, wp), cv2.max(wmax, wp)
    e1 = cv2.max(cv2.subtract(cur, cv2.dilate(wmax, ker)), cv2.subtract(cv2.erode(wmin, ker), cur))
    e2 = cv2.max(cv2.subtract(wmin, cv2.dilate(cur, ker)), cv2.subtract(cv2.erode(cur, ker), wmax))
    return _channel_max(cv2.min(e1, e2))


def _channel_max(err: np.ndarray) -> np.ndarray:
    """Largest value over the channels of a uint8 [h, w, C] image (a grey image is returned as is)."""
    if err.ndim == 2:
        return err
    chans = cv2.split(err)
    out = chans[0]
    for c in chans[1:]:
        out = cv2.max(out, c)
    return out


def _rigid_warps(prev_img: np.ndarray, H: np.ndarray, kt: np.ndarray, inv: np.ndarray, x: np.ndarray,
                 y: np.ndarray, depth_tol: float) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The previous frame sampled at the rigid end points of pixels (x, y) (image px, float32 [h, w]) of inverse
    depth inv, at the depth and at depth x (1 -+ depth_tol): (warps, px, py) with the central end points."""
    m = _rotated_rays(H, x, y)
    px, py = _rigid_points(m, inv, kt)
    ends = [(px, py)]
    if depth_tol > 0:     # a relative depth error moves the match along the epipolar line
        ends += [_rigid_points(m, inv * np.float32(1.0 + f), kt) for f in (-depth_tol, depth_tol)]
    warps = [cv2.remap(prev_img, ex, ey, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for ex, ey in ends]
    return warps, px, py


def photometric_residual(prev_img: np.ndarray, cur_img: np.ndarray, inv_full: np.ndarray, H: np.ndarray,
                         kt: np.ndarray, step: int, cfg: MotionConfig,
                         depth_tol: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Rigid-warp photometric error (grey levels) and judged fraction on step x step blocks: float32 [h/step, w/step].

    prev_img, cur_img: uint8 [H, W, 3] (BGR) or [H, W]; inv_full: inverse depth float32 [H, W] of the
    current frame; H = K R K^-1; kt = K t in the depth's units. The current frame is compared with the
    previous one sampled where the rigid flow sends each pixel (not where DIS does: DIS follows the
    background over small moving objects), at the depth and at depth x (1 -+ depth_tol), whose matches
    lie along the epipolar line, with a sampling-insensitive (Birchfield-Tomasi style) error: a small
    misalignment costs nothing, a moving textured surface does. Two passes: every photo_scale-th pixel
    (`_half_sample_error`, tolerating photo_scale / 2 px), then the full-size error (`_window_error`,
    1 px) inside the boxes of blocks above photo_screen x the threshold, which replaces the first pass
    there. A global brightness offset is removed. Cells whose rigid end point leaves the image or is
    hidden by a nearer surface (`occluded_in_previous`) are not judged (error 0).
    """
    h, w = cur_img.shape[:2]
    r = max(1, cfg.photo_scale)
    cur = np.ascontiguousarray(cur_img[::r, ::r])
    inv = np.ascontiguousarray(inv_full[::r, ::r])
    hs, ws = inv.shape
    x = np.broadcast_to(np.arange(ws, dtype=np.float32)[None, :] * np.float32(r), (hs, ws))
    y = np.broadcast_to(np.arange(hs, dtype=np.float32)[:, None] * np.float32(r), (hs, ws))
    warps, px, py = _rigid_warps(prev_img, H, kt, inv, x, y, depth_tol)
    bad = ~((px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1))
    bad |= occluded_in_previous(px, py, inv, r, cfg.occlusion_margin)
    good = (~bad).astype(np.uint8)
    offset = _brightness_offset(cur, warps[0], good)
    shift = any(abs(v) >= 1.0 for v in offset)
    err = cv2.multiply(_half_sample_error(cv2.subtract(cur, offset) if shift else cur, warps), good)
    out = (-(-w // step), -(-h // step))
    photo = cv2.resize(err.astype(np.float32), out, interpolation=cv2.INTER_AREA)
    judged = cv2.resize(good.astype(np.float32), out, interpolation=cv2.INTER_AREA)
    if r == 1 or cfg.photo_screen <= 0:
        return photo, judged
    screen = (photo > cfg.photo_screen * photo_threshold(photo, judged, cfg)).astype(np.uint8)
    for bx, by, bw, bh in _screened_boxes(screen, cfg.photo_screen_blocks):
        x0, y0, x1, y1 = bx * step, by * step, min(w, (bx + bw) * step), min(h, (by + bh) * step)
        xs = np.arange(x0, x1, dtype=np.float32)
        ys = np.arange(y0, y1, dtype=np.float32)
        xc, yc = np.broadcast_to(xs[None, :], (len(ys), len(xs))), np.broadcast_to(ys[:, None], (len(ys), len(xs)))
        fw, _, _ = _rigid_warps(prev_img, H, kt, inv_full[y0:y1, x0:x1], xc, yc, depth_tol)
        cc = cur_img[y0:y1, x0:x1]
        full = _window_error(cv2.subtract(cc, offset) if shift else cc, fw)
        g = cv2.resize(good[y0 // r:y1 // r, x0 // r:x1 // r], (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        full = cv2.multiply(full, g).astype(np.float32)
        nb = (-(-(y1 - y0) // step), -(-(x1 - x0) // step))
        photo[by:by + nb[0], bx:bx + nb[1]] = cv2.resize(full, (nb[1], nb[0]), interpolation=cv2.INTER_AREA)
    return photo, judged


def _screened_boxes(screen: np.ndarray, min_blocks: int, gap: int = 4) -> list[tuple[int, int, int, int]]:
    """Boxes (x, y, w, h in blocks) around groups of >= min_blocks screened blocks (uint8 [h, w]), groups
    closer than `gap` blocks merged so that few, larger crops are processed."""
    n, comp, stats, _ = cv2.connectedComponentsWithStats(cv2.dilate(screen, np.ones((3, 3), np.uint8)),
                                                         connectivity=8)
    count = np.bincount(comp[screen > 0], minlength=n)       # screened blocks per group
    boxes = [[int(v) for v in stats[i][:4]] for i in range(1, n) if count[i] >= min_blocks]
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                if (a[0] - gap < b[0] + b[2] and b[0] - gap < a[0] + a[2]
                        and a[1] - gap < b[1] + b[3] and b[1] - gap < a[1] + a[3]):
                    x0, y0 = min(a[0], b[0]), min(a[1], b[1])
                    boxes[i] = [x0, y0, max(a[0] + a[2], b[0] + b[2]) - x0, max(a[1] + a[3], b[1] + b[3]) - y0]
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return [tuple(b) for b in boxes]


def photo_threshold(photo: np.ndarray, judged: np.ndarray, cfg: MotionConfig) -> float:
    """Threshold (grey levels) on the block photometric error: t_photo, raised to photo_noise_gain x the
    median over judged blocks when the images are noisy (the static majority sets the noise level)."""
    sel = judged > 0.75
    noise = float(np.median(photo[sel])) if np.any(sel) else 0.0
    return max(cfg.t_photo, cfg.photo_noise_gain * noise)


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
    sqrt(lambda_max) (grey levels per pixel), the gradient strength used by the texture gate. With
    `depth` the residual is the flow's offset from the rigid flow of that depth (no photometric test).
    """
    h, w = flow.shape[:2]
    r = _residual_blocks(flow, K, ego, cfg, gray, depth)
    tex = None if r.texture is None else _upsample(r.texture, h, w)
    return _upsample(r.residual, h, w), _upsample(r.parallax, h, w), tex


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
    """Per-pixel threshold (px) on the flow residual: t_motion + t_rel |d| where the pose is used (with depth:
    t_motion_depth + max(t_rel_depth, measured depth error) |d|); infinite where untextured or where the
    static parallax |d| exceeds max_parallax_frac * width (image pixels)."""
    thr: np.ndarray | float = cfg.t_motion
    if parallax is not None and ego["mode"] != "magnitude":
        with_depth = ego.get("depth_scale") is not None
        if with_depth:
            rel = max(cfg.t_rel_depth, cfg.depth_tol_gain * ego.get("depth_rel_err", 0.0))
            thr = cfg.t_motion_depth + rel * parallax
        else:
            thr = cfg.t_motion + cfg.t_rel * parallax
        if cfg.max_parallax_frac > 0:
            thr = np.where(parallax <= cfg.max_parallax_frac * width, thr, np.float32(np.inf))
    if texture is not None and cfg.min_texture > 0:
        thr = np.where(texture >= cfg.min_texture, thr, np.float32(np.inf))
    return thr if np.isscalar(thr) else np.asarray(thr, dtype=np.float32)


def segment_objects(residual: np.ndarray, threshold: np.ndarray | float, cfg: MotionConfig,
                    step: int = 1, out_shape: tuple[int, int] | None = None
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
    for i in range(1, n):
        x0, y0, bw, bh, area = (int(a) for a in stats[i])
        if area < min_blocks:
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


def objects_from_labels(labels: np.ndarray, keep: list[int] | None = None) -> list[MotionObject]:
    """One MotionObject per label > 0 of int labels [H, W] (or per label in `keep` that is present):
    area (pixels) and inclusive bbox recounted from the labels."""
    wanted = [int(v) for v in np.unique(labels) if v > 0] if keep is None else keep
    out = []
    for k in wanted:
        ys, xs = np.nonzero(labels == k)
        if ys.size:
            out.append(MotionObject(label=k, area=int(ys.size),
                                    bbox=(int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max()))))
    return out


def refine_with_depth(labels: np.ndarray, objects: list[MotionObject], depth: np.ndarray,
                      cfg: MotionConfig) -> tuple[np.ndarray, list[MotionObject]]:
    """Snap each object to the depth-consistent pixels connected to its detection: (labels int32 [H, W], objects).

    depth: float [H, W] (any scale; <= 0 or NaN = unknown). An object's inverse depth is the median over
    its detected pixels; its new extent is the 4-connected region of pixels within refine_tol (relative)
    of it that touches the detection, inside the box grown by refine_grow_px. This fills the untextured
    inside that no residual sees and trims the background that the block grid or the trail uncovered
    behind a crossing object added. An object whose depth-consistent part would be under half its area
    keeps its detection. Objects are relabelled 1..k in order; boxes and areas are recomputed.
    """
    h, w = labels.shape
    d = np.asarray(depth, dtype=np.float32)
    g = max(0, int(cfg.refine_grow_px))
    out = np.zeros_like(labels)
    crops: list[tuple[int, int, int, int]] = []
    for obj in objects:
        x0, y0, x1, y1 = obj.bbox
        xa, ya, xb, yb = max(0, x0 - g), max(0, y0 - g), min(w, x1 + g + 1), min(h, y1 + g + 1)
        own = labels[ya:yb, xa:xb] == obj.label
        new = own
        inv = inverse_depth(d[ya:yb, xa:xb])
        seen = own & (inv > 0)
        if np.count_nonzero(seen) >= 0.5 * obj.area:
            ref = float(np.median(inv[seen]))
            cand = (np.abs(inv - ref) <= cfg.refine_tol * ref).astype(np.uint8)
            n, comp = cv2.connectedComponents(cand, connectivity=4)
            hit = np.zeros(n, bool)
            hit[comp[own & (cand > 0)]] = True
            hit[0] = False
            grown = hit[comp]
            if np.count_nonzero(grown) >= 0.5 * obj.area:
                new = grown
        view = out[ya:yb, xa:xb]
        view[new & (view == 0)] = len(crops) + 1
        crops.append((xa, ya, xb, yb))
    refined = []
    for k, (xa, ya, xb, yb) in enumerate(crops, start=1):
        ys, xs = np.nonzero(out[ya:yb, xa:xb] == k)
        if len(ys):
            refined.append(MotionObject(label=k, area=int(len(ys)),
                                        bbox=(xa + int(xs.min()), ya + int(ys.min()), xa + int(xs.max()),
                                              ya + int(ys.max()))))
    if len(refined) < len(crops):      # an object lost all its pixels to an earlier one: relabel densely
        lut = np.zeros(len(crops) + 1, np.int32)
        for i, obj in enumerate(refined, start=1):
            lut[obj.label] = i
        out = lut[out]
        refined = [MotionObject(label=i, area=o.area, bbox=o.bbox) for i, o in enumerate(refined, start=1)]
    return out, refined


def estimate_motion(prev_bgr: np.ndarray, cur_bgr: np.ndarray, K: np.ndarray, cfg: MotionConfig,
                    estimator: FlowEstimator | None = None, depth: np.ndarray | None = None) -> MotionResult:
    """Moving objects of the current frame from (previous, current) uint8 BGR [H, W, 3] and K 3x3 (pixels).

    Frame 0 of a video has no previous frame: pass frame 1 as `prev_bgr` (see `reference_index`); the
    mask is then that of frame 0 against frame 1 and the flow points into frame 1. Pass a
    `FlowEstimator` built once per video to avoid re-creating the DIS object.

    `depth` (optional, float [H, W] of the current frame in any global scale, e.g. the static net's
    depth; <= 0 or NaN = unknown) turns on the rigid test: the translation scale is fitted to the flow,
    and the previous frame sampled where the rigid flow of that depth sends each pixel must match the
    current frame (`photometric_residual`). This finds objects moving along their epipolar line
    (oncoming, slower than or as fast as the camera) as long as the depth there is not corrupted by the
    motion, and small objects that DIS does not follow; objects are then snapped to their
    depth-consistent pixels (`refine_with_depth`). ego gains depth_scale (|t| in depth units), t_depth,
    depth_rel_err, depth_tol and photo_threshold; `residual` is then the DIS flow's offset from the
    rigid flow (px).
    """
    t0 = time.perf_counter()
    prev_g, cur_g = to_gray(prev_bgr), to_gray(cur_bgr)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError("intrinsics K must be a finite 3x3 matrix with positive focal lengths")
    h, w = cur_g.shape
    if depth is not None and np.shape(depth) != cur_g.shape:
        raise InputError(f"depth shape {np.shape(depth)} differs from the frame's {cur_g.shape}")
    flow = compute_flow(prev_g, cur_g, cfg, estimator)
    t1 = time.perf_counter()
    ego = estimate_ego(flow, K, cfg)
    t2 = time.perf_counter()
    step = max(1, cfg.residual_step)
    r = _residual_blocks(flow, K, ego, cfg, cur_g if cfg.aperture else None, depth, (prev_bgr, cur_bgr))
    ego["photo_threshold"] = None
    if r.photo is not None:
        # with depth the photometric test decides: the flow test added false alarms at depth edges (where
        # DIS smooths) and no detections on the generator
        ego["photo_threshold"] = photo_threshold(r.photo, r.judged, cfg)
        score = r.photo / ego["photo_threshold"]
    else:
        score = r.residual / motion_threshold(r.parallax, ego, cfg, w, r.texture)
    t3 = time.perf_counter()
    mask, labels, objects = segment_objects(score, 1.0, cfg, step, (h, w))
    if depth is not None and cfg.depth_refine and ego["depth_scale"] is not None and objects:
        labels, objects = refine_with_depth(labels, objects, depth, cfg)
        mask = (labels > 0).astype(np.uint8)
    residual = _upsample(r.residual, h, w)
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
