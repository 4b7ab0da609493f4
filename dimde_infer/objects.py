"""Per-frame moving-object reports: `ObjectInfo` (frames.jsonl's `objects`) and the join of the motion
objects with their DSA scales, boxes in source pixels."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .motion import MotionResult


@dataclass(frozen=True)
class ObjectInfo:
    """One moving object: label, area (net pixels), bbox (x0, y0, x1, y1) in source pixels, DSA scale
    beta, its support ring size (net pixels), the fallback reason, and the DSA cue ("contact" / "ring")."""

    label: int
    area_px: int
    bbox: tuple[int, int, int, int]
    beta: float | None
    support_px: int
    fallback: str | None
    cue: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {"label": self.label, "area_px": self.area_px, "bbox": list(self.bbox),
                "beta": self.beta, "support_px": self.support_px, "fallback": self.fallback, "cue": self.cue}



def object_infos(motion: MotionResult | None, scales: list[Any], net_hw: tuple[int, int],
                 src_hw: tuple[int, int], composited: bool,
                 labels_src: np.ndarray | None = None) -> tuple[ObjectInfo, ...]:
    """Join motion objects (boxes in net pixels, net_hw = (height, width)) with their DSA scales; bbox in
    source pixels: the extent of the object in
    labels_src int32 [H, W] (the written mask, which follows the frame's edges) when given, else mapped
    from the net size."""
    if motion is None:
        return ()
    by_label = {int(s.label): s for s in scales}
    sx, sy = src_hw[1] / net_hw[1], src_hw[0] / net_hw[0]
    out = []
    for obj in motion.objects:
        x0, y0, x1, y1 = obj.bbox
        bbox = (int(x0 * sx), int(y0 * sy), min(src_hw[1] - 1, int((x1 + 1) * sx) - 1),
                min(src_hw[0] - 1, int((y1 + 1) * sy) - 1))
        if labels_src is not None:
            # the written mask reaches 2 net px past the net's (the composite) and a third through the
            # nearest-label fill, plus the resizes' rounding: searched 4 net px out
            bbox = label_extent(labels_src, int(obj.label), bbox, (int(np.ceil(4 * sx)), int(np.ceil(4 * sy))))
        s = by_label.get(int(obj.label))
        if s is not None:
            beta = None if s.beta is None else float(s.beta)
            out.append(ObjectInfo(int(obj.label), int(obj.area), bbox, beta, int(s.support), s.fallback,
                                  None if s.beta is None else s.cue))
        else:
            reason = "dsa off" if composited else "dynamic net not run"
            out.append(ObjectInfo(int(obj.label), int(obj.area), bbox, None, 0, reason))
    return tuple(out)


def label_extent(labels: np.ndarray, label: int, near: tuple[int, int, int, int],
                 margin: tuple[int, int]) -> tuple[int, int, int, int]:
    """Inclusive bbox (x0, y0, x1, y1, pixels) of `label` in labels int32 [H, W], searched within margin
    (x, y pixels) of the bbox `near` (the written mask stays within 2 net pixels of the net's); `near`
    itself when the label has no pixel there."""
    h, w = labels.shape
    xa, ya = max(0, near[0] - margin[0]), max(0, near[1] - margin[1])
    xb, yb = min(w, near[2] + 1 + margin[0]), min(h, near[3] + 1 + margin[1])
    ys, xs = np.nonzero(labels[ya:yb, xa:xb] == label)
    if ys.size == 0:
        return near
    return xa + int(xs.min()), ya + int(ys.min()), xa + int(xs.max()), ya + int(ys.max())
