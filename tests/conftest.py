"""Shared fixtures: a tiny random-weight bundle (exported through dimde_export) and a generator sequence."""
from __future__ import annotations

from pathlib import Path

import pytest

TINY_H, TINY_W = 64, 192
SEQ_H, SEQ_W, SEQ_FRAMES = 60, 200, 6
INTRINSICS_NORM = [[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]]


def _export_random_bundle(out_dir: Path, height: int, width: int, seed: int = 0) -> Path:
    """Random-weight "cpu"-preset nets -> checkpoint dict -> dimde_export.export_bundle -> bundle folder."""
    torch = pytest.importorskip("torch", reason="building a test bundle needs torch (the [train] extra)")
    from dimde_export import ExportOptions, export_bundle
    from dimde_models import ModelConfig, build_models

    torch.manual_seed(seed)
    cfg = ModelConfig.preset("cpu").replace(height=height, width=width)
    nets = build_models(cfg)
    ckpt = {"format": "dimde-checkpoint/1", "config": cfg.to_dict(), "train_config": {}, "step": 0,
            **{name: net.state_dict() for name, net in nets.items()},
            "optimizer": {}, "intrinsics_norm": INTRINSICS_NORM}
    ckpt_path = out_dir.parent / f"{out_dir.name}.ckpt"
    torch.save(ckpt, ckpt_path)
    export_bundle(ckpt_path, out_dir, ExportOptions(height=height, width=width))
    return out_dir


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 64x192 "cpu"-preset bundle from randomly initialised nets (read-only for tests: copy to tamper)."""
    return _export_random_bundle(tmp_path_factory.mktemp("bundle") / "tiny", TINY_H, TINY_W)


@pytest.fixture(scope="session")
def synth_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6-frame 200x60 generator sequence (video.mp4, frames/, gt.npz, meta.json) with moving objects."""
    from dimde_infer.synth import SynthConfig, generate, write_sequence

    out = tmp_path_factory.mktemp("synth") / "seq"
    seq = generate(SynthConfig(height=SEQ_H, width=SEQ_W, frames=SEQ_FRAMES, seed=3, scenario="mixed",
                               n_objects=2))
    write_sequence(seq, out)
    return out
