"""The road's vanishing point in one frame: the direction the road runs, from its lines alone.

Lane markings, kerbs and the edges of a straight road are parallel in the world, so in the image they
meet at one point, the vanishing point of the road's direction. Back-projected through K it gives that
direction in camera coordinates, which lies in the road plane. `ground.fit_ground` holds the plane's
normal perpendicular to it: the net's depth then decides only the plane's sideways lean and its height,
not its pitch (a net's road leans forward or back by several degrees where its depth drifts with
distance, and extrapolated to the camera that lean sets a wrong camera height). Unlike the ego-motion's
direction of travel it needs one frame; on the KITTI raw drive and the Udacity clip the two agree to
0.73 and 0.91 degrees of pitch (median), the vanishing point's varying 0.2-0.5 degrees from frame to
frame and the ego-motion's with outliers of tens of degrees.

Method: line segments (OpenCV's LSD) below the principal point, long and slanted (a road's lines
converge from the lower corners; horizontal and vertical ones are mostly buildings and cars), then
RANSAC over segment pairs: the intersection that most segment length points at, within a tolerance
angle, with lines reaching it from both sides (one kerb and a fence meet anywhere). Accepted only when enough of the length agrees and the direction is within `max_off_axis` of
the optical axis and `max_pitch` above or below it (a road ahead, not a wall's or a lorry's edges).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import DimdeError


@dataclass(frozen=True)
class HorizonConfig:
    """Vanishing-point search: analysis width (px), segment filters (share of the width, degrees from the
    image's horizontal), RANSAC (hypotheses, tolerance in degrees), acceptance (length share, degrees)."""

    enabled: bool = True
    width: int = 640                  # the frame is analysed at this width
    min_length: float = 0.03          # shortest segment kept, as a share of the width
    min_slant: float = 12.0           # segments flatter than this are left out ...
    max_slant: float = 80.0           # ... and steeper ones
    iterations: int = 300
    tolerance: float = 1.5            # a segment supports a point its line passes within this angle of
    min_segments: int = 6
    min_support: float = 0.3          # share of the kept segments' length that must support the point ...
    min_side: float = 0.15            # ... with at least this share of it from either side of the point
    max_off_axis: float = 25.0        # degrees between the road's direction and the optical axis ...
    max_pitch: float = 10.0           # ... and above or below it (a camera's mount and the road's grade)
    seed: int = 0

    def __post_init__(self) -> None:
        """One-line errors for values that cannot work."""
        if self.width < 64 or self.iterations < 1 or self.min_segments < 2 or not 0.0 < self.min_support <= 1.0 \
                or not 0.0 <= self.min_side < 0.5 or self.tolerance <= 0 or not 0 <= self.min_slant < self.max_slant:
            raise DimdeError("horizon config: width >= 64, iterations >= 1, min_segments >= 2, min_support in "
                             "(0, 1], min_side in [0, 0.5), tolerance > 0, 0 <= min_slant < max_slant")


@dataclass(frozen=True)
class RoadDirection:
    """The road's vanishing point (pixels of the source frame) and its unit direction [3] in camera
    coordinates (X right, Y down, Z forward), with the share of the segments' length that supports it."""

    point: tuple[float, float]
    direction: np.ndarray
    support: float
    segments: int

    def pitch_deg(self) -> float:
        """Degrees the road's direction points below the optical axis (+: the camera is pitched up from the
        road, e.g. a road descending ahead or a camera tilted up)."""
        return math.degrees(math.atan2(float(self.direction[1]), float(self.direction[2])))


def _segments(gray: np.ndarray, K: np.ndarray, cfg: HorizonConfig) -> np.ndarray:
    """Slanted line segments [N, 4] (x1, y1, x2, y2 in source pixels) whose middle lies below the principal
    point, from grey uint8 [H, W]."""
    h, w = gray.shape
    s = cfg.width / w
    g = gray if w == cfg.width else cv2.resize(gray, (cfg.width, max(8, int(round(h * s)))),
                                               interpolation=cv2.INTER_AREA)
    found = cv2.createLineSegmentDetector().detect(np.ascontiguousarray(g))[0]
    if found is None:
        return np.zeros((0, 4))
    seg = found.reshape(-1, 4).astype(np.float64) / s
    d = seg[:, 2:] - seg[:, :2]
    length = np.hypot(d[:, 0], d[:, 1])
    slant = np.degrees(np.arctan2(np.abs(d[:, 1]), np.abs(d[:, 0])))
    mid_y = 0.5 * (seg[:, 1] + seg[:, 3])
    keep = (length > cfg.min_length * w) & (slant > cfg.min_slant) & (slant < cfg.max_slant) & (mid_y > K[1, 2])
    return seg[keep]


def road_direction(gray: np.ndarray, K: np.ndarray, cfg: HorizonConfig) -> RoadDirection | None:
    """The road's vanishing point in grey uint8 [H, W] with K 3x3 (pixels of that frame); None when the
    frame's lines agree on none (too few, too little support, or a direction far off the optical axis)."""
    if not cfg.enabled:
        return None
    seg = _segments(gray, K, cfg)
    if len(seg) < cfg.min_segments:
        return None
    p1, p2 = seg[:, :2], seg[:, 2:]
    d = p2 - p1
    length = np.hypot(d[:, 0], d[:, 1])
    unit, mid = d / length[:, None], 0.5 * (p1 + p2)
    lines = np.cross(np.c_[p1, np.ones(len(p1))], np.c_[p2, np.ones(len(p2))])       # homogeneous lines
    rng = np.random.default_rng(cfg.seed)
    pairs = rng.integers(0, len(seg), size=(cfg.iterations, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    vp = np.cross(lines[pairs[:, 0]], lines[pairs[:, 1]])                               # [I, 3]
    ok = np.abs(vp[:, 2]) > 1e-9
    if not ok.any():
        return None
    vp = vp[ok, :2] / vp[ok, 2:]
    to = vp[:, None, :] - mid[None]                                                     # [I, N, 2]
    cos = np.abs((to * unit[None]).sum(-1)) / (np.linalg.norm(to, axis=-1) + 1e-9)
    agree = (cos > math.cos(math.radians(cfg.tolerance))) * length[None]              # [I, N] supporting length
    left = (agree * (mid[None, :, 0] < vp[:, None, 0])).sum(1)
    support = agree.sum(1)
    # a road's lines reach its vanishing point from both sides (kerbs, markings, edges left and right)
    support = np.where(np.minimum(left, support - left) >= cfg.min_side * support, support, 0.0)
    best = int(np.argmax(support))
    share = float(support[best] / length.sum())
    if share < cfg.min_support:
        return None
    u, v = float(vp[best, 0]), float(vp[best, 1])
    ray = np.linalg.inv(K) @ np.array([u, v, 1.0])
    ray /= np.linalg.norm(ray)
    if not plausible_road(ray, cfg):
        return None
    return RoadDirection(point=(u, v), direction=ray, support=share, segments=int(len(seg)))


def plausible_road(direction: np.ndarray, cfg: HorizonConfig) -> bool:
    """Whether a unit direction [3] (camera coordinates, either sign) can be a road ahead or behind: within
    cfg.max_off_axis of the optical axis and cfg.max_pitch above or below it."""
    d = np.asarray(direction, np.float64) * (1.0 if direction[2] >= 0 else -1.0)
    off_axis = math.degrees(math.acos(min(1.0, float(d[2]) / max(float(np.linalg.norm(d)), 1e-12))))
    pitch = math.degrees(math.atan2(float(d[1]), float(d[2])))
    return off_axis <= cfg.max_off_axis and abs(pitch) <= cfg.max_pitch
