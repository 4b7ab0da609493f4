"""Pseudo ground truth from a rectified stereo pair: semi-global matching, kept where left and right agree.

A rectified pair with a known baseline gives metric depth z = bf / disparity (bf = baseline x focal length,
pixel metres). OpenCV's StereoSGBM matches both ways (left to right, and the mirrored pair for right to
left); a pixel is kept only where the two disparities agree within `max_lr_px` and the disparity exceeds
`min_disparity_px` (far, error-prone depth is dropped; `MetricsConfig.max_depth` caps it again). Not LiDAR:
SGBM errs on textureless and repetitive surfaces and at occlusions, which the left-right check thins
out but does not remove; the figures it gives are labelled "stereo (pseudo-GT)".

Folder layout (KITTI odometry as pyslam ships it, `../shared/data/real_video/kitti_odom_06_pyslam`): a
`calib.json` with `K` (3x3, pixels) and `stereo_bf_px_m`; left images `<name>.png`, each right partner
`<name>` with `-R-` inserted before its last part (`kitti06-12-color.png` / `kitti06-12-R-color.png`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dimde_infer.errors import InputError


@dataclass(frozen=True)
class StereoConfig:
    """SGBM settings (pixels) and the agreement test of the two directions."""

    num_disparities: int = 128     # searched disparity range, multiple of 16
    block: int = 5                 # matching window side (odd)
    uniqueness: int = 15           # SGBM's margin (%) of the best match over the second best
    max_lr_px: float = 1.0         # left-right disagreement above which a pixel is dropped
    min_disparity_px: float = 2.0  # smaller disparities (farther than bf / 2) are dropped


def _sgbm(cfg: StereoConfig) -> cv2.StereoSGBM:
    """An SGBM matcher (smoothness penalties P1 = 8 b^2, P2 = 32 b^2, as OpenCV's sample)."""
    b = cfg.block
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=cfg.num_disparities, blockSize=b, P1=8 * b * b,
                                 P2=32 * b * b, disp12MaxDiff=-1, uniquenessRatio=cfg.uniqueness,
                                 speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_HH)


def disparity_lr(left: np.ndarray, right: np.ndarray, cfg: StereoConfig = StereoConfig()) -> np.ndarray:
    """Left-image disparity (pixels, float32 [H, W]) of a rectified BGR uint8 pair; 0 where the left-to-right
    and right-to-left matches disagree, where none was found, or in the unsearched left margin."""
    gl, gr = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (left, right))
    d_left = _sgbm(cfg).compute(gl, gr).astype(np.float32) / 16.0
    # right-image disparity: the mirrored pair, matched as a left-right pair, mirrored back
    d_right = cv2.flip(_sgbm(cfg).compute(cv2.flip(gr, 1), cv2.flip(gl, 1)), 1).astype(np.float32) / 16.0
    h, w = d_left.shape
    cols = np.arange(w, dtype=np.float32)[None, :]
    target = np.clip(np.rint(cols - d_left), 0, w - 1).astype(np.int64)     # x_right = x_left - d
    back = np.take_along_axis(d_right, target, axis=1)
    ok = (d_left >= cfg.min_disparity_px) & (np.abs(d_left - back) <= cfg.max_lr_px)
    ok[:, :cfg.num_disparities] = False
    return np.where(ok, d_left, 0.0).astype(np.float32)


def stereo_depth(left: np.ndarray, right: np.ndarray, bf: float, cfg: StereoConfig = StereoConfig()) -> np.ndarray:
    """Depth (metres, float32 [H, W], 0 = invalid) of a rectified pair with bf = baseline x focal (px m)."""
    disp = disparity_lr(left, right, cfg)
    return np.where(disp > 0, bf / np.maximum(disp, 1e-6), 0.0).astype(np.float32)


def read_stereo_calib(folder: Path) -> tuple[np.ndarray, float]:
    """K (float64 3x3, pixels) and bf (px m) from folder/calib.json; InputError when either is missing."""
    path = folder / "calib.json"
    if not path.is_file():
        raise InputError(f"{folder}: no calib.json (a stereo folder needs one with K and stereo_bf_px_m)")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not readable JSON ({exc})") from None
    missing = [k for k in ("K", "stereo_bf_px_m") if not isinstance(data, dict) or k not in data]
    if missing:
        raise InputError(f"{path}: no stereo calibration: missing key(s) {', '.join(missing)}")
    try:
        K = np.asarray(data["K"], dtype=np.float64)
        bf = float(data["stereo_bf_px_m"])
    except (ValueError, TypeError) as exc:
        raise InputError(f"{path}: bad stereo calibration ({exc})") from None
    if K.shape != (3, 3) or not bf > 0:
        raise InputError(f"{path}: K must be 3x3 and stereo_bf_px_m > 0")
    return K, bf


def right_partner(left: Path) -> Path:
    """The right image of a left image: `-R-` inserted before the name's last '-' part."""
    stem, _, last = left.stem.rpartition("-")
    return left.with_name(f"{stem}-R-{last}{left.suffix}") if stem else left.with_name(f"{left.stem}-R{left.suffix}")


def stereo_pairs(folder: Path) -> list[tuple[Path, Path]]:
    """(left, right) image pairs in folder (left `<name>.png`, right `right_partner`); no calibration check."""
    return [(p, right_partner(p)) for p in sorted(folder.glob("*.png"))
            if "-R-" not in p.name and right_partner(p).is_file()]


def looks_like_stereo(folder: Path) -> bool:
    """Whether folder holds image pairs and a calib.json that names a stereo baseline (format detection)."""
    calib = folder / "calib.json"
    return calib.is_file() and "stereo_bf_px_m" in calib.read_text(errors="replace") and bool(stereo_pairs(folder))


def find_stereo(folder: Path) -> list[tuple[Path, Path]]:
    """The pairs of a folder given as stereo: its calibration checked first; InputError naming what is missing."""
    read_stereo_calib(folder)
    pairs = stereo_pairs(folder)
    if not pairs:
        raise InputError(f"{folder}: no stereo pair (a left <name>-<last>.png beside its right <name>-R-<last>.png)")
    return pairs
