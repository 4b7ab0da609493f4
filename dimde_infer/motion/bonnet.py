"""The ego vehicle's bonnet: pixels at the bottom of the image that stay still while the scene flows.

A dash-cam often sees its own car's bonnet (or dashboard). It is static in the image while the road
around it flows past, which is exactly what a car moving with the camera looks like: both motion tests
flag it, and the dynamic net's depth would be pasted in there as an object. Over a sliding window of
frames in which the camera moves (median flow >= `min_scene_flow` px), a pixel in the bottom share of
the image whose grey level changes by less than `still_grey` between the frames of a pair in at least
`min_share` of those frames, inside a region that spans at least `min_bottom_cover` of the image's
bottom row (a bonnet crosses the view; a lorry alongside at the camera's speed, also still in the image,
meets the bottom edge at a corner), is the ego vehicle; moving objects are cut out of it. The image, not the flow, decides: DIS smooths the road's strong flow
into the bonnet (0.4-4 px median on a still bonnet of the generator). Untextured road can look still
too; the cut only removes mask there, never adds it. The result depends on the last `window` frames
only, so a resumed run that replays them gives the same output.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from .config import MotionResult
from .segment import keep_objects, objects_from_labels, resize_labels


@dataclass(frozen=True)
class BonnetConfig:
    """Ego-vehicle detection: flow in pixels of the image it is given (the net size at run time), grey
    levels of 0-255, shares of its height / area."""

    enabled: bool = True
    window: int = 6              # frames of evidence kept (sliding)
    min_evidence: int = 4        # frames with a moving camera in the window before anything is declared
    min_scene_flow: float = 1.0  # median flow (px) below which a frame is no evidence (camera still)
    still_grey: float = 6.0      # grey-level change under which a pixel counts as unchanged (compression noise)
    bottom: float = 0.4          # only the bottom share of the image can hold the ego vehicle
    min_share: float = 0.8       # share of the evidence frames a pixel must be still in (5 of 6: one
                                 # glitch frame, a bump or an exposure step, does not un-cut it)
    min_area: float = 0.01       # a still region smaller than this share of the image is not a bonnet
    min_bottom_cover: float = 0.5  # ... nor one covering less than this share of the bottom row


class EgoVehicle:
    """Per-video detector of the ego vehicle's still pixels (`BonnetConfig`); `update` once per frame."""

    def __init__(self, cfg: BonnetConfig) -> None:
        self.cfg = cfg
        self._still: deque[np.ndarray | None] = deque(maxlen=max(1, cfg.window))

    def reset(self) -> None:
        """Forget the evidence (a new video or a jump in it)."""
        self._still.clear()

    def update(self, flow: np.ndarray, prev_bgr: np.ndarray, cur_bgr: np.ndarray) -> np.ndarray | None:
        """Add a frame pair's evidence (flow float32 [H, W, 2] px, BGR uint8 [H, W, 3] frames at its size);
        the ego vehicle bool [H, W] once the window holds enough evidence and it covers min_area, else None."""
        cfg = self.cfg
        h, w = flow.shape[:2]
        top = int(round((1.0 - cfg.bottom) * h))
        mag = np.hypot(flow[..., 0], flow[..., 1])
        if float(np.median(mag)) < cfg.min_scene_flow:
            self._still.append(None)
        else:
            grey = [cv2.cvtColor(f[top:], cv2.COLOR_BGR2GRAY).astype(np.int16) for f in (prev_bgr, cur_bgr)]
            self._still.append(np.abs(grey[1] - grey[0]) < cfg.still_grey)
        evidence = [s for s in self._still if s is not None and s.shape == (h - top, w)]
        if len(evidence) < cfg.min_evidence:
            return None
        still = np.mean(np.stack(evidence), axis=0) >= cfg.min_share
        _, comp = cv2.connectedComponents(still.astype(np.uint8), connectivity=8)
        labels, cover = np.unique(comp[-1][comp[-1] > 0], return_counts=True)
        region = np.isin(comp, labels[cover >= cfg.min_bottom_cover * w])
        if region.sum() < cfg.min_area * h * w:
            return None
        out = np.zeros((h, w), dtype=bool)
        out[top:] = region
        return out


def cut_out(motion: MotionResult, vehicle: np.ndarray) -> MotionResult:
    """`motion` with the ego vehicle's pixels (bool [h, w] at any size, resized nearest) made static."""
    lh, lw = motion.labels.shape
    inside = resize_labels(vehicle.astype(np.int32), lh, lw) > 0
    if not (inside & (motion.labels > 0)).any():
        return motion
    labels = np.where(inside, 0, motion.labels).astype(np.int32)
    keep = [o.label for o in motion.objects if (labels == o.label).any()]
    if len(keep) == len(motion.objects):
        objects = objects_from_labels(labels, keep)             # same labels, areas and boxes recounted
    else:
        labels, objects = keep_objects(labels, motion.objects, keep)   # relabelled 1..k
    return MotionResult(flow=motion.flow, residual=motion.residual, mask=(labels > 0).astype(np.uint8),
                        labels=labels, objects=objects, ego=motion.ego, timings=motion.timings)


def not_static(motion: MotionResult | None, vehicle: np.ndarray | None) -> np.ndarray | None:
    """uint8 [H, W] (the labels' size): 1 on moving objects and on the ego vehicle (bool [H, W] or None),
    which are neither road for the plane fit nor scene for the temporal fusion; None when neither is known."""
    mask = None if motion is None else motion.mask
    if vehicle is None:
        return mask
    return vehicle.astype(np.uint8) if mask is None else (mask | vehicle).astype(np.uint8)
