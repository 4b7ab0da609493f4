"""The ego vehicle's bonnet: found where the image bottom stays unchanged while the scene flows, cut out
of the moving-object masks; not declared while the camera stands, nor for a vehicle at a corner."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from dimde_infer.engine import DepthEngine, EngineConfig
from dimde_infer.motion.bonnet import BonnetConfig, EgoVehicle, cut_out
from dimde_infer.motion.config import MotionResult
from dimde_infer.motion.segment import objects_from_labels
from dimde_synth import SynthConfig, generate

H, W = 48, 80


def _pair(rng: np.random.Generator, still: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two random frames that agree only inside `still` (bool [H, W])."""
    prev = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    cur = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    cur[still] = prev[still]
    return prev, cur


def _flow(px: float) -> np.ndarray:
    """A uniform flow of px pixels (the scene passing)."""
    return np.full((H, W, 2), px / np.sqrt(2.0), np.float32)


def test_a_still_band_across_the_bottom_is_the_ego_vehicle_once_the_evidence_is_in() -> None:
    rng = np.random.default_rng(0)
    band = np.zeros((H, W), bool)
    band[40:] = True
    ego = EgoVehicle(BonnetConfig())
    found = [ego.update(_flow(3.0), *_pair(rng, band)) for _ in range(5)]
    assert all(f is None for f in found[:3])                       # min_evidence = 4 frames
    assert found[3] is not None and np.array_equal(found[3], band) and np.array_equal(found[4], band)


def test_no_evidence_while_the_camera_stands_and_none_from_a_corner_object() -> None:
    rng = np.random.default_rng(1)
    band = np.zeros((H, W), bool)
    band[40:] = True
    standing = EgoVehicle(BonnetConfig())
    assert all(standing.update(_flow(0.2), *_pair(rng, band)) is None for _ in range(8))
    corner = np.zeros((H, W), bool)
    corner[30:, 60:] = True             # a lorry alongside at the camera's speed: still, at a corner
    lorry = EgoVehicle(BonnetConfig())
    assert all(lorry.update(_flow(3.0), *_pair(rng, corner)) is None for _ in range(8))
    # the window slides: after a reset nothing is remembered
    ego = EgoVehicle(BonnetConfig())
    for _ in range(4):
        ego.update(_flow(3.0), *_pair(rng, band))
    ego.reset()
    assert ego.update(_flow(3.0), *_pair(rng, band)) is None


def test_cut_out_removes_the_vehicle_from_labels_and_recounts_objects() -> None:
    labels = np.zeros((H, W), np.int32)
    labels[35:48, 10:30] = 1            # a false object on the bonnet, partly above it
    labels[5:15, 50:60] = 2             # a car elsewhere
    labels[42:48, 60:70] = 3            # a false object entirely on the bonnet
    motion = MotionResult(flow=_flow(1.0), residual=np.zeros((H, W), np.float32),
                          mask=(labels > 0).astype(np.uint8), labels=labels, objects=objects_from_labels(labels))
    band = np.zeros((H, W), bool)
    band[40:] = True
    cut = cut_out(motion, band)
    assert not (cut.labels[40:] > 0).any() and np.array_equal(cut.mask, (cut.labels > 0).astype(np.uint8))
    assert [o.label for o in cut.objects] == [1, 2] and cut.objects[0].bbox == (10, 35, 29, 39)
    assert cut_out(motion, np.zeros((H, W), bool)) is motion


def test_the_engine_leaves_a_still_bonnet_out_of_its_masks(monkeypatch) -> None:
    """Generator street with a bonnet painted into every frame, and a motion test that flags it (as both
    tests do on a still bonnet; how much of it depends on the model, so it is injected here): the mask
    covers it without the detector and not with it once the window holds the evidence; frames.jsonl's
    flag says when."""
    import dimde_infer.engine as engine_mod
    from dimde_infer.motion.segment import objects_from_labels as objects_of

    seq = generate(SynthConfig(height=96, width=320, frames=9, seed=12000, scenario="static"))
    yy, xx = np.mgrid[0:96, 0:320]
    bonnet = (yy > 78) & (((xx - 160) / 170.0) ** 2 + ((yy - 118) / 38.0) ** 2 < 1)
    noise = np.random.default_rng(0).normal(0, 6, (int(bonnet.sum()), 3))
    frames = []
    for f in seq.frames:
        f = f.copy()
        f[bonnet] = np.clip(np.array([40, 40, 120]) + noise, 0, 255).astype(np.uint8)
        frames.append(f)
    real = engine_mod.estimate_motion

    def flags_the_bonnet(prev, cur, K, cfg, estimator=None, depth=None, front=None, road=None):
        res = real(prev, cur, K, cfg, estimator, depth=depth, front=front, road=road)
        labels = res.labels.copy()
        labels[cv2.resize(bonnet.astype(np.uint8), labels.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0] = 99
        return MotionResult(flow=res.flow, residual=res.residual, mask=(labels > 0).astype(np.uint8),
                            labels=labels, objects=objects_of(labels), ego=res.ego, timings=res.timings)

    monkeypatch.setattr(engine_mod, "estimate_motion", flags_the_bonnet)
    shares, flagged = {}, []
    for on in (False, True):
        cfg = EngineConfig(threads=1)
        eng = DepthEngine(None, replace(cfg, bonnet=replace(cfg.bonnet, enabled=on)))
        results = [eng.run(frames[i], prev_bgr=frames[i - 1], K=seq.K) for i in range(1, len(frames))]
        shares[on] = [float((r.mask > 0)[bonnet].mean()) for r in results]
        flagged = ["ego_vehicle" in r.flags for r in results]
    assert np.median(shares[False]) > 0.8              # masked on most frames (the road screen may drop one)
    assert max(shares[True][4:]) < 0.05                # after the 4 evidence frames it is the ego vehicle
    assert flagged[-1] and not flagged[0]              # frames.jsonl says when it is left out
    assert EngineConfig().bonnet.enabled and DepthEngine(None, EngineConfig(threads=1)).history_frames >= 5
