"""Shared fixtures: a tiny random-weight bundle (exported through dimde_export) and a generator sequence."""
from __future__ import annotations

from pathlib import Path
from typing import Any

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
    # iterations=1: the exporter's end-to-end parity loop runs one IEBins step (keeps the fixture fast)
    export_bundle(ckpt_path, out_dir, ExportOptions(height=height, width=width, iterations=1))
    return out_dir


@pytest.fixture
def torch_single_thread():
    """One torch CPU thread and torch seed 0 for a test, restored afterwards (keeps 2-core CI fast)."""
    torch = pytest.importorskip("torch")
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 64x192 "cpu"-preset bundle from randomly initialised nets (read-only for tests: copy to tamper)."""
    return _export_random_bundle(tmp_path_factory.mktemp("bundle") / "tiny", TINY_H, TINY_W)


@pytest.fixture(scope="session")
def synth_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6-frame 200x60 generator sequence (video.mp4, frames/, gt.npz, meta.json) with moving objects."""
    from dimde_synth import SynthConfig, generate, write_sequence

    out = tmp_path_factory.mktemp("synth") / "seq"
    seq = generate(SynthConfig(height=SEQ_H, width=SEQ_W, frames=SEQ_FRAMES, seed=3, scenario="mixed",
                               n_objects=2))
    write_sequence(seq, out)
    return out


def _smooth_texture(rng: "np.random.Generator", h: int, w: int, blur: float) -> "np.ndarray":
    """Blurred random BGR texture stretched to 0..255: uint8 [h, w, 3]."""
    import cv2
    import numpy as np

    tex = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8).astype(np.float32), (0, 0), blur)
    return cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


@pytest.fixture(scope="session")
def moving_frames() -> list:
    """Still camera, textured background, a textured block moving 3 px/frame right: 5 BGR frames 64x192.

    Source size = the tiny bundle's net size, so net-size maps can be compared pixel for pixel; the
    motion mask finds the block as one object in every frame (checked in test_engine).
    """
    import numpy as np

    rng = np.random.default_rng(0)
    bg = _smooth_texture(rng, TINY_H, TINY_W, 2.0)
    block = _smooth_texture(rng, TINY_H // 2, TINY_W // 5, 2.0)
    frames = []
    for k in range(5):
        f = bg.copy()
        x0, y0 = TINY_W // 4 + 3 * k, TINY_H // 4
        f[y0:y0 + block.shape[0], x0:x0 + block.shape[1]] = block
        frames.append(f)
    return frames


def assert_one_line_error(result: Any, *needles: str) -> None:
    """Exit code 2, a single `error: ...` line on stderr that contains every needle, no traceback."""
    assert result.exit_code == 2, (result.exit_code, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    for n in needles:
        assert n in lines[0], lines[0]


def proc_result(proc: Any) -> Any:
    """A finished subprocess.run as the (exit_code, stderr, stdout) object assert_one_line_error takes."""
    return type("ProcResult", (), {"exit_code": proc.returncode, "stderr": proc.stderr, "stdout": proc.stdout})
