"""Image sizes and resizing: the one home the runtime, the trainer, the exporter and the CLIs call."""
from __future__ import annotations

import cv2
import numpy as np

from .errors import DimdeError


def parse_size(text: str) -> tuple[int, int]:
    """`WxH` (pixels, as users type it) -> (height, width); DimdeError on anything else."""
    parts = text.lower().replace(" ", "").split("x")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise DimdeError(f"bad --size {text!r}: expected WxH in pixels, e.g. 640x192")
    w, h = int(parts[0]), int(parts[1])
    if w <= 0 or h <= 0:
        raise DimdeError(f"bad --size {text!r}: width and height must be positive")
    return h, w


MOTION_FITS = ("aspect", "squash")
MOTION_MAX_SHARE = 3.0    # "aspect": at most this many times the squashed motion image's pixels (a portrait clip)


def motion_size(src_hw: tuple[int, int], net_hw: tuple[int, int], scale: int, fit: str,
                multiple: int) -> tuple[int, int]:
    """Size (h, w) pixels the motion masks are computed at for a source of src_hw and a net input of
    net_hw: scale x the net's size when the source is that large (else 1x), at the net's aspect
    ("squash") or at the source's ("aspect": square pixels, scale x the net's width, the height a multiple
    of `multiple`; shrunk to MOTION_MAX_SHARE x the squashed size's pixels where the source is taller)."""
    if fit not in MOTION_FITS:
        raise DimdeError(f"unknown motion fit {fit!r} (choose from {', '.join(MOTION_FITS)})")
    s = max(1, int(scale))
    s = s if src_hw[0] >= s * net_hw[0] and src_hw[1] >= s * net_hw[1] else 1
    if fit == "squash":
        return s * net_hw[0], s * net_hw[1]
    h, w = s * net_hw[1] * src_hw[0] / src_hw[1], float(s * net_hw[1])
    k = min(1.0, (MOTION_MAX_SHARE * s * s * net_hw[0] * net_hw[1] / (h * w)) ** 0.5)

    def r(v: float) -> int:
        return max(multiple, int(round(v * k / multiple)) * multiple)

    return r(h), r(w)


def resize(image: np.ndarray, hw: tuple[int, int], interp_down: int = cv2.INTER_AREA,
           area_unless_growing: bool = False) -> np.ndarray:
    """Image [H, W(, C)] resized to hw = (h, w) pixels: area filter when shrinking both sides (or, with
    area_unless_growing, when neither side grows), bilinear otherwise; the input itself when it already
    has that size."""
    if image.shape[:2] == tuple(hw):
        return image
    if area_unless_growing:
        shrink = hw[0] <= image.shape[0] and hw[1] <= image.shape[1]
    else:
        shrink = hw[0] < image.shape[0] and hw[1] < image.shape[1]
    return cv2.resize(image, (hw[1], hw[0]), interpolation=interp_down if shrink else cv2.INTER_LINEAR)


def deblock(depth: np.ndarray) -> np.ndarray:
    """Separable [1, 2, 1] / 4 filter of log depth float32 [H, W] (metres, > 0), borders replicated: zero
    response at the 2-pixel period, so a sub-pixel grid vanishes; 0 / non-finite pixels are kept as they are."""
    good = np.isfinite(depth) & (depth > 0)
    if not good.all():
        return depth
    k = np.array([0.25, 0.5, 0.25], np.float32)
    logd = cv2.sepFilter2D(np.log(depth), cv2.CV_32F, k, k, borderType=cv2.BORDER_REPLICATE)
    return np.exp(logd).astype(np.float32)


def guided_upsample(soft: np.ndarray, guide_bgr: np.ndarray, radius: int, eps: float = 1e-3) -> np.ndarray:
    """A soft mask float32 [h, w] in [0, 1] upsampled to the guide's size [H, W] and snapped to its edges:
    He et al.'s guided filter (ECCV 2010) of the bilinear upsampling with the guide's grey levels (BGR
    uint8 [H, W, 3]) over a (2 radius + 1)-pixel window, computed on the mask's box only; eps in
    (grey / 255)^2 sets how weak an edge may be and still bound the mask. Returns float32 [H, W]."""
    h, w = guide_bgr.shape[:2]
    p = cv2.resize(soft.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    out = np.zeros((h, w), np.float32)
    rows, cols = np.flatnonzero(p.any(axis=1)), np.flatnonzero(p.any(axis=0))
    if rows.size == 0:
        return out
    m = 3 * radius                                      # the filter's reach: two boxes of `radius`
    y0, y1, x0, x1 = max(0, rows[0] - m), min(h, rows[-1] + m + 1), max(0, cols[0] - m), min(w, cols[-1] + m + 1)
    out[y0:y1, x0:x1] = _guided(p[y0:y1, x0:x1], guide_bgr[y0:y1, x0:x1], radius, eps)
    return out


def _guided(p: np.ndarray, guide_bgr: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """The guided filter of float32 p [h, w] with the grey levels of BGR uint8 guide [h, w, 3] (see
    `guided_upsample`): float32 [h, w]."""
    g = cv2.cvtColor(guide_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
    k = (2 * radius + 1, 2 * radius + 1)

    def box(x: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(x, -1, k, borderType=cv2.BORDER_REFLECT)

    mean_g, mean_p = box(g), box(p)
    a = (box(g * p) - mean_g * mean_p) / (box(g * g) - mean_g * mean_g + np.float32(eps))
    b = mean_p - a * mean_g
    return box(a) * g + box(b)


def _source_grid(n_src: int, n_net: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    """Source pixels lo..hi-1 of a side of n_src pixels upsampled from n_net: their net coordinates as
    cv2.resize samples them, bilinear (float32, pixel centres) and nearest (int, floor)."""
    s = np.arange(lo, hi)
    return ((s + 0.5) * (n_net / n_src) - 0.5).astype(np.float32), np.minimum(s * n_net // n_src, n_net - 1)


def object_region(objects: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """The source-size region bool [H, W] of net-size object pixels (bool [h, w]) in frame BGR uint8
    [H, W, 3]: upsampled along the frame's own edges (guided filter, as `guided_upsample`), within two
    net pixels of the objects; an object the guided region would lose (thin, no edge to hold it) keeps
    its bilinear region; the same pixels when the sizes agree. Computed on the objects' box only."""
    h, w = frame.shape[:2]
    if objects.shape == (h, w):
        return objects.copy()
    hs, ws = objects.shape
    out = np.zeros((h, w), bool)
    rows, cols = np.flatnonzero(objects.any(axis=1)), np.flatnonzero(objects.any(axis=0))
    if rows.size == 0:
        return out
    radius = 2 * max(1, round(max(w / ws, h / hs)))
    # the box: the objects grown by the region's reach (3 net px) and the guided filter's (two boxes of
    # `radius`), so that every pixel the region can keep sees the whole filter window
    m = 2 * radius + 1
    y0, y1 = max(0, int(rows[0] - 3) * h // hs - m), min(h, -(-int(rows[-1] + 4) * h // hs) + m)
    x0, x1 = max(0, int(cols[0] - 3) * w // ws - m), min(w, -(-int(cols[-1] + 4) * w // ws) + m)
    (fy, ny), (fx, nx) = _source_grid(h, hs, y0, y1), _source_grid(w, ws, x0, x1)
    mx, my = np.broadcast_to(fx[None, :], (y1 - y0, x1 - x0)), np.broadcast_to(fy[:, None], (y1 - y0, x1 - x0))
    bilinear_p = cv2.remap(objects.astype(np.float32), np.ascontiguousarray(mx), np.ascontiguousarray(my),
                           cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    guided = _guided(bilinear_p, frame[y0:y1, x0:x1], radius, 1e-3) >= 0.5
    near = cv2.dilate(objects.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2)[ny][:, nx] > 0
    region = guided & near
    bilinear = bilinear_p >= 0.5
    n, comp = cv2.connectedComponents(objects.astype(np.uint8), connectivity=8)
    comp = comp[ny][:, nx]
    own = np.bincount(comp[bilinear], minlength=n)                   # each object's bilinear area ...
    kept = np.bincount(comp[bilinear & region], minlength=n)         # ... and what the guided region keeps
    lost = kept < 0.5 * own
    lost[0] = False
    out[y0:y1, x0:x1] = region | (bilinear & lost[comp])
    return out


def nearest_labels(labels: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Int32 labels [H, W] inside region (bool [H, W]): a pixel's own nonzero label, else the label of the
    nearest labelled pixel (Euclidean); 0 outside the region or when nothing is labelled."""
    out = np.zeros(labels.shape, np.int32)
    both = region | (labels > 0)
    rows, cols = np.flatnonzero(both.any(axis=1)), np.flatnonzero(both.any(axis=0))
    if rows.size == 0 or not (labels > 0).any():
        return out
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    sub = labels[y0:y1, x0:x1]
    seeds = sub > 0
    _, index = cv2.distanceTransformWithLabels((~seeds).astype(np.uint8), cv2.DIST_L2, 5,
                                               labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(index.max()) + 1, np.int32)
    lut[index[seeds]] = sub[seeds]                     # each seed pixel's index -> its label
    out[y0:y1, x0:x1] = np.where(region[y0:y1, x0:x1], lut[index], 0)
    return out
