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


def resize(image: np.ndarray, hw: tuple[int, int], interp_down: int = cv2.INTER_AREA) -> np.ndarray:
    """Image [H, W(, C)] resized to hw = (h, w) pixels: area filter when shrinking both sides, bilinear
    otherwise; the input itself when it already has that size."""
    if image.shape[:2] == tuple(hw):
        return image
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
