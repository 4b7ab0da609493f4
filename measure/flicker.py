"""Temporal flicker of a written depth sequence: how much each pixel's depth jumps between frames.

For a camera driving forward, the road just ahead sits at a constant depth per pixel, so the median
relative change |d_t / d_(t-1) - 1| over that region is jitter, not motion ("road flicker"). The same
statistic over every valid pixel ("pixel flicker") also counts true motion and is reported beside it.
Region "road": rows 72-92 % of the height, columns 35-65 % of the width (the lane ahead of a dash-cam).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

import numpy as np

from dimde_infer.errors import InputError
from dimde_infer.sources import natural_key
from dimde_infer.writers import read_depth_png

ROAD_ROWS = (0.72, 0.92)
ROAD_COLS = (0.35, 0.65)


def road_region(height: int, width: int) -> tuple[slice, slice]:
    """(rows, cols) slices of the road-ahead region of an image height x width pixels."""
    return (slice(int(ROAD_ROWS[0] * height), int(ROAD_ROWS[1] * height)),
            slice(int(ROAD_COLS[0] * width), int(ROAD_COLS[1] * width)))


def _change(a: np.ndarray, b: np.ndarray) -> float | None:
    """Median |b / a - 1| over pixels valid in both float32 maps (metres), None if fewer than 10."""
    ok = (a > 0) & (b > 0) & np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 10:
        return None
    return float(np.median(np.abs(b[ok] / a[ok] - 1.0)))


def flicker(depths: Iterable[np.ndarray]) -> dict[str, Any]:
    """Road and pixel flicker of consecutive depth maps float32 [H, W] (metres, 0 invalid): medians over frame pairs."""
    road, pixel = [], []
    prev = None
    for d in depths:
        if prev is not None and prev.shape == d.shape:
            rs, cs = road_region(*d.shape)
            r, p = _change(prev[rs, cs], d[rs, cs]), _change(prev, d)
            if r is not None:
                road.append(r)
            if p is not None:
                pixel.append(p)
        prev = d
    med = (lambda v: float(np.median(v)) if v else float("nan"))
    return {"pairs": len(road), "road_flicker": med(road), "pixel_flicker": med(pixel),
            "road_flicker_p90": float(np.percentile(road, 90)) if road else float("nan"),
            "region": {"rows": list(ROAD_ROWS), "cols": list(ROAD_COLS)},
            "definition": "median over frame pairs of the median |d_t / d_(t-1) - 1| (road: the lane ahead)"}


def flicker_of_run(out_dir: str | Path) -> dict[str, Any]:
    """Flicker of a dimde-infer output folder's depth/*.png (16-bit, depth x 256), in frame order."""
    folder = Path(out_dir) / "depth"
    files = sorted(folder.glob("*.png"), key=lambda p: natural_key(p.name)) if folder.is_dir() else []
    if len(files) < 2:
        raise InputError(f"{out_dir}: needs a depth/ folder with at least 2 depth PNGs")

    def maps() -> Iterable[np.ndarray]:
        for f in files:
            d = read_depth_png(f)
            if d is None:
                raise InputError(f"{f}: not a 16-bit depth PNG")
            yield d

    return {"source": str(out_dir), "frames": len(files), **flicker(maps())}
