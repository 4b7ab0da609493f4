"""A frame's net-size result brought to the source size: the depth upsampled and composited along the mask
written, sigma, the objects' records, the `FrameResult`.

The engine's graph half (`DepthEngine.infer_nets`) ends in a `NetFrame`: everything at the net size and
nothing more to read from the engine's state across frames. `finish` is a pure function of it, so the
video pipeline runs it on a thread of its own (on two cores the nets of frame n overlap the source-size
mask and composite of frame n - 1: a 1280x720 frame's colour trim and composite are a third of the
graph thread's work otherwise). `DepthEngine.infer` is `finish(infer_nets(p))`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import cv2
import numpy as np

from .clock import StageClock
from .motion import MotionResult
from .objects import ObjectInfo, object_infos
from .source_mask import SourceMaskConfig, source_labels


@dataclass(frozen=True)
class FrameResult:
    """Result of one frame, all maps at the source size.

    depth float32 [H, W] metres (0 = invalid); sigma float32 [H, W] metres or None when T = 0;
    mask uint8 [H, W] 0/1; labels int32 [H, W] (0 = static, k = object k); K float64 3x3 (source pixels).
    """

    depth: np.ndarray
    sigma: np.ndarray | None
    mask: np.ndarray
    labels: np.ndarray
    objects: tuple[ObjectInfo, ...]
    timings_ms: Mapping[str, float]
    flags: tuple[str, ...]
    iterations: int
    scale: float
    K: np.ndarray
    ground: Mapping[str, Any] | None = None   # road-plane fit (GroundFit.to_dict + used, scale, camera_height)
    temporal: Mapping[str, Any] | None = None  # temporal fusion: share of pixels fused, frames, translation
    # the static depth's relative parallax error against the flow on the static scene (unitless, the depth
    # gate's measure, `motion.residual.depth_agreement`; None where not measured)
    depth_flow: float | None = None

    def mean_sigma(self) -> float | None:
        """Mean uncertainty over valid pixels (metres), None when T = 0 or nothing is valid."""
        if self.sigma is None:
            return None
        good = (self.depth > 0) & np.isfinite(self.sigma)
        return float(self.sigma[good].mean()) if good.any() else None


@dataclass
class NetFrame:
    """One frame's graph half done: the source frame BGR uint8 [H, W, 3] and K 3x3 (source pixels), the
    net-size maps (float32 [h, w] metres; background: the depth before the objects were composited,
    None without a composite; sigma_lr: IEBins' uncertainty, None when T = 0), the motion, the net-size
    labels int32 [h, w] the composite used (None: none), and the records the FrameResult carries."""

    frame: np.ndarray
    K_src: np.ndarray
    net_hw: tuple[int, int]
    depth_net: np.ndarray | None
    background: np.ndarray | None
    sigma_lr: np.ndarray | None
    motion: MotionResult | None
    labels_net: np.ndarray | None
    scales: list[Any]
    scale: float
    iterations: int
    clock: StageClock
    flags: list[str] = field(default_factory=list)
    ground: Mapping[str, Any] | None = None
    temporal: Mapping[str, Any] | None = None
    depth_flow: float | None = None


def finish(n: NetFrame, cfg: SourceMaskConfig) -> FrameResult:
    """The FrameResult of a NetFrame: maps upsampled to the source size (bilinear), the objects' depth
    composited again there inside the mask written (`source_labels`: along the frame's own edges, each
    object cut to its colours), so static pixels keep exactly their own depth and object edges follow the
    image, not the net's blocks. Timed as the 'upsample' stage of n.clock (resumed first: a wait before
    this call, e.g. in a queue between threads, is not counted)."""
    clock, flags = n.clock, list(n.flags)
    clock.resume()
    src_hw = n.frame.shape[:2]
    size_wh = (src_hw[1], src_hw[0])
    composited = n.labels_net > 0 if n.depth_net is not None and n.background is not None \
        and n.labels_net is not None else None
    labels, inside = (np.zeros(src_hw, np.int32), None) if n.motion is None else \
        source_labels(n.motion.labels, composited, n.frame, cfg)
    if n.depth_net is None:
        depth = np.zeros(src_hw, np.float32)
    else:
        depth = cv2.resize(n.depth_net, size_wh, interpolation=cv2.INTER_LINEAR)
        if inside is not None:
            depth = np.where(inside, depth, cv2.resize(n.background, size_wh, interpolation=cv2.INTER_LINEAR))
        bad = ~np.isfinite(depth) | (depth <= 0)
        if bad.any():
            flags.append("nonfinite:depth")
            depth[bad] = 0.0
    sigma = None if n.sigma_lr is None or n.depth_net is None else \
        cv2.resize(n.sigma_lr.astype(np.float32), size_wh, interpolation=cv2.INTER_LINEAR)
    mask = (labels > 0).astype(np.uint8)
    clock.lap("upsample")
    objects = object_infos(n.motion, n.scales, n.net_hw, src_hw, n.labels_net is not None, labels)
    timings = {k: v for k, v in clock.ms.items() if not k.startswith("_")}
    timings["total"] = clock.busy_ms()
    return FrameResult(depth=depth.astype(np.float32), sigma=sigma, mask=mask, labels=labels,
                       objects=objects, timings_ms=timings, flags=tuple(flags), iterations=n.iterations,
                       scale=n.scale, K=n.K_src, ground=n.ground, temporal=n.temporal, depth_flow=n.depth_flow)
