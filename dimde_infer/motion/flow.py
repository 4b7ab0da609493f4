"""Dense optical flow (OpenCV DIS) between two frames; one estimator object per clip."""
from __future__ import annotations

import cv2
import numpy as np

from dimde_infer.errors import InputError

from .config import MotionConfig, _DIS_PRESETS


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

    @classmethod
    def for_config(cls, cfg: MotionConfig) -> "FlowEstimator":
        """The estimator for cfg's DIS preset and finest scale (so `compute_flow` reuses it every frame)."""
        return cls(cfg.dis_preset, cfg.dis_finest_scale)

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


def pixel_grid(hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixel x and y coordinates float32 [H, W] of an image of hw = (H, W)."""
    gx, gy = np.meshgrid(np.arange(hw[1], dtype=np.float32), np.arange(hw[0], dtype=np.float32))
    return gx, gy


def compose_flows(flows: list[np.ndarray], grid: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Flow float32 [H, W, 2] (pixels) from the current frame to the frame len(flows) back, from the pair
    flows newest first (flows[0]: current -> previous, flows[1]: previous -> the one before, each on its
    own frame's grid): x -> x + f0(x) -> ... , each next flow sampled (bilinear, edges held) where the
    last one landed. Cheap against another DIS pass; its error is the sum of the pairs' (and occluded
    pixels take the occluder's flow). grid: `pixel_grid` of the flows' size, when the caller keeps one."""
    out = flows[0].astype(np.float32, copy=True)
    gx, gy = pixel_grid(out.shape[:2]) if grid is None else grid
    for f in flows[1:]:
        out += cv2.remap(f, gx + out[..., 0], gy + out[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out
