"""Training at other aspect ratios: a share of the steps at taller sizes, square pixels, K that follows."""
from __future__ import annotations

import collections
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from torch.utils.data import DataLoader  # noqa: E402

from dimde_infer import imaging  # noqa: E402
from dimde_infer.errors import DimdeError  # noqa: E402
from dimde_models.data import AspectConfig, AugmentConfig, DataConfig, TripletDataset, fit_frame, open_clips  # noqa: E402
from dimde_models.stream import StreamConfig, stream_seed  # noqa: E402
from dimde_models.trainer import TrainConfig, build_dataset, load_checkpoint, train  # noqa: E402
from dimde_models.config import ModelConfig  # noqa: E402
from dimde_synth import SynthConfig, training_config  # noqa: E402

pytestmark = pytest.mark.torch

H, W = 64, 192                  # the training size (3:1)
TALL = (96, 160)                # another aspect (5:3)
STREAM = StreamConfig(slots=8, synth=SynthConfig(frames=6, height=2 * H, width=2 * W))


def _video(path: Path, hw: tuple[int, int] = (180, 320), frames: int = 5) -> Path:
    """A 16:9 video of moving noise (mp4v), `frames` long."""
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (hw[0], hw[1] + 4 * frames, 3), dtype=np.uint8), (0, 0), 3)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (hw[1], hw[0]))
    for i in range(frames):
        out.write(np.ascontiguousarray(base[:, 4 * i:4 * i + hw[1]]))
    out.release()
    return path


def test_a_share_of_the_steps_trains_at_the_other_sizes_drawn_per_step() -> None:
    base = (H, W)
    assert {AspectConfig().size_at(1, s, base) for s in range(50)} == {base}
    assert {AspectConfig(sizes=(TALL,), share=0.0).size_at(1, s, base) for s in range(50)} == {base}
    assert {AspectConfig(sizes=(TALL,), share=1.0).size_at(1, s, base) for s in range(50)} == {TALL}
    mixed = AspectConfig(sizes=(TALL, (128, 128)), share=0.5)
    counts = collections.Counter(mixed.size_at(1, s, base) for s in range(2000))
    assert set(counts) == {base, TALL, (128, 128)} and abs(counts[base] - 1000) < 100
    assert [mixed.size_at(1, s, base) for s in range(30)] == [mixed.size_at(1, s, base) for s in range(30)]
    assert [mixed.size_at(1, s, base) for s in range(30)] != [mixed.size_at(2, s, base) for s in range(30)]


def test_bad_aspect_settings_are_one_line_errors() -> None:
    with pytest.raises(DimdeError, match="multiples of 32"):
        AspectConfig(sizes=((100, 160),), share=0.5)
    assert AspectConfig(sizes=((100, 160),), share=0.5, squash=True).sizes == ((100, 160),)
    with pytest.raises(DimdeError, match="positive"):
        AspectConfig(sizes=((0, 160),), share=0.5, squash=True)
    for bad in ({"squash": "false"}, {"squash": 1}, {"share": "0.5"}, {"share": None}, {"sizes": [[90.7, 160]]},
                {"sizes": [["96", "160"]]}, {"sizes": [[True, 160]]}):
        with pytest.raises(DimdeError, match="aspects"):
            TrainConfig.from_dict({"aspects": {"sizes": [[96, 160]], "share": 0.5, **bad}})
    with pytest.raises(DimdeError, match="pairs"):
        AspectConfig(sizes=(96,), share=0.5)
    with pytest.raises(DimdeError, match=r"share must be in \[0, 1\]"):
        AspectConfig(sizes=(TALL,), share=1.5)
    # a --config file's lists become (height, width) tuples
    cfg = TrainConfig.from_dict({"aspects": {"sizes": [[96, 160]], "share": 0.25}})
    assert cfg.aspects == AspectConfig(sizes=(TALL,), share=0.25)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


def test_a_step_at_another_size_serves_the_clips_and_the_stream_at_its_aspect(tmp_path: Path) -> None:
    video = _video(tmp_path / "wide.mp4")
    tc = TrainConfig(height=H, width=W, augment=AugmentConfig.off(), stream=STREAM,
                     aspects=AspectConfig(sizes=(TALL,), share=0.5))
    ds = build_dataset([video], tc)
    steps = {ds.size_at(s): s for s in range(40)}
    assert set(steps) == {(H, W), TALL}
    n_clip = len(ds.items)
    for size, step in steps.items():
        clip_item, streamed = ds[(1, step)], ds[(n_clip + 2, step)]
        for item in (clip_item, streamed):
            assert tuple(item["target"].shape) == (3, *size) and tuple(item["labels"].shape) == size
            k = item["K"].numpy()
            assert k[0, 0] == pytest.approx(k[1, 1], rel=0.02)                   # square pixels
            assert k[0, 2] == pytest.approx(size[1] / 2, abs=1) and k[1, 2] == pytest.approx(size[0] / 2, abs=1)
        # the video's frame, cropped to the step's aspect about its centre and resized: K follows the crop
        src = cv2.VideoCapture(str(video))
        for _ in range(3):                                                      # item 1 is frame 2
            ok, frame = src.read()
        box = open_clips(video, size)[0].crop
        y0, x0, h, w = box or (0, 0, *frame.shape[:2])
        assert w / h == pytest.approx(size[1] / size[0], rel=0.02)
        assert (x0 + w / 2, y0 + h / 2) == pytest.approx((frame.shape[1] / 2, frame.shape[0] / 2), abs=1)
        expect = fit_frame(frame, size, box)
        got = (clip_item["target"].numpy().transpose(1, 2, 0)[..., ::-1] * 255).round()
        assert np.abs(got - expect).mean() < 2.0
        # a streamed item is rendered at the step's aspect with the template's horizontal field of view
        seed = stream_seed(STREAM, tc.seed, step, 2)
        assert streamed["K"][0, 0] / size[1] == pytest.approx(training_config(seed, seed, STREAM.synth).fx_ratio)
        assert float(streamed["depth_gt"].gt(0).float().mean()) > 0.3
    # the flow and labels are cached per size: both sizes' are kept, each at its own size
    assert {key[1] for key in ds._motion} == {(H, W), TALL}
    # a batch of one step is one size, through a worker process too
    plan = [[(0, steps[TALL]), (n_clip + 1, steps[TALL])], [(0, steps[(H, W)]), (n_clip + 1, steps[(H, W)])]]
    tall, base = list(DataLoader(ds, batch_sampler=plan, num_workers=1))
    assert tuple(tall["target"].shape) == (2, 3, *TALL) and tuple(base["target"].shape) == (2, 3, H, W)


def test_a_squashed_step_serves_the_whole_wide_frame_at_the_training_size(tmp_path: Path) -> None:
    video = _video(tmp_path / "wide.mp4")                               # 16:9, 180x320
    wide = (135, 240)                                                   # 16:9, not a multiple of 32
    tc = TrainConfig(height=H, width=W, augment=AugmentConfig.off(), stream=STREAM,
                     aspects=AspectConfig(sizes=(wide,), share=1.0, squash=True))
    ds = build_dataset([video], tc)
    n_clip = len(ds.items)
    clip_item, streamed = ds[(1, 0)], ds[(n_clip + 2, 0)]
    squash = (W / H) / (wide[1] / wide[0])                              # fx / fy of the squashed view
    for item in (clip_item, streamed):
        assert tuple(item["target"].shape) == (3, H, W) and tuple(item["labels"].shape) == (H, W)
        assert tuple(item["depth_gt"].shape) == (1, H, W) and tuple(item["motion"].shape) == (3, H, W)
        k = item["K"].numpy()
        assert k[0, 0] / k[1, 1] == pytest.approx(squash, rel=0.02)   # the runtime's non-square pixels
        assert k[0, 2] == pytest.approx(W / 2, abs=1) and k[1, 2] == pytest.approx(H / 2, abs=1)
    # the whole frame (its aspect is the size's: no crop), close to the runtime's resize of it to the net
    src = cv2.VideoCapture(str(video))
    for _ in range(3):                                                  # item 1 is frame 2
        ok, frame = src.read()
    assert open_clips(video, wide)[0].crop is None
    got = (clip_item["target"].numpy().transpose(1, 2, 0)[..., ::-1] * 255).round()
    assert np.abs(got - imaging.resize(frame, (H, W))).mean() < 2.0
    # the flow (pixels) is the wide view's, scaled with the image: columns shrink by W / wide[1]
    flow_wide = ds.motion(1, ds.sized[wide][0], 1).flow
    fx = clip_item["motion"][0].numpy() * ds.cfg.flow_scale
    ref = cv2.resize(flow_wide[..., 0], (W, H), interpolation=cv2.INTER_LINEAR) * (W / wide[1])
    assert np.abs(flow_wide[..., 0]).max() > 1.0 and np.allclose(fx, ref, atol=1e-3)
    assert float(streamed["depth_gt"].gt(0).float().mean()) > 0.3
    # a squashed size below the training size would upsample, which the runtime never does: refused
    with pytest.raises(DimdeError, match="at least the training size"):
        build_dataset([video], replace(tc, aspects=AspectConfig(sizes=((90, 160),), share=1.0, squash=True)))


def test_the_clips_at_each_size_must_be_the_same_clips(tmp_path: Path) -> None:
    clips = open_clips(_video(tmp_path / "wide.mp4"), (H, W))
    cfg = DataConfig(height=H, width=W, stream=STREAM, aspects=AspectConfig(sizes=(TALL,), share=0.5))
    assert len(TripletDataset(clips, cfg, sized={TALL: open_clips(tmp_path / "wide.mp4", TALL)})) == 3 + 8
    for other in ({}, {TALL: []}, {TALL: clips + clips}):
        with pytest.raises(DimdeError, match="differ"):
            TripletDataset(clips, cfg, sized=other)


def test_a_run_trains_and_resumes_through_steps_at_other_sizes(tmp_path: Path) -> None:
    video = _video(tmp_path / "wide.mp4", frames=6)
    tc = TrainConfig(height=H, width=W, batch_size=2, lr=1e-3, log_every=1, ckpt_every=1000, num_threads=1,
                     seed=5, prior_steps=1, supervised_weight=0.5, real_fraction=0.5, stream=STREAM,
                     aspects=AspectConfig(sizes=(TALL,), share=0.5))
    sizes = [tc.aspects.size_at(tc.seed, s, (H, W)) for s in range(4)]
    assert TALL in sizes and (H, W) in sizes                         # the run crosses both sizes
    model_cfg = ModelConfig().replace(height=H, width=W)
    train([video], tmp_path / "straight", model_cfg, tc, steps=4, progress=False)
    train([video], tmp_path / "run", model_cfg, tc, steps=2, progress=False)
    train([video], tmp_path / "run", model_cfg, tc, steps=4, resume=True, progress=False)
    a = load_checkpoint(tmp_path / "straight" / "ckpt_last.pt")
    b = load_checkpoint(tmp_path / "run" / "ckpt_last.pt")
    assert a["step"] == 4 and a["train_config"]["aspects"] == {"sizes": [list(TALL)], "share": 0.5, "squash": False}
    for k in a["static_net"]:
        assert torch.allclose(a["static_net"][k].float(), b["static_net"][k].float(), atol=1e-5), k
    log = [json.loads(line) for line in (tmp_path / "straight" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 4 and all(np.isfinite(r["total"]) for r in log)
