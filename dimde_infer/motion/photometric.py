"""The rigid-warp photometric test: does the previous frame, warped by depth and pose, match?"""
from __future__ import annotations

import cv2
import numpy as np

from dimde_infer.errors import InputError

from .config import MotionConfig
from .rigid import _rigid_points, _rotated_rays, occluded_in_previous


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


def box_grid(x0: int, y0: int, x1: int, y1: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (x, y) of the box [y0, y1) x [x0, x1) (exclusive ends): float32 [y1 - y0, x1 - x0] each."""
    xs = np.arange(x0, x1, dtype=np.float32)
    ys = np.arange(y0, y1, dtype=np.float32)
    return np.broadcast_to(xs[None, :], (len(ys), len(xs))), np.broadcast_to(ys[:, None], (len(ys), len(xs)))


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
                         kt: np.ndarray, step: int, cfg: MotionConfig, depth_tol: float = 0.0,
                         flow: np.ndarray | None = None,
                         skip: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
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

    With `flow` (the pair's DIS flow float32 [H, W, 2], px, cur(x) ~ prev(x + flow)) and
    cfg.photo_flow_gain > 0, each block's error is what the rigid warp adds over photo_flow_gain x the
    error of the previous frame warped by that flow, measured alike in each pass (at most photo_flow_cap
    grey levels off): what a free flow cannot explain either (image noise, compression, a blank sky's
    banding, light changes) is no evidence of motion. `skip` (bool blocks) are not judged: error 0, and
    left out of the screening threshold's noise level.
    """
    h, w = cur_img.shape[:2]
    if flow is not None:
        flow = _checked_flow(flow, (h, w))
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
    cur_s = cv2.subtract(cur, offset) if shift else cur
    err = cv2.multiply(_half_sample_error(cur_s, warps), good)
    use_flow = flow is not None and cfg.photo_flow_gain > 0
    if use_flow:
        fx, fy = x + flow[::r, ::r, 0], y + flow[::r, ::r, 1]
        err = _less_flow_error(err, _half_sample_error(cur_s, [_warp(prev_img, fx, fy)]), good, cfg)
    out = (-(-w // step), -(-h // step))
    photo = cv2.resize(err.astype(np.float32), out, interpolation=cv2.INTER_AREA)
    judged = cv2.resize(good.astype(np.float32), out, interpolation=cv2.INTER_AREA)
    if skip is not None:
        photo[skip] = 0.0
    if r == 1 or cfg.photo_screen <= 0:
        return photo, judged
    screen = (photo > cfg.photo_screen * photo_threshold(photo, judged, cfg, skip)).astype(np.uint8)
    for bx, by, bw, bh in _screened_boxes(screen, cfg.photo_screen_blocks):
        x0, y0, x1, y1 = bx * step, by * step, min(w, (bx + bw) * step), min(h, (by + bh) * step)
        xc, yc = box_grid(x0, y0, x1, y1)
        fw, _, _ = _rigid_warps(prev_img, H, kt, inv_full[y0:y1, x0:x1], xc, yc, depth_tol)
        cc = cur_img[y0:y1, x0:x1]
        cc = cv2.subtract(cc, offset) if shift else cc
        g = cv2.resize(good[y0 // r:y1 // r, x0 // r:x1 // r], (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        full = cv2.multiply(_window_error(cc, fw), g)
        if use_flow:
            ff = flow[y0:y1, x0:x1]
            full = _less_flow_error(full, _window_error(cc, [_warp(prev_img, xc + ff[..., 0], yc + ff[..., 1])]), g, cfg)
        nb = (-(-(y1 - y0) // step), -(-(x1 - x0) // step))
        photo[by:by + nb[0], bx:bx + nb[1]] = cv2.resize(full.astype(np.float32), (nb[1], nb[0]),
                                                         interpolation=cv2.INTER_AREA)
    if skip is not None:
        photo[skip] = 0.0
    return photo, judged


def _checked_flow(flow: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Flow as float32 [H, W, 2] on the frame's grid hw, or a one-line InputError."""
    flow = np.asarray(flow)
    if flow.shape != hw + (2,):
        raise InputError(f"flow shape {flow.shape} differs from the frame's {hw + (2,)}")
    return flow.astype(np.float32, copy=False)


def _warp(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """img sampled (bilinear, border replicated) at float32 positions x, y (pixels): like x's shape."""
    return cv2.remap(img, np.ascontiguousarray(x, np.float32), np.ascontiguousarray(y, np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _less_flow_error(err: np.ndarray, flow_err: np.ndarray, good: np.ndarray, cfg: MotionConfig) -> np.ndarray:
    """Rigid-warp error uint8 [h, w] less min(photo_flow_gain x the flow warp's error, photo_flow_cap)
    (grey levels) where judged (`good` uint8 0/1): float32 [h, w], >= 0."""
    ref = np.minimum(np.float32(cfg.photo_flow_gain) * flow_err.astype(np.float32), np.float32(cfg.photo_flow_cap))
    return np.maximum(err.astype(np.float32) - ref * good, 0.0)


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


def photo_threshold(photo: np.ndarray, judged: np.ndarray, cfg: MotionConfig,
                    skip: np.ndarray | None = None) -> float:
    """Threshold (grey levels) on the block photometric error: t_photo, raised to photo_noise_gain x the
    median over judged blocks (but the `skip` ones) when the images are noisy (the static majority sets
    the noise level; with a flow reference, the error left above it)."""
    sel = judged > 0.75
    if skip is not None:
        sel &= ~skip
    noise = float(np.median(photo[sel])) if np.any(sel) else 0.0
    return max(cfg.t_photo, cfg.photo_noise_gain * noise)
