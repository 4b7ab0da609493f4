"""Moving-object masks against hand-labelled boxes on real clips (no per-pixel ground truth there).

For each labelled frame: a box is *found* when at least `found_share` of its pixels are masked; the mask
area outside every labelled box (false objects: shadows, the bonnet, trees) as a share of the frame.
Where the run wrote depth PNGs, each box's depth profile too: its *rise* (upper body over foot depth) and
its *contrast* (what is behind it, just above the box, over the upper body). A car the depth shows stands
up from the road (rise ~1) in front of what is behind it (contrast > 1); one the depth paints as road
climbs towards the horizon (rise >> 1), and one lost in a blob of equal depth has contrast ~1. A box
*stands out* at rise <= RISE_MAX and contrast >= RISE_MAX (the usual 1.25 depth-ratio tolerance; a body
nearer than its foot is not held against it): a
ground-truth-free check of "the cars ahead nearer than the road behind them" on real clips.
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
from dimde_infer.writers import KITTI_SCALE

FOUND_SHARE = 0.30
RISE_MAX = 1.25
MIN_RISE_BOX_PX = 8      # boxes shorter than this (pixels) have no rise: too few rows for a foot and a body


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


def depth_profile(depth: np.ndarray, box: list[float]) -> dict[str, float] | None:
    """Depth medians of a box [x0, y0, x1, y1] (pixels) in depth float32 [H, W] (metres or any scale; 0 /
    non-finite invalid), in the central half of its columns (clear of the road beside a car): `foot` (the
    box's bottom 15%), `body` (rows 15-45% of its height) and `behind` (a band half the box's height above
    it, cut short at the image's top edge: what the car stands in front of). None for a box under
    MIN_RISE_BOX_PX rows or with a part empty (a box at the top edge has nothing above it)."""
    x0, y0, x1, y1 = (int(v) for v in box)
    h, w = y1 - y0, x1 - x0
    if h < MIN_RISE_BOX_PX:
        return None
    cols = slice(x0 + w // 4, max(x1 - w // 4, x0 + w // 4 + 1))

    def median(r0: int, r1: int) -> float | None:
        r0 = max(r0, 0)
        if r1 <= r0:
            return None                  # a box at the top edge: nothing above it
        part = depth[r0:r1, cols]
        ok = part[np.isfinite(part) & (part > 0)]
        return float(np.median(ok)) if ok.size else None

    parts = {"foot": median(y0 + int(0.85 * h), y1), "body": median(y0 + int(0.15 * h), y0 + int(0.45 * h)),
             "behind": median(y0 - h // 2, y0)}
    return None if any(v is None for v in parts.values()) else parts  # type: ignore[return-value]


def _rise_scores(depth: np.ndarray, per: list[dict[str, Any]]) -> None:
    """Add each scored box's depth rise (body / foot), contrast (behind / body) and whether it stands out
    (rise <= RISE_MAX and contrast >= RISE_MAX) to its record, in place."""
    for b in per:
        prof = depth_profile(depth, b["box"])
        if prof is None:
            b.update(depth_rise=None, depth_contrast=None, stands_out=None)
            continue
        rise, contrast = prof["body"] / prof["foot"], prof["behind"] / prof["body"]
        b.update(depth_rise=round(rise, 4), depth_contrast=round(contrast, 4),
                 stands_out=rise <= RISE_MAX and contrast >= RISE_MAX)


def _read_depth(run_dir: Path, idx: int, size: tuple[int, int]) -> np.ndarray | None:
    """The run's depth of source frame idx (float32 [H, W] metres, from its 16-bit PNG, size (H, W) that of
    the masks), or None when the run wrote none for it; a one-line InputError for any other PNG."""
    path = run_dir / "depth" / f"{idx:06d}.png"
    if not path.is_file():
        return None
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.shape != size or raw.dtype != np.uint16:
        found = "unreadable" if raw is None else f"{raw.shape[1]}x{raw.shape[0]} {raw.dtype}" + (
            f" x {raw.shape[2]}" if raw.ndim == 3 else "")
        raise InputError(f"{path}: not a {size[1]}x{size[0]} 16-bit single-channel depth PNG like the run's "
                         f"masks ({found})")
    return raw.astype(np.float32) / KITTI_SCALE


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
        if have and int(have[0][:-4]) < idx < int(have[-1][:-4]):
            raise InputError(f"{path}: missing (the run's other mask frames span {have[0][:-4]}..{have[-1][:-4]}; "
                             f"the labels {labels_path} need frame {idx})")
        span = f"{len(have)} mask frames ({have[0][:-4]}..{have[-1][:-4]})" if have else "no mask frames"
        raise InputError(f"{run_dir}: {span}, the labels {labels_path} need frame {idx} (labels for another "
                         f"video, or a run with --start / --stride / --max-frames?)")
    return path


def score_run(run_dir: str | Path, labels_path: str | Path) -> dict[str, Any]:
    """Every labelled frame of a run folder with --save mask: found rates (all boxes, main boxes) and the
    mean mask share outside the boxes; where the run wrote depth PNGs, each box's depth profile (rise,
    contrast, stands out) and the counts of boxes that stand out (all, main) among those with one."""
    labels = read_labels(labels_path)
    frames: dict[str, dict[str, Any]] = {}
    size = (0, 0)
    for key, boxes in labels.items():
        path = _mask_path(Path(run_dir), int(key), labels_path)
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise InputError(f"{path}: cannot read the mask PNG")
        h, w = mask.shape[:2]
        if frames and (h, w) != size:
            raise InputError(f"{path}: {w}x{h}, the run's other masks are {size[1]}x{size[0]}")
        size = (h, w)
        if any(b["box"][2] > w or b["box"][3] > h for b in boxes):
            raise InputError(f"{labels_path}: frame {key} has a box beyond the run's {w}x{h} masks (labels in "
                             f"another video's pixels?)")
        frames[key] = score_mask(mask, boxes)
        depth = _read_depth(Path(run_dir), int(key), (h, w))
        if depth is not None:
            _rise_scores(depth, frames[key]["boxes"])
    allb = [b for f in frames.values() for b in f["boxes"]]
    main = [b for b in allb if b["main"]]
    rate = (lambda bs: sum(b["found"] for b in bs) / len(bs) if bs else float("nan"))
    risen = [b for b in allb if b.get("stands_out") is not None]
    return {"run": str(run_dir), "labels": str(labels_path), "frames": len(frames), "boxes": len(allb),
            "found": sum(b["found"] for b in allb), "main_boxes": len(main), "main_found": sum(b["found"] for b in main),
            "found_rate": rate(allb), "main_found_rate": rate(main),
            "outside_share": float(np.mean([f["outside_share"] for f in frames.values()])),
            "found_share": FOUND_SHARE,
            "depth_boxes": len(risen), "stand_out": sum(bool(b["stands_out"]) for b in risen),
            "main_depth_boxes": sum(b["main"] for b in risen),
            "main_stand_out": sum(bool(b["stands_out"]) and b["main"] for b in risen),
            "median_depth_rise": round(float(np.median([b["depth_rise"] for b in risen])), 4) if risen else None,
            "median_depth_contrast": (round(float(np.median([b["depth_contrast"] for b in risen])), 4)
                                      if risen else None),
            "rise_max": RISE_MAX, "per_frame": frames}
