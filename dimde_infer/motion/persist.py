"""Evidence over frames: an object is declared where motion was also seen in the previous frame.

Two-frame tests fire on noise that does not repeat (a flow glitch, a compression block, a depth error
the next frame does not share); a moving object keeps moving. `Persistence` keeps the previous frame's
candidate mask (all its detections, before this filter), carries it into the current frame along the
current flow (cur(x) ~ prev(x + flow(x))), grows it by `grow_px` for the flow's error, and keeps an
object only if at least `min_overlap` of its pixels fall inside. The first frame of a video has no
previous candidates: its objects are all kept. A declared object that the current frame misses is
carried along the flow for up to `coast_frames` frames (a track kept alive through a frame where the
two-frame test does not fire: too little motion against its rigid flow, too little texture).
Everything is at the size of the labels (the net size).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .config import MotionResult
from .segment import keep_objects, objects_from_labels


@dataclass(frozen=True)
class PersistConfig:
    """Persistence settings: lengths in pixels of the labels' grid, overlap as a share of an object's area."""

    enabled: bool = True
    min_overlap: float = 0.2   # share of an object's pixels that must have been candidates a frame ago
    grow_px: int = 3           # dilation of the carried mask (the flow's and the block grid's error)
    coast_frames: int = 1      # frames a declared object is carried along the flow while not seen; 0 = off


def carry_mask(mask: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Previous frame's mask or labels [H, W] (uint8 or int32) sampled into the current frame along
    flow float32 [H, W, 2] (px, cur(x) ~ prev(x + flow(x))), nearest neighbour, 0 outside."""
    h, w = mask.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    src = mask if mask.dtype == np.uint8 else mask.astype(np.float32)
    out = cv2.remap(src, gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(mask.dtype, copy=False)


class Persistence:
    """Per-video filter: objects seen in two frames in a row are declared, and coast through misses."""

    def __init__(self, cfg: PersistConfig) -> None:
        self.cfg = cfg
        self._image: np.ndarray | None = None    # the motion image of the frame seen last
        self._prev: np.ndarray | None = None     # uint8 [H, W] candidates of the previous frame
        self._tracks: np.ndarray | None = None   # int32 [H, W] declared objects of the previous frame
        self._misses: dict[int, int] = {}        # their label -> frames in a row carried unseen

    def reset(self) -> None:
        """Start of a new video."""
        self._image, self._prev, self._tracks, self._misses = None, None, None, {}

    def update(self, motion: MotionResult, prev_image: np.ndarray | None = None,
               image: np.ndarray | None = None) -> MotionResult:
        """This frame's motion (net size): the objects the previous frame also saw, plus the declared
        objects of the previous frame that this one missed, carried along the flow.

        prev_image / image: the frames the motion was computed from (any size); when prev_image is not
        the image of the last update (a jump in the video), nothing is carried over.
        """
        if image is not None:
            if self._image is None or prev_image is None or not np.array_equal(prev_image, self._image):
                self.reset()
            self._image = image
        candidates = motion.mask.astype(np.uint8)
        prev, self._prev = self._prev, candidates
        tracks, misses = self._tracks, self._misses
        if prev is None or prev.shape != candidates.shape:
            self._tracks, self._misses = motion.labels.astype(np.int32), {o.label: 0 for o in motion.objects}
            return motion
        # evidence: last frame's detections only. Counting its declared objects too would let an object
        # that coasted through a miss be confirmed when it is seen again, but would make every frame's
        # result depend on the whole clip; as it is, a frame depends on the last 2 + coast_frames frames
        # (DepthEngine.history_frames), which is what lets --resume be byte-identical
        seen = carry_mask(prev, motion.flow)
        if self.cfg.grow_px > 0:
            k = 2 * self.cfg.grow_px + 1
            seen = cv2.dilate(seen, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        keep = [o.label for o in motion.objects
                if seen[motion.labels == o.label].mean() >= self.cfg.min_overlap]
        labels, objects = keep_objects(motion.labels, motion.objects, keep)
        new_misses = {o.label: 0 for o in objects}
        if tracks is not None and tracks.shape == labels.shape and self.cfg.coast_frames > 0:
            labels, new_misses = self._coast(labels, carry_mask(tracks, motion.flow), misses, new_misses)
        self._tracks, self._misses = labels, new_misses
        if labels is motion.labels:
            return motion
        objects = objects_from_labels(labels)
        return replace(motion, labels=labels, mask=(labels > 0).astype(np.uint8), objects=objects)

    def _coast(self, labels: np.ndarray, carried: np.ndarray, misses: dict[int, int],
               new_misses: dict[int, int]) -> tuple[np.ndarray, dict[int, int]]:
        """Add the carried tracks (int32 [H, W]) that no current object overlaps and that have coasted
        fewer than coast_frames frames; (labels, misses per label)."""
        out = labels
        for lab in [int(v) for v in np.unique(carried) if v > 0]:
            region = carried == lab
            if misses.get(lab, 0) >= self.cfg.coast_frames or (labels[region] > 0).mean() >= self.cfg.min_overlap:
                continue
            if out is labels:
                out = labels.copy()
            k = int(out.max()) + 1
            out[region & (out == 0)] = k
            new_misses[k] = misses.get(lab, 0) + 1
        return out, new_misses
