"""Moving-object masks against hand-labelled boxes on real clips (no per-pixel ground truth there).

For each labelled frame: a box is *found* when at least `found_share` of its pixels are masked; the mask
area outside every labelled box (false objects: shadows, the bonnet, trees) as a share of the frame.
Labels: JSON {"frames": {"<source frame index>": [{"box": [x0, y0, x1, y1], "main": bool}, ...]}} in
source pixels; masks: a dimde-infer run's `mask/NNNNNN.png` (nonzero = moving).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dimde_infer.errors import InputError

FOUND_SHARE = 0.30


def score_mask(mask: np.ndarray, boxes: list[dict[str, Any]], found_share: float = FOUND_SHARE) -> dict[str, Any]:
    """One frame: per box the masked share and found flag; the masked share of the frame outside all boxes."""
    moving = mask > 0
    outside = moving.copy()
    per = []
    for b in boxes:
        x0, y0, x1, y1 = (int(v) for v in b["box"])
        sub = moving[y0:y1, x0:x1]
        share = float(sub.mean()) if sub.size else 0.0
        per.append({"box": [x0, y0, x1, y1], "main": bool(b.get("main", False)), "masked_share": share,
                    "found": share >= found_share})
        outside[y0:y1, x0:x1] = False
    return {"boxes": per, "outside_share": float(outside.mean())}


def score_run(run_dir: str | Path, labels_path: str | Path) -> dict[str, Any]:
    """Every labelled frame of a run folder with --save mask: found rates (all boxes, main boxes) and the
    mean mask share outside the boxes."""
    try:
        labels = json.loads(Path(labels_path).read_text())["frames"]
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{labels_path}: cannot read box labels ({exc})") from None
    frames = {}
    for idx, boxes in sorted(labels.items(), key=lambda kv: int(kv[0])):
        path = Path(run_dir) / "mask" / f"{int(idx):06d}.png"
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise InputError(f"{path}: no mask (run dimde-infer with --save mask)")
        frames[idx] = score_mask(mask, boxes)
    allb = [b for f in frames.values() for b in f["boxes"]]
    main = [b for b in allb if b["main"]]
    rate = (lambda bs: sum(b["found"] for b in bs) / len(bs) if bs else float("nan"))
    return {"run": str(run_dir), "labels": str(labels_path), "frames": len(frames), "boxes": len(allb),
            "found_rate": rate(allb), "main_found_rate": rate(main),
            "outside_share": float(np.mean([f["outside_share"] for f in frames.values()])) if frames else float("nan"),
            "found_share": FOUND_SHARE, "per_frame": frames}
