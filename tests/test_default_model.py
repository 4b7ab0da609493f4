"""The default model shipped as package data: it verifies, runs from a plain `DepthEngine()`, and is
better than chance on a held-out generator sequence (seeds >= 10000 are never used in training)."""
from __future__ import annotations

import json

import pytest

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


def test_default_model_beats_the_picture_independent_prior_on_held_out_sequence() -> None:
    """Median-scaled Abs Rel on a held-out street, against the flat-road prior that looks at no pixel:
    an image-independent model (a row prior) cannot pass; the shipped model scores ~0.08 (README)."""
    from dimde_measure.evaluate import ground_plane_prior
    from dimde_measure.metrics import DepthScorer, MetricsConfig

    seq = generate(SynthConfig(height=192, width=640, frames=4, seed=10_007, scenario="mixed"))
    engine = DepthEngine(None, EngineConfig(iterations=None, threads=1))
    model, prior = DepthScorer(MetricsConfig()), DepthScorer(MetricsConfig())
    for i, frame in enumerate(seq.frames):
        res = engine.run(frame)
        model.add(res.depth, seq.depth[i])
        prior.add(ground_plane_prior(seq.K, *seq.depth[i].shape), seq.depth[i])
    ours = model.result()["scalings"]["median"]["all"]["frame_mean"]["abs_rel"]
    flat = prior.result()["scalings"]["median"]["all"]["frame_mean"]["abs_rel"]
    assert ours < 0.2 and ours < 0.5 * flat, (ours, flat)
