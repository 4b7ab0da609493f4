"""The default model shipped as package data: it verifies, runs from a plain `DepthEngine()`, and is
better than chance on a held-out generator sequence (seeds >= 10000 are never used in training)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import spearmanr

from dimde_infer import DepthEngine, EngineConfig, load_bundle
from dimde_infer.bundle import default_bundle_path
from dimde_synth import SynthConfig, generate

pytestmark = pytest.mark.skipif(not (default_bundle_path() / "manifest.json").is_file(),
                                reason="no default bundle in dimde_infer/default_bundle")


def test_default_bundle_verifies_and_records_its_recipe() -> None:
    bundle = load_bundle(None)
    manifest = json.loads((bundle.path / "manifest.json").read_text())
    assert manifest["format"] == "dimde-bundle/1"
    assert manifest["training"], "the manifest must record the training config"
    total_mb = sum(p.stat().st_size for p in bundle.path.glob("*.onnx")) / 1e6
    assert total_mb < 15.0, f"default bundle is {total_mb:.1f} MB, budget 15 MB"
    gflops = sum(g["gflops"] for g in manifest["graphs"].values())
    assert gflops < 10.0


def test_default_model_depth_tracks_ground_truth_on_held_out_sequence() -> None:
    seq = generate(SynthConfig(height=192, width=640, frames=4, seed=10_007, scenario="static"))
    engine = DepthEngine(None, EngineConfig(iterations=None, threads=1))
    rhos = []
    for i, frame in enumerate(seq.frames):
        res = engine.run(frame)
        gt = seq.depth[i]
        valid = (gt > 0.1) & (gt < 80) & (res.depth > 0)
        if i == 0:
            continue  # frame 0 has no previous frame
        rhos.append(spearmanr(res.depth[valid], gt[valid]).correlation)
    # Rank correlation with ground truth: ~0.05 for freshly initialised nets (tests/test_train.py),
    # 0.79 measured for the shipped model here. Abs Rel is not asserted: the shipped model is
    # undertrained and saturates far regions (README), so its Abs Rel on this long street is > 1.
    assert np.mean(rhos) > 0.6, rhos
