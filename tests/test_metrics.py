"""Eigen metrics, scalings, region masks and accumulation on hand-made arrays."""
from __future__ import annotations

import math

import numpy as np
import pytest

from dimde_infer.errors import DimdeError
from dimde_measure.metrics import (DepthScorer, MetricsConfig, boundary_mask, crop_mask, depth_edges,
                                 eigen_metrics, score_frames, valid_mask)


def _scene(h: int = 24, w: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A ramp background (metres) with a near box as object 1: (gt float32 [H, W], labels int32 [H, W])."""
    gt = np.tile(np.linspace(4.0, 12.0, w, dtype=np.float32), (h, 1))
    labels = np.zeros((h, w), np.int32)
    labels[8:16, 10:18] = 1
    gt[labels == 1] = 3.0
    return gt, labels


def _all(res: dict, mode: str = "median", region: str = "all", acc: str = "frame_mean") -> dict:
    return res["scalings"][mode][region][acc]


def test_perfect_prediction_has_zero_error() -> None:
    gt, labels = _scene()
    res = score_frames([gt.copy()], [gt], [labels], MetricsConfig(max_depth=80.0))
    for mode in ("median", "global", "none"):
        m = _all(res, mode)
        assert m["abs_rel"] == pytest.approx(0.0, abs=1e-7)
        assert m["rmse"] == pytest.approx(0.0, abs=1e-6)
        assert m["rmse_log"] == pytest.approx(0.0, abs=1e-6)
        assert m["a1"] == 1.0 and m["a2"] == 1.0 and m["a3"] == 1.0
    assert res["scalings"]["none"]["objects"]["scale_error_mean"] == pytest.approx(0.0, abs=1e-7)


def test_constant_scale_removed_by_median_but_not_raw() -> None:
    gt, labels = _scene()
    res = score_frames([2.0 * gt], [gt], [labels], MetricsConfig())
    assert _all(res, "median")["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert _all(res, "global")["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    raw = _all(res, "none")
    assert raw["abs_rel"] == pytest.approx(1.0, rel=1e-6)        # |2g - g| / g
    assert raw["a1"] == 0.0 and raw["a3"] == 0.0                 # ratio 2 > 1.25^3
    assert raw["rmse"] == pytest.approx(math.sqrt(np.mean(gt ** 2)), rel=1e-5)
    assert res["scale_drift"]["frame_scales"][0] == pytest.approx(0.5, rel=1e-6)


def test_known_values_on_two_pixels() -> None:
    m = eigen_metrics(np.array([1.0, 4.0]), np.array([2.0, 4.0]))
    assert m["abs_rel"] == pytest.approx(0.25)                   # (0.5 + 0) / 2
    assert m["sq_rel"] == pytest.approx(0.25)                    # (1 / 2 + 0) / 2
    assert m["rmse"] == pytest.approx(math.sqrt(0.5))
    assert m["rmse_log"] == pytest.approx(math.sqrt(math.log(2) ** 2 / 2))
    assert m["a1"] == 0.5 and m["a2"] == 0.5 and m["a3"] == 0.5  # ratio 2 > 1.25^3 = 1.95


def test_biased_object_shows_in_dynamic_region_only() -> None:
    gt, labels = _scene()
    pred = gt.copy()
    pred[labels == 1] *= 1.5                                     # object predicted 50 % too far
    res = score_frames([pred], [gt], [labels], MetricsConfig())
    med = res["scalings"]["median"]
    assert med["static"]["frame_mean"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert med["dynamic"]["frame_mean"]["abs_rel"] == pytest.approx(0.5, rel=1e-5)
    assert med["all"]["frame_mean"]["abs_rel"] > 0.0
    assert med["objects"]["count"] == 1
    assert med["objects"]["scale_error_mean"] == pytest.approx(0.5, rel=1e-5)
    assert med["objects"]["error_bias_pct"] == pytest.approx(50.0, rel=1e-5)
    assert med["dynamic"]["pixels"] == 64 and med["static"]["pixels"] == 24 * 32 - 64


def test_nan_and_zero_handling() -> None:
    gt, _ = _scene(8, 8)
    gt[0, 0] = 0.0                                               # invalid GT: ignored
    gt[0, 1] = np.nan                                            # invalid GT: ignored
    gt[0, 2] = 100.0                                             # beyond the cap: ignored
    pred = gt.copy()
    pred[0, 0] = np.nan                                          # under invalid GT: no effect
    cfg = MetricsConfig(max_depth=80.0)
    res = score_frames([pred], [gt], None, cfg)
    assert res["scalings"]["none"]["all"]["pixels"] == 64 - 3
    assert _all(res, "none")["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    pred[1, 1] = np.nan                                          # NaN at a valid pixel: penalised as max_depth
    pred[1, 2] = 0.0                                             # zero: clamped to min_depth
    res = score_frames([pred], [gt], None, cfg)
    none = res["scalings"]["none"]
    assert none["pred_invalid_pixels"] == 1
    assert none["all"]["pixels"] == 61
    expected = (abs(80.0 - gt[1, 1]) / gt[1, 1] + abs(1e-3 - gt[1, 2]) / gt[1, 2]) / 61
    assert none["all"]["frame_mean"]["abs_rel"] == pytest.approx(expected, rel=1e-5)
    assert math.isfinite(none["all"]["frame_mean"]["rmse"])


def test_global_scale_exposes_drift_frame_mean_vs_pixel_weighted() -> None:
    gt = np.full((8, 8), 4.0, np.float32)
    small = np.full((4, 4), 4.0, np.float32)                     # 16 pixels vs 64 pixels
    res = score_frames([gt * 1.0, small * 2.0], [gt, small], None, MetricsConfig())
    assert _all(res, "median")["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    glob = res["scalings"]["global"]
    assert glob["scale"] == pytest.approx(1.0, rel=1e-6)          # 64 pixels dominate the pooled median
    assert glob["all"]["frame_mean"]["abs_rel"] == pytest.approx(0.5, rel=1e-5)       # (0 + 1) / 2
    assert glob["all"]["pixel_weighted"]["abs_rel"] == pytest.approx(16 / 80, rel=1e-5)  # pooled
    assert res["scale_drift"]["max_over_min"] == pytest.approx(2.0, rel=1e-6)


def test_boundary_band_around_discontinuity() -> None:
    gt, labels = _scene()
    valid = valid_mask(gt, MetricsConfig())
    edges = depth_edges(gt, valid, 1.25)
    assert edges[12, 10] and edges[12, 9] and not edges[12, 13] and not edges[2, 2]
    band = boundary_mask(gt, valid, MetricsConfig(boundary_px=2))
    assert band[12, 7] and not band[12, 6] and not band[12, 13]   # within 2 px of the box edge
    sparse = np.zeros_like(gt)
    sparse[::4, :] = gt[::4, :]                                  # 25 % density: like LiDAR
    assert boundary_mask(sparse, valid_mask(sparse, MetricsConfig()), MetricsConfig()) is None
    # an error far from edges leaves the boundary RMSE at zero
    pred = gt.copy()
    pred[2, 2] *= 2.0
    res = score_frames([pred], [gt], [labels], MetricsConfig(boundary_px=2))
    assert res["scalings"]["none"]["boundary"]["frame_mean"]["rmse"] == pytest.approx(0.0, abs=1e-6)
    assert res["scalings"]["none"]["all"]["frame_mean"]["rmse"] > 0.0


def test_crops_and_shape_check() -> None:
    m = crop_mask(375, 1242, "garg")
    rows = np.where(m.any(axis=1))[0]
    assert rows[0] == 153 and rows[-1] == 370
    n = crop_mask(480, 640, "nyu")
    assert n.sum() == (471 - 45) * (601 - 41)
    with pytest.raises(DimdeError):
        crop_mask(10, 10, "bogus")
    with pytest.raises(DimdeError):
        DepthScorer(MetricsConfig()).add(np.ones((4, 4)), np.ones((4, 5)))


def test_global_scale_is_per_sequence() -> None:
    gt, labels = _scene(8, 8)
    pooled = DepthScorer(MetricsConfig())
    split = DepthScorer(MetricsConfig())
    for seq, s in ((0, 2.0), (1, 0.5)):                          # each sequence consistent, scales differ
        for _ in range(2):
            pooled.add(s * gt, gt, labels)
            split.add(s * gt, gt, labels, sequence=seq)
    assert split.result()["scalings"]["global"]["all"]["frame_mean"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert split.result()["scalings"]["global"]["sequence_scales"] == {"0": pytest.approx(0.5), "1": pytest.approx(2.0)}
    assert pooled.result()["scalings"]["global"]["all"]["frame_mean"]["abs_rel"] > 0.1


def test_median_ratio_is_the_pixels_median_not_the_ratio_of_medians() -> None:
    # ratios gt / pred 0.5, 1, 1.5, 2, 0.5: their median is 1, while median(gt) / median(pred) = 3 / 2
    gt = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]], np.float32)
    pred = np.array([[2.0, 2.0, 2.0, 2.0, 10.0]], np.float32)
    res = score_frames([pred], [gt], [None], MetricsConfig(max_depth=80.0))
    assert res["scale_drift"]["frame_median_ratios"][0] == pytest.approx(1.0, rel=1e-6)
    assert res["scale_drift"]["frame_scales"][0] == pytest.approx(1.5, rel=1e-6)


def test_the_metric_line_lists_each_frame_and_summarises_many() -> None:
    """dimde-eval --camera-height's line: both statistics per frame in brackets; past 10 frames a median
    and range instead of an ever longer list."""
    from dimde_cli.eval import _metric_line
    gt = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]], np.float32)
    pred = np.array([[2.0, 2.0, 2.0, 2.0, 10.0]], np.float32)
    two = _metric_line("kitti", score_frames([pred, gt], [gt, gt], None, MetricsConfig(max_depth=80.0)))
    assert "median(GT/pred) [1.000, 1.000]; median(GT)/median(pred) [1.500, 1.000]" in two, two
    many = _metric_line("dgp", score_frames([pred] * 6 + [gt] * 6, [gt] * 12, None, MetricsConfig(max_depth=80.0)))
    assert "median(GT)/median(pred) median 1.500 over 12 frames, 1.000-1.500" in many, many
