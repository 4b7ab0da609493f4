"""Temporal fusion (dimde_infer.temporal): a forward-moving camera over a road with exact flow and pose,
per-frame depth noise: steadier and nearer the truth, exact finite memory, gates and resets."""
from __future__ import annotations

import numpy as np
import pytest

from dimde_infer import DimdeError
from dimde_infer.motion import EgoMotion
from dimde_infer.temporal import TemporalConfig, TemporalFusion

H, W = 96, 320
K = np.array([[200.0, 0.0, 160.0], [0.0, 200.0, 40.0], [0.0, 0.0, 1.0]])
CAM_H, WALL, STEP = 1.5, 40.0, 1.0       # camera height (m), wall distance at frame 0 (m), metres a frame


def _truth(k: int) -> np.ndarray:
    """True depth float32 [H, W] (m) at frame k: the road below the horizon, a wall ahead above it."""
    v = np.arange(H, dtype=np.float64)[:, None] + np.zeros((1, W))
    wall = WALL - STEP * k
    road = np.where(v > K[1, 2], CAM_H * K[1, 1] / np.maximum(v - K[1, 2], 1e-9), np.inf)
    return np.minimum(road, wall).astype(np.float32)


def _flow(depth: np.ndarray) -> np.ndarray:
    """Exact flow float32 [H, W, 2] of static points of `depth` for X_prev = X_cur + (0, 0, STEP)."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    X = np.stack([(x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1], np.ones_like(x)]) * depth
    X[2] += STEP
    u, v = K[0, 0] * X[0] / X[2] + K[0, 2], K[1, 1] * X[1] / X[2] + K[1, 2]
    return np.stack([u - x, v - y], axis=-1).astype(np.float32)


def _ego() -> EgoMotion:
    """The pose of every frame pair: no rotation, unit translation straight ahead."""
    return EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, 1.0]))


def _noisy(k: int, rng: np.random.Generator, sigma: float = 0.05) -> np.ndarray:
    """Frame k's depth with a smooth multiplicative error field (a 'jumping road'), float32 [H, W]."""
    coarse = rng.normal(0.0, sigma, (4, 10))
    field = np.kron(coarse, np.ones((H // 4, W // 10)))
    return (_truth(k) * np.exp(field)).astype(np.float32)


def _flicker(a: np.ndarray, b: np.ndarray) -> float:
    """Median |b / a - 1| on the road rows (the measure of dimde-eval --flicker)."""
    rows = slice(int(0.72 * H), int(0.92 * H))
    return float(np.median(np.abs(b[rows] / a[rows] - 1.0)))


def _run(fusion: TemporalFusion, depths: list[np.ndarray]) -> tuple[list[np.ndarray], list[dict]]:
    """Fused maps and records for frames given as raw depths (frame 0 has no previous frame)."""
    out, recs = [], []
    for k, d in enumerate(depths):
        f, r = fusion.update(d, None if k == 0 else _flow(_truth(k)), None, None if k == 0 else _ego(), K)
        out.append(f)
        recs.append(r)
    return out, recs


def test_fusion_steadies_depth_and_brings_it_nearer_the_truth() -> None:
    rng = np.random.default_rng(0)
    raw = [_noisy(k, rng) for k in range(12)]
    fused, recs = _run(TemporalFusion(TemporalConfig(frames=3)), raw)
    raw_flicker = np.median([_flicker(a, b) for a, b in zip(raw[4:], raw[5:])])
    fused_flicker = np.median([_flicker(a, b) for a, b in zip(fused[4:], fused[5:])])
    assert fused_flicker < 0.65 * raw_flicker, (raw_flicker, fused_flicker)
    err = (lambda maps: np.mean([np.mean(np.abs(m / _truth(k + 4) - 1)) for k, m in enumerate(maps)]))
    assert err(fused[4:]) < 0.8 * err(raw[4:])
    # the translation's length in the depth's units is fitted (truth: STEP)
    assert np.median([r["t_length"] for r in recs[4:]]) == pytest.approx(STEP, rel=0.15)
    assert [r["frames"] for r in recs[:5]] == [0, 1, 2, 3, 3] and min(r["fused"] for r in recs[1:]) > 0.8


def test_output_depends_on_the_last_frames_only() -> None:
    """The basis of byte-identical resumes: restarting `frames` frames back gives the same bytes."""
    rng = np.random.default_rng(1)
    raw = [_noisy(k, rng) for k in range(9)]
    cfg = TemporalConfig(frames=3)
    full, _ = _run(TemporalFusion(cfg), raw)
    restart = TemporalFusion(cfg)
    late = [restart.update(raw[k], None if k == 5 else _flow(_truth(k)), None, None if k == 5 else _ego(), K)[0]
            for k in range(5, 9)]
    assert late[-1].tobytes() == full[8].tobytes()
    assert late[0].tobytes() != full[5].tobytes()    # without its history a frame is not the same


def test_moving_pixels_and_disagreeing_depth_are_not_fused() -> None:
    rng = np.random.default_rng(2)
    raw = [_noisy(k, rng, 0.02) for k in range(5)]
    raw[4][60:80, 100:140] *= 0.5            # something new in front: the carried depths disagree
    mask = np.zeros((H, W), np.uint8)
    mask[10:30, 200:260] = 1                 # a moving object: never fused
    fusion = TemporalFusion(TemporalConfig(frames=3))
    _run(fusion, raw[:4])
    fused, rec = fusion.update(raw[4], _flow(_truth(4)), mask, _ego(), K)
    np.testing.assert_array_equal(fused[60:80, 100:140], raw[4][60:80, 100:140])
    np.testing.assert_array_equal(fused[mask > 0], raw[4][mask > 0])
    assert np.mean(fused[85:, :] != raw[4][85:, :]) > 0.5 and rec["fused"] > 0.5


def test_no_pose_or_flow_starts_the_history_again() -> None:
    rng = np.random.default_rng(3)
    raw = [_noisy(k, rng) for k in range(4)]
    fusion = TemporalFusion(TemporalConfig())
    _run(fusion, raw[:3])
    failed = EgoMotion(reason="RANSAC failed")
    out, rec = fusion.update(raw[3], _flow(_truth(3)), None, failed, K)
    assert out is raw[3] and rec["frames"] == 0
    out, rec = fusion.update(raw[3], _flow(_truth(3)), None, _ego(), K)
    assert rec["frames"] == 1                # only the frame after the failure is carried


def test_disabled_fusion_returns_the_depth_and_bad_settings_are_refused() -> None:
    d = _truth(0)
    fusion = TemporalFusion(TemporalConfig(enabled=False))
    assert fusion.update(d, _flow(d), None, _ego(), K)[0] is d
    with pytest.raises(DimdeError, match="temporal frames"):
        TemporalConfig(frames=-1)
    with pytest.raises(DimdeError, match="gate"):
        TemporalConfig(gate=0.0)
