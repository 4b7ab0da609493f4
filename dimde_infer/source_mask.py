"""The object mask written at the source size, and the region the objects' depth is composited in there.

The net-size labels come to the source along the frame's own edges (`imaging.object_region`: guided
upsampling, each pixel of the region taking its nearest object's id), and are then cut to each object's
own colours (`motion.colour_trim`: the static halo a flow mask leaves around a mover). The pixels the cut
removes are static: the depth there is the static depth, and the mask written is 0. Above `work_width`
pixels of width these steps run on the frame resized to that width and the labels come back to the source
size by nearest neighbour (a 1280x720 clip's three steps: 42 ms -> about a third; edges within two source
pixels).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .imaging import nearest_labels, object_region
from .motion.colour_trim import ColourTrimConfig, trim_labels
from .motion.segment import labels_at


@dataclass(frozen=True)
class SourceMaskConfig:
    """How the source-size mask is shaped: the working width (pixels) and the colour trim."""

    work_width: int = 640
    trim: ColourTrimConfig = field(default_factory=ColourTrimConfig)


def source_labels(labels: np.ndarray, composited: np.ndarray | None, frame: np.ndarray,
                  cfg: SourceMaskConfig) -> tuple[np.ndarray, np.ndarray | None]:
    """The mask written at the source size and the composite region.

    labels: the motion's object ids int32 [h, w] (net size); composited: bool [h, w] of the net-size
    pixels the objects' depth was composited on (None: no composite, the labels are only resized);
    frame: the source BGR uint8 [H, W, 3]. Returns labels int32 [H, W] and the region bool [H, W] where
    the objects' depth goes (None without a composite)."""
    h, w = frame.shape[:2]
    scale = min(1.0, cfg.work_width / w)
    work_hw = (max(1, round(h * scale)), max(1, round(w * scale)))
    work = frame if work_hw == (h, w) else cv2.resize(frame, work_hw[::-1], interpolation=cv2.INTER_AREA)
    out = labels_at(labels, work_hw)
    inside = None
    if composited is not None:
        inside = object_region(composited, work)                  # along the frame's own edges
        out = nearest_labels(out, inside)       # the mask written is the one the depth is composited with
    trimmed = trim_labels(out, work, cfg.trim)
    if inside is not None:
        inside = inside & ~((out > 0) & (trimmed == 0))           # what the trim cut is static
    if work_hw != (h, w):
        trimmed = labels_at(trimmed, (h, w))
        inside = None if inside is None else cv2.resize(inside.astype(np.uint8), (w, h),
                                                        interpolation=cv2.INTER_NEAREST) > 0
    return trimmed, inside
