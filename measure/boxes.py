"""Moving-object masks against hand-labelled boxes on real clips (no per-pixel ground truth there).

For each labelled frame: a box is *found* when at least `found_share` of its pixels are masked; the mask
area outside every labelled box (false objects: shadows, the bonnet, trees) as a share of the frame.
Labels: JSON {"frames": {"<source frame index>": [{"box": [x0, y0, x1, y1], "main": bool}, ...]}} in
source pixels; masks: a dimde-infer run's `mask/NNNNNN.png` (nonzero = moving).
"""
from __future__ import annotations

import json
import math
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


def read_labels(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """Box labels {frame key (the file's own decimal source frame index): [{"box": [x0, y0, x1, y1], "main":
    bool}, ...]} from a JSON file (module docstring), in frame order; a one-line InputError otherwise."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"{path}: cannot read box labels ({type(exc).__name__}: {exc})") from None
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, dict) or not frames:
        raise InputError(f'{path}: box labels need {{"frames": {{"<frame index>": [{{"box": [x0, y0, x1, y1]}}, '
                         f'...]}}}} with at least one frame')
    out: dict[str, list[dict[str, Any]]] = {}
    for key, boxes in frames.items():
        if not (isinstance(key, str) and key.isascii() and key.isdecimal()) or not isinstance(boxes, list):
            raise InputError(f"{path}: frame {key!r}: expected a frame index and a list of boxes")
        for b in boxes:
            box = b.get("box") if isinstance(b, dict) else None
            ok = isinstance(box, list) and len(box) == 4 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0 for v in box)
            if not ok or not (box[0] < box[2] and box[1] < box[3]):
                raise InputError(f"{path}: frame {key}: a box must be {{\"box\": [x0, y0, x1, y1]}} with "
                                 f"0 <= x0 < x1, 0 <= y0 < y1 (pixels), got {b!r}"[:200])
        out[key] = boxes
    return dict(sorted(out.items(), key=lambda kv: int(kv[0])))


def _mask_path(run_dir: Path, idx: int, labels_path: str | Path) -> Path:
    """The run's mask PNG of source frame idx; InputError when the run has no masks or not that frame."""
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run folder")
    folder = run_dir / "mask"
    if not folder.is_dir():
        raise InputError(f"{run_dir}: no mask/ folder (run dimde-infer with --save mask)")
    path = folder / f"{idx:06d}.png"
    if not path.is_file():
        have = sorted(p.name for p in folder.glob("[0-9]*.png"))
        span = f"{len(have)} mask frames ({have[0][:-4]}..{have[-1][:-4]})" if have else "no mask frames"
        raise InputError(f"{run_dir}: {span}, the labels {labels_path} need frame {idx} (labels for another "
                         f"video, or a run with --start / --stride / --max-frames?)")
    return path


def score_run(run_dir: str | Path, labels_path: str | Path) -> dict[str, Any]:
    """Every labelled frame of a run folder with --save mask: found rates (all boxes, main boxes) and the
    mean mask share outside the boxes."""
    labels = read_labels(labels_path)
    frames = {}
    for key, boxes in labels.items():
        path = _mask_path(Path(run_dir), int(key), labels_path)
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise InputError(f"{path}: cannot read the mask PNG")
        h, w = mask.shape[:2]
        if any(b["box"][2] > w or b["box"][3] > h for b in boxes):
            raise InputError(f"{labels_path}: frame {key} has a box beyond the run's {w}x{h} masks (labels in "
                             f"another video's pixels?)")
        frames[key] = score_mask(mask, boxes)
    allb = [b for f in frames.values() for b in f["boxes"]]
    main = [b for b in allb if b["main"]]
    rate = (lambda bs: sum(b["found"] for b in bs) / len(bs) if bs else float("nan"))
    return {"run": str(run_dir), "labels": str(labels_path), "frames": len(frames), "boxes": len(allb),
            "found": sum(b["found"] for b in allb), "main_boxes": len(main), "main_found": sum(b["found"] for b in main),
            "found_rate": rate(allb), "main_found_rate": rate(main),
            "outside_share": float(np.mean([f["outside_share"] for f in frames.values()])),
            "found_share": FOUND_SHARE, "per_frame": frames}
