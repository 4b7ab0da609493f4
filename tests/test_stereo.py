"""Stereo pseudo ground truth (dimde_measure.stereo) and the `stereo` format of dimde-eval."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dimde_infer.errors import InputError
from dimde_measure.gt_formats import detect_formats, find_frames, load
from dimde_measure.stereo import StereoConfig, disparity_lr, right_partner, stereo_depth

BF = 380.0          # px m, KITTI-like
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_video" / "kitti_odom_06_pyslam"


def _pair(d_top: float = 24.0, d_bottom: float = 48.0, h: int = 120, w: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """A textured rectified pair of two fronto-parallel planes: the upper half at disparity d_top px, the
    lower half at d_bottom px (right(x) = left(x + d))."""
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (h, w + 200), dtype=np.uint8), (0, 0), 1.2)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    left = tex[:, 100:100 + w]
    right = np.empty_like(left)
    half = h // 2
    right[:half] = tex[:half, 100 + int(d_top):100 + int(d_top) + w]
    right[half:] = tex[half:, 100 + int(d_bottom):100 + int(d_bottom) + w]
    to_bgr = lambda g: cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    return to_bgr(left), to_bgr(right)


def test_stereo_depth_recovers_two_planes() -> None:
    """Depth = bf / disparity on both planes (within 2 % on 95 % of the kept pixels); the unsearched left
    margin and the rows where the planes meet (mismatched windows) are mostly dropped, not guessed."""
    left, right = _pair()
    cfg = StereoConfig(num_disparities=64)
    depth = stereo_depth(left, right, BF, cfg)
    h = depth.shape[0]
    assert not depth[:, :64].any()
    for rows, d in ((slice(5, h // 2 - 5), 24.0), (slice(h // 2 + 5, h - 5), 48.0)):
        z = depth[rows, 64:]
        kept = z[z > 0]
        assert kept.size > 0.8 * z.size
        assert np.mean(np.abs(kept / (BF / d) - 1) < 0.02) > 0.95


def test_unmatched_pixels_get_no_depth() -> None:
    """A right image that is not the left's partner (another texture): almost no pixel is given a depth
    (SGBM's invalid matches, the uniqueness test and the left-right check drop them)."""
    left, _ = _pair()
    rng = np.random.default_rng(9)
    other = cv2.cvtColor(cv2.GaussianBlur(rng.integers(0, 255, left.shape[:2], dtype=np.uint8), (0, 0), 1.2),
                         cv2.COLOR_GRAY2BGR)
    assert (disparity_lr(left, other, StereoConfig(num_disparities=64)) > 0).mean() < 0.1


def test_stereo_folder_is_found_and_loaded(tmp_path: Path) -> None:
    """A folder with calib.json (K, stereo_bf_px_m) and name / name-R pairs is the `stereo` format."""
    left, right = _pair(h=128, w=448)
    cv2.imwrite(str(tmp_path / "drive-07-color.png"), left)
    cv2.imwrite(str(tmp_path / "drive-07-R-color.png"), right)
    assert right_partner(tmp_path / "drive-07-color.png").name == "drive-07-R-color.png"
    assert detect_formats(tmp_path) == []                                   # no stereo calibration yet
    K = [[400.0, 0, 224.0], [0, 400.0, 64.0], [0, 0, 1]]
    (tmp_path / "calib.json").write_text(json.dumps({"K": K, "stereo_bf_px_m": BF}))
    assert detect_formats(tmp_path) == ["stereo"]
    (src,) = find_frames(tmp_path, "stereo")
    frame = load(src)
    assert frame.name == "drive-07-color" and np.allclose(frame.K, K) and frame.protocol.max_depth == 50.0
    assert (frame.depth > 0).mean() > 0.5
    (tmp_path / "calib.json").write_text(json.dumps({"K": K}))
    assert detect_formats(tmp_path) == []
    with pytest.raises(InputError, match="stereo calibration: missing key"):
        load(src)
    # given as stereo, a folder says what it lacks
    with pytest.raises(InputError, match="missing key.*stereo_bf_px_m"):
        find_frames(tmp_path, "stereo")
    (tmp_path / "calib.json").write_text("{")
    with pytest.raises(InputError, match="not readable JSON"):
        find_frames(tmp_path, "stereo")
    (tmp_path / "calib.json").unlink()
    with pytest.raises(InputError, match="no calib.json"):
        find_frames(tmp_path, "stereo")
    (tmp_path / "calib.json").write_text(json.dumps({"K": K, "stereo_bf_px_m": BF}))
    (tmp_path / "drive-07-R-color.png").unlink()
    with pytest.raises(InputError, match="no stereo pair"):
        find_frames(tmp_path, "stereo")


@pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared/data (KITTI odometry 06 stereo pair)")
def test_kitti_odometry_pair_gives_plausible_road_depth() -> None:
    """On the KITTI odometry pair the stereo depth of the road below the car rises towards the horizon, as a
    flat road's h fy / (v - cy) does at 1.65 m (within 15 % at the median of the kept road rows)."""
    (src,) = find_frames(SHARED, "stereo")
    frame = load(src)
    h, w = frame.depth.shape
    fy, cy = frame.K[1, 1], frame.K[1, 2]
    rows = np.arange(int(cy) + 60, h - 10)
    band = frame.depth[rows][:, int(0.45 * w):int(0.55 * w)]
    flat = 1.65 * fy / (rows - cy)
    ratio = np.nanmedian(np.where(band > 0, band, np.nan) / flat[:, None])
    assert 0.85 < ratio < 1.15 and (frame.depth > 0).mean() > 0.4
