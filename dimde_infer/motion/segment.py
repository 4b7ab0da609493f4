"""Masks to objects: thresholds, morphology, connected components, depth refinement, resizing, channels."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from dimde_infer.errors import InputError

from .config import EgoMotion, MotionConfig, MotionObject, MotionResult
from .rigid import inverse_depth


def _kernel(size: int) -> np.ndarray:
    """Elliptic structuring element of size x size pixels."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def motion_threshold(parallax: np.ndarray | None, ego: EgoMotion, cfg: MotionConfig, width: int,
                     texture: np.ndarray | None = None) -> np.ndarray | float:
    """Per-pixel threshold (px) on the flow residual: t_motion + t_rel |d| where the pose is used (with depth:
    t_motion_depth + max(t_rel_depth, measured depth error) |d|); infinite where untextured or where the
    static parallax |d| exceeds max_parallax_frac * width (image pixels)."""
    thr: np.ndarray | float = cfg.t_motion
    if parallax is not None and ego.mode != "magnitude":
        with_depth = ego.depth_scale is not None
        if with_depth:
            rel = max(cfg.t_rel_depth, cfg.depth_tol_gain * ego.depth_rel_err)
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


def keep_objects(labels: np.ndarray, objects: list[MotionObject],
                 keep: list[int]) -> tuple[np.ndarray, list[MotionObject]]:
    """Labels int32 [H, W] and objects with only the labels in `keep`, relabelled 1..k in their order."""
    if len(keep) == len(objects):
        return labels, objects
    lut = np.zeros(int(labels.max()) + 1, dtype=np.int32)
    for k, lab in enumerate(keep):
        lut[lab] = k + 1
    new = lut[labels]
    return new, objects_from_labels(new, list(range(1, len(keep) + 1)))


def joined_motion(base: MotionResult, extra: MotionResult) -> MotionResult:
    """`base` with `extra`'s moving pixels added (same grid): objects are the union's 8-connected
    components, relabelled 1..k; base's flow, residual, pose and timings are kept."""
    if extra.mask.shape != base.mask.shape:
        raise InputError(f"joined masks differ in shape: {base.mask.shape} and {extra.mask.shape}")
    if not extra.objects:
        return base
    mask = ((base.mask > 0) | (extra.mask > 0)).astype(np.uint8)
    _, labels = cv2.connectedComponents(mask, connectivity=8)
    labels = labels.astype(np.int32)
    return replace(base, mask=mask, labels=labels, objects=objects_from_labels(labels))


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


def resize_labels(labels: np.ndarray, height: int, width: int) -> np.ndarray:
    """Object labels int32 [H, W] resampled to [height, width] by nearest neighbour (e.g. to 1/8 of the net size)."""
    return cv2.resize(np.ascontiguousarray(labels, dtype=np.int32), (width, height),
                      interpolation=cv2.INTER_NEAREST_EXACT)


def labels_at(labels: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Int32 labels [H, W] at hw = (height, width) by nearest neighbour (themselves at that size)."""
    return labels if labels.shape == hw else resize_labels(labels, hw[0], hw[1])


def resize_flow(flow: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Flow float32 [H, W, 2] (pixels) resampled to (h, w) and rescaled to pixels of the new grid."""
    H, W = flow.shape[:2]
    if (H, W) == hw:
        return flow
    scale = np.array([hw[1] / W, hw[0] / H], np.float32)
    return (cv2.resize(flow, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) * scale).astype(np.float32)


def resize_motion(res: MotionResult, hw: tuple[int, int]) -> MotionResult:
    """A MotionResult computed on another grid, at (h, w): flow and residual resampled and rescaled to
    pixels of the new grid, labels by nearest neighbour, objects' areas and boxes recounted."""
    H, W = res.mask.shape
    if (H, W) == hw:
        return res
    sx = hw[1] / W
    flow = resize_flow(res.flow, hw)
    residual = cv2.resize(res.residual, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) * np.float32(sx)
    labels = resize_labels(res.labels, hw[0], hw[1])
    objects = objects_from_labels(labels, [o.label for o in res.objects])
    return MotionResult(flow=flow.astype(np.float32), residual=residual.astype(np.float32),
                        mask=(labels > 0).astype(np.uint8), labels=labels, objects=objects,
                        ego=res.ego, timings=res.timings)
