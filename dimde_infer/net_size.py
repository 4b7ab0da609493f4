"""Net input size for a camera unlike the training camera (`EngineConfig.fit`): squash it into the bundle's
size, keep its aspect at the bundle's pixel count, or show the net the training camera's focal length.

The net learned its depth cues from 320x96 images, KITTI's shape, at horizontal fields of view of 40-95
degrees around KITTI's focal length (185.7 net pixels). A camera of that shape gets that size. Another
shape gets the focal fit: the frame resized so its focal length in net pixels is the training camera's
(Metric3D's canonical camera does the same for metric depth), square pixels, the rows capped at 4/3 of
the training rows: on taller inputs the near road at the image bottom, which the training images never
showed, goes wrong.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import DimdeError

FITS = ("aspect", "focal", "squash")
MIN_NET_SIDE = 64
FOCAL_MAX_SHARE = 2.0    # "focal": at most this many times the bundle's pixels (a wide lens), scaled down beyond
# ... and at most this many times the training images' rows: the net's near road fails on taller inputs
# (generator tune streets, 16:9 at 90 degrees: Abs Rel 0.47 at 192 rows, 0.13 at 128; 4:3 at 60: 0.20 / 0.15)
FOCAL_MAX_ROWS = 4.0 / 3.0
# ... and a camera whose view has the bundle's shape within this ratio gets the bundle's size: the net trained
# at that size over horizontal fields of view of 40-95 degrees (bent tune streets, random cameras at the
# training shape: Abs Rel 0.092 at the bundle's size, 0.125 at the focal fit's)
SAME_SHAPE = 1.15


def _focal_scale(src_hw: tuple[int, int], base_hw: tuple[int, int], K: np.ndarray, focal: float,
                 max_rows: float | None) -> tuple[float, float, float, str | None]:
    """The focal fit before rounding: the source's size at the training focal (h, w net pixels), the scale
    k applied to it, and the rule that set k ("same shape": k unused, base_hw itself; "row cap", "pixel
    cap", "side floor"; None: k = 1)."""
    h, w = src_hw[0] * focal / float(K[1, 1]), src_hw[1] * focal / float(K[0, 0])
    if abs(math.log((w / h) / (base_hw[1] / base_hw[0]))) <= math.log(SAME_SHAPE):
        return h, w, 1.0, "same shape"                                  # the training camera's shape
    pixel = math.sqrt(FOCAL_MAX_SHARE * base_hw[0] * base_hw[1] / (h * w))   # a wide lens: the pixel cap
    row = math.inf if max_rows is None else max_rows / h                 # ... and the row cap
    k = min(1.0, pixel, row)
    if k < MIN_NET_SIDE / min(h, w):                                      # a long lens: the side floor
        return h, w, MIN_NET_SIDE / min(h, w), "side floor"
    if k < 1.0:
        return h, w, k, "row cap" if row <= pixel else "pixel cap"
    return h, w, k, None


def focal_limit(src_hw: tuple[int, int], base_hw: tuple[int, int], K: np.ndarray, focal: float,
                max_rows: float | None = None) -> str | None:
    """Which rule of the focal fit (`fit_net_size`) set the scale for a source of src_hw pixels with K 3x3:
    "same shape", "row cap", "pixel cap", "side floor", or None where the training focal length held."""
    return _focal_scale(src_hw, base_hw, K, focal, max_rows)[3]


def fit_net_size(src_hw: tuple[int, int], base_hw: tuple[int, int], fit: str, multiple: int = 32,
                 K: np.ndarray | None = None, focal: float | None = None,
                 max_rows: float | None = None) -> tuple[int, int]:
    """Net input size (h, w) pixels for a source of src_hw: base_hw ("squash"); the source's aspect at
    about base_hw's pixel count ("aspect"); or the source resized so that its focal lengths (K 3x3, source
    pixels) become `focal` net pixels, the training camera's, with square pixels ("focal"; at most
    FOCAL_MAX_SHARE x base_hw's pixels and max_rows rows unless the shorter side's floor, MIN_NET_SIDE,
    needs more; one scale for both sides; base_hw itself for a view of base_hw's shape within SAME_SHAPE).
    Both sides multiples of `multiple`, at least MIN_NET_SIDE; the caps hold before that rounding, which
    may pass them by part of a multiple (`focal_limit` says which rule set the scale)."""
    if fit == "squash":
        return base_hw
    if fit not in FITS:
        raise DimdeError(f"unknown fit {fit!r} (choose from {', '.join(FITS)})")

    def r(v: float) -> int:
        return max(MIN_NET_SIDE, int(round(v / multiple)) * multiple)

    budget = base_hw[0] * base_hw[1]
    if fit == "focal":
        if K is None or focal is None:
            raise DimdeError("the focal fit needs the source's intrinsics and the training focal length")
        h, w, k, rule = _focal_scale(src_hw, base_hw, K, focal, max_rows)
        return base_hw if rule == "same shape" else _square_sides(h * k, w * k, multiple)
    aspect = src_hw[1] / src_hw[0]
    h = r(math.sqrt(budget / aspect))
    return h, r(h * aspect)


def _square_sides(h: float, w: float, multiple: int) -> tuple[int, int]:
    """The multiples of `multiple` (at least MIN_NET_SIDE) nearest an exact size h x w (pixels) that keep
    its aspect best: each side rounded down or up, scored by the aspect's log error plus the mean scale's."""
    def around(v: float) -> set[int]:
        lo = max(MIN_NET_SIDE, int(v // multiple) * multiple)
        return {lo, max(MIN_NET_SIDE, lo + multiple if lo < v else lo)}

    def cost(hw: tuple[int, int]) -> float:
        a, b = math.log(hw[0] / h), math.log(hw[1] / w)
        return abs(b - a) + 0.5 * abs(a + b)

    return min(((H, W) for H in around(h) for W in around(w)), key=lambda hw: (cost(hw), hw))
