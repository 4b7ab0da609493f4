"""Ego-compensated flow residual on blocks: rotation removed, distance to the static half-line, aperture."""
from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from .config import DepthGateConfig, EgoMotion, MotionConfig
from .ground_bound import RoadHint, ground_bounds, half_line
from .photometric import photometric_residual
from .rigid import (RATIO_MIN_PARALLAX_PX, _block_coords, _fit_mask, _rigid_points, _rotated_rays, depth_error_ratio,
                    fit_translation, inverse_depth)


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
    # with depth: the depth-free test's residual (px, distance to the static half-line) and its parallax
    half_line: np.ndarray | None = None
    half_parallax: np.ndarray | None = None
    skip: np.ndarray | None = None  # bool: blocks whose depth the photometric test did not trust (max_nearer)


class _Rigid(NamedTuple):
    """The depth path's block maps: offset (px) from the rigid flow, rigid parallax (px), photometric error
    (grey levels) and judged fraction (None without images), the blocks not trusted (bool)."""

    rx: np.ndarray
    ry: np.ndarray
    parallax: np.ndarray
    photo: np.ndarray | None
    judged: np.ndarray | None
    skip: np.ndarray | None


def _residual_blocks(flow: np.ndarray, K: np.ndarray, ego: EgoMotion, cfg: MotionConfig, gray: np.ndarray | None,
                     depth: np.ndarray | None = None,
                     images: tuple[np.ndarray, np.ndarray] | None = None, road: RoadHint | None = None) -> _Residual:
    """Residual, static parallax (px), texture and (with depth and images) photometric error on blocks.

    images: (previous, current) uint8 BGR or grey frames for the photometric test. Sets ego.depth_scale
    (None unless `depth`, float [H, W] of any scale, <= 0 or NaN = unknown, was used) and its companions.
    road: a depth map's road plane for the road's parallax bound of the half-line test (`ground_bound`),
    which runs without depth (without `road` the plane comes from the flow) and, joined to the
    photometric test (`depth_union`), with it (there only with `road`).
    """
    h, w = flow.shape[:2]
    step = max(1, cfg.residual_step)
    b = _blocks(flow, gray, step)
    ego.depth_scale = None
    rigid = half = half_par = None
    if ego.mode == "magnitude":
        rx, ry = b.x2 - b.x, b.y2 - b.y
        par = np.sqrt(rx * rx + ry * ry)
    else:
        H, m, qx, qy = _rotation_compensated(b, K, ego.R)
        dx, dy = b.x2 - qx, b.y2 - qy            # translational parallax (px): flow minus the rotation's flow
        par = np.sqrt(dx * dx + dy * dy)
        if ego.mode == "essential" and depth is not None:
            rigid = _rigid_residual(b, m, (qx, qy), par, K, H, ego, cfg, depth, images, (h, w, step), flow)
        rx, ry = dx, dy
        joined = rigid is not None and rigid.photo is not None and cfg.depth_union
        if ego.mode == "essential" and (rigid is None or joined):
            # joined to the photometric test, the road bound needs a road hint: the flow's own plane put
            # false objects on the generator's streets (exact depth, targets5: precision 0.88 -> 0.49)
            bounds = None if joined and road is None else \
                ground_bounds(dx, dy, m, (qx, qy), b.x, b.y, K, ego, step, cfg.max_parallax_frac * w,
                              cfg.ground_bound, road, b.texture, cfg.min_texture, (h, w))
            floor, ceil = (None, None) if bounds is None else bounds
            ego.ground_bound = floor is not None
            rx, ry = _half_line_offset(dx, dy, qx, qy, K, ego.t, floor, ceil)
            if rigid is not None:
                half, half_par = _aperture_norm(rx, ry, b.tensor), par.astype(np.float32)
        if rigid is not None:
            rx, ry, par = rigid.rx, rigid.ry, rigid.parallax
    res = _aperture_norm(rx, ry, b.tensor)
    judged = None if rigid is None else rigid.judged
    outside = (b.x2 < 0) | (b.x2 > w - 1) | (b.y2 < 0) | (b.y2 > h - 1)
    for r in (res, half):
        if r is not None:
            r[outside] = 0.0             # flow leaves the image: no evidence
            if judged is not None:
                r[judged < 0.75] = 0.0   # mostly uncovered since the previous frame: the flow there is a guess
    return _Residual(res, par.astype(np.float32), b.texture, None if rigid is None else rigid.photo, judged,
                     half, half_par, None if rigid is None else rigid.skip)


def _rotation_compensated(b: _Blocks, K: np.ndarray, R: np.ndarray
                          ) -> tuple[np.ndarray, tuple[np.ndarray, ...], np.ndarray, np.ndarray]:
    """The rotation's homography H = K R K^-1, the blocks' rotated rays m and their image points qx, qy
    (px): where each block would land in the previous frame were the camera only to turn."""
    H = K @ R @ np.linalg.inv(K)
    m = _rotated_rays(H, b.x, b.y)
    return H, m, m[0] / m[2], m[1] / m[2]


def _fit_depth(b: _Blocks, m: tuple[np.ndarray, ...], par: np.ndarray, K: np.ndarray, ego: EgoMotion,
               cfg: MotionConfig, inv_full: np.ndarray, size: tuple[int, int, int]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The depth test's fit: the translation's scale fitted to inverse depth inv_full float32 [H, W] on the
    blocks (size = (H, W, step)); (K t scaled [3], rigid end points px, py [h, w] px, the fit's blocks
    bool [h, w]) or None when no fit."""
    h, w, step = size
    small = (-(-w // step), -(-h // step))
    inv = inv_full if step == 1 else cv2.resize(inv_full, small, interpolation=cv2.INTER_AREA)
    ok = _fit_mask(inv, par, b.texture, b.x2, b.y2, w, h, cfg)
    kt = fit_translation(b.x2, b.y2, m, inv, K @ ego.t, ok, b.tensor, cfg)
    if kt is None:
        return None
    px, py = _rigid_points(m, inv, kt)
    return kt, px, py, ok


def _rigid_residual(b: _Blocks, m: tuple[np.ndarray, ...], q: tuple[np.ndarray, np.ndarray], par: np.ndarray,
                    K: np.ndarray, H: np.ndarray, ego: EgoMotion, cfg: MotionConfig, depth: np.ndarray,
                    images: tuple[np.ndarray, np.ndarray] | None, size: tuple[int, int, int],
                    flow: np.ndarray | None = None) -> _Rigid | None:
    """Depth path: fit the translation scale, then the rigid maps on blocks; None if no fit. flow: the
    pair's DIS flow float32 [H, W, 2] (px), the photometric test's reference warp."""
    inv_full = inverse_depth(depth)
    fit = _fit_depth(b, m, par, K, ego, cfg, inv_full, size)
    if fit is None:
        return None
    kt, px, py, ok = fit
    step = size[2]
    rel = depth_error_ratio(b.x2, b.y2, px, py, q[0], q[1], ok)
    tol = float(np.clip(cfg.depth_tol_gain * rel, cfg.depth_tol_min, cfg.depth_tol_max))
    t_depth = np.linalg.solve(K, kt)
    ego.depth_scale, ego.t_depth = float(np.linalg.norm(t_depth)), t_depth
    ego.depth_rel_err, ego.depth_tol = rel, tol
    rigid_par = np.sqrt((px - q[0]) ** 2 + (py - q[1]) ** 2)
    photo = judged = skip = None
    if images is not None and cfg.photometric:
        prev_img, cur_img = images
        skip = _too_near(b, q, (px, py), cfg) if cfg.max_nearer > 0 else None
        photo, judged = photometric_residual(prev_img, cur_img, inv_full, H, kt, step, cfg, tol, flow, skip)
    return _Rigid(b.x2 - px, b.y2 - py, rigid_par, photo, judged, skip)


def _too_near(b: _Blocks, q: tuple[np.ndarray, np.ndarray], p: tuple[np.ndarray, np.ndarray],
              cfg: MotionConfig) -> np.ndarray:
    """Blocks (bool) whose observed translational parallax along the rigid one exceeds max_nearer x the
    rigid parallax: the flow puts them far nearer than the depth does (about depth / flow depth; 1 =
    static at the depth, < 1 a mover going the camera's way). Where the rigid parallax is a fraction of a
    pixel (far, by the depth) flow noise alone passes it: those blocks are left to the half-line test (an
    added 2 px margin let the net's too-far roadside back in: Udacity outside the cars 1.25% -> 1.98%)."""
    ex, ey = p[0] - q[0], p[1] - q[1]
    rigid = np.sqrt(ex * ex + ey * ey)
    along = ((b.x2 - q[0]) * ex + (b.y2 - q[1]) * ey) / np.maximum(rigid, 1e-6)
    return along > cfg.max_nearer * rigid


def _upsample(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bilinear resize of a float32 block map to [h, w] (a no-op at full size)."""
    return a if a.shape == (h, w) else cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)


def ego_residual(flow: np.ndarray, K: np.ndarray, ego: EgoMotion, cfg: MotionConfig,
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
                      K: np.ndarray, t: np.ndarray, floor: np.ndarray | None = None,
                      ceil: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vector (px) from the nearest static position to the observed parallax (dx, dy): (rx, ry).

    Static positions form the half-line from q (the point at infinity) along s = (K t)_xy - (K t)_z q:
    towards the epipole for forward motion (t_z > 0, where they also stop at the epipole), away from
    it for backward motion, along (fx tx, fy ty) for sideways motion. The offset's component across
    the line is the epipolar distance in the previous image; along the line, flow of the wrong sign
    (towards where no static point can go) is the cue for pure forward translation. `floor` (px, like
    dx; from `ground_bound.ground_bounds`) moves the line's start from q to where the road would be: a
    static point below the horizon is no farther than the road; `ceil` (px, inf = none) ends it where a
    point standing on the road can be no nearer than its foot.
    """
    kt, (ex, ey), norm = half_line(K, t, qx, qy)
    along = dx * ex + dy * ey                # + towards where static points go
    hi = norm / kt[2] if kt[2] > 1e-6 else np.float32(np.inf)
    hi = hi if ceil is None else np.minimum(hi, ceil)
    lo = np.float32(0.0) if floor is None else np.minimum(floor, hi)
    nearest = np.clip(along, lo, hi)         # nearest feasible static position on the half-line
    return dx - nearest * ex, dy - nearest * ey


def half_line_distance(dx: np.ndarray, dy: np.ndarray, qx: np.ndarray, qy: np.ndarray,
                       K: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Distance (px) from parallax (dx, dy) to the static half-line from q (see `_half_line_offset`)."""
    rx, ry = _half_line_offset(dx, dy, qx, qy, K, t)
    return np.sqrt(rx * rx + ry * ry)


def depth_agreement(flow: np.ndarray, K: np.ndarray, ego: EgoMotion, cfg: MotionConfig, gray: np.ndarray | None,
                    depth: np.ndarray) -> float | None:
    """How well a depth map float [H, W] (any scale; <= 0 or NaN unknown) explains a pair's flow on the
    static scene: the depth test's relative error of the parallax (`depth_error_ratio`, after the same
    block fit of the translation's scale as the depth-aware test), unitless; None when the ego-motion
    has no translation to fit (not "essential"), the fit fails or fewer than cfg.min_points blocks have
    RATIO_MIN_PARALLAX_PX of parallax. flow float32 [H, W, 2] (px), K 3x3 in
    its pixels, gray the current frame's grey image uint8 [H, W] (the blocks' texture) or None."""
    blocks = _agreement_blocks(flow, K, ego, cfg, gray)
    return None if blocks is None else _agreement(blocks, K, ego, cfg, depth)


class _PairBlocks(NamedTuple):
    """A pair's blocks for `_agreement`: the blocks, their rotated rays m, the points the rotation alone
    takes them to (qx, qy; px), their translational parallax par (px) and the size (H, W, step)."""

    b: _Blocks
    m: tuple[np.ndarray, ...]
    qx: np.ndarray
    qy: np.ndarray
    par: np.ndarray
    size: tuple[int, int, int]


def _agreement_blocks(flow: np.ndarray, K: np.ndarray, ego: EgoMotion, cfg: MotionConfig,
                      gray: np.ndarray | None) -> _PairBlocks | None:
    """The pair's blocks for `_agreement`; None without a translation to fit."""
    if ego.mode != "essential" or ego.R is None or ego.t is None:
        return None
    h, w = flow.shape[:2]
    step = max(1, cfg.residual_step)
    b = _blocks(flow, gray, step)
    _, m, qx, qy = _rotation_compensated(b, K, ego.R)
    return _PairBlocks(b, m, qx, qy, np.sqrt((b.x2 - qx) ** 2 + (b.y2 - qy) ** 2), (h, w, step))


def _agreement(blocks: _PairBlocks, K: np.ndarray, ego: EgoMotion, cfg: MotionConfig,
               depth: np.ndarray) -> float | None:
    """`depth_agreement` of depth on blocks already built (`_agreement_blocks`)."""
    b, m, qx, qy, par, size = blocks
    fit = _fit_depth(b, m, par, K, ego, cfg, inverse_depth(depth), size)
    if fit is None:
        return None
    _, px, py, ok = fit
    if int(np.count_nonzero(ok & (np.hypot(px - qx, py - qy) > RATIO_MIN_PARALLAX_PX))) < cfg.min_points:
        return None                     # too little parallax to judge the depth by (the ratio's 0.0)
    return depth_error_ratio(b.x2, b.y2, px, py, qx, qy, ok)


def depth_gate(flow: np.ndarray, K: np.ndarray, ego: EgoMotion, cfg: MotionConfig, gray: np.ndarray | None,
               depth: np.ndarray, gate: DepthGateConfig) -> tuple[bool, float | None]:
    """Whether depth float [H, W] explains the pair's flow well enough for the depth-aware test, and its
    `depth_agreement` error (unitless; None when not measurable): passed when that error is within the
    depth test's tolerance cap (depth_tol_gain x error <= depth_tol_max) and at most gate.skill times a
    constant depth's (the median's, on the same blocks). Arguments as `depth_agreement`."""
    blocks = _agreement_blocks(flow, K, ego, cfg, gray)
    err = None if blocks is None else _agreement(blocks, K, ego, cfg, depth)
    if err is None or cfg.depth_tol_gain * err > cfg.depth_tol_max:
        return False, err
    known = depth[np.isfinite(depth) & (depth > 0)]
    flat = _agreement(blocks, K, ego, cfg, np.full(depth.shape, np.median(known), np.float32))
    return flat is not None and err <= gate.skill * flat, err
