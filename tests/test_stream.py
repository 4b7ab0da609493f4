"""The streamed generator: fresh sequences rendered while training, identical to rendered files, resumable."""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from dimde_cli.train import main as train_cli  # noqa: E402
from dimde_infer.errors import DimdeError  # noqa: E402
from dimde_synth import TRAINING_SCENARIOS, SynthConfig, generate, render_frames, training_config, write_sequence  # noqa: E402
from dimde_models.data import AugmentConfig, DataConfig, TripletDataset, open_clips  # noqa: E402
from dimde_models.config import ModelConfig  # noqa: E402
from dimde_models.stream import StreamConfig, check_run, nominal_k, render_triplet, stream_seed  # noqa: E402
from dimde_models.plan import BatchPlan  # noqa: E402
from dimde_models.trainer import TrainConfig, load_checkpoint, train  # noqa: E402

pytestmark = pytest.mark.torch

H, W = 64, 192
STREAM = StreamConfig(slots=16, synth=SynthConfig(frames=8, height=2 * H, width=2 * W))
ROOT = Path(__file__).resolve().parents[1]


def _dataset(clips: list, stream: StreamConfig = STREAM, seed: int = 3) -> TripletDataset:
    """A dataset at H x W without augmentation over clips and the stream."""
    cfg = DataConfig(height=H, width=W, augment=AugmentConfig.off(), stream=stream)
    return TripletDataset(clips, cfg, seed=seed)


def test_render_frames_are_the_frames_of_the_whole_sequence() -> None:
    cfg = training_config(20011, 11, SynthConfig(height=H, width=W, frames=6))
    part, whole = render_frames(cfg, (2, 3, 4)), generate(cfg)
    assert np.array_equal(part.frames, whole.frames[2:5]) and np.array_equal(part.depth, whole.depth[2:5])
    assert np.array_equal(part.dynamic, whole.dynamic[2:5]) and np.allclose(part.poses, whole.poses[2:5])
    with pytest.raises(DimdeError, match="outside"):
        render_frames(cfg, (5, 6))


def test_render_script_cycles_the_training_scenarios() -> None:
    text = (ROOT / "scripts" / "render_training_set.sh").read_text()
    listed = re.search(r"SCENARIOS=\(([^)]*)\)", text).group(1).split()
    assert tuple(listed) == TRAINING_SCENARIOS


@pytest.mark.parametrize("extras", ["plain", "photos and parked cars"])
def test_a_streamed_item_equals_the_item_of_its_rendered_sequence(tmp_path: Path, extras: str) -> None:
    stream = STREAM
    if extras != "plain":
        photo = tmp_path / "photo.png"
        cv2.imwrite(str(photo), np.random.default_rng(2).integers(0, 255, (160, 200, 3), dtype=np.uint8))
        stream = dataclasses.replace(STREAM, synth=dataclasses.replace(STREAM.synth, photos=(str(photo),),
                                                                          parked_cars=1.0))
    ds = _dataset([], stream)
    step, slot = 7, 5
    seed = stream_seed(stream, 3, step, slot)
    streamed = ds[(slot, step)]
    # the same sequence written by the generator and read back as a training clip
    t = int(np.flatnonzero([np.array_equal(render_triplet(stream, seed).frames[1], f)
                            for f in generate(training_config(seed, seed, stream.synth)).frames])[0])
    write_sequence(generate(training_config(seed, seed, stream.synth)), tmp_path / "seq")
    rendered = _dataset(open_clips(tmp_path / "seq", (H, W)), StreamConfig())[(t - 1, step)]
    for name, value in streamed.items():
        if name != "index":
            assert torch.equal(value, rendered[name]), name
    assert float(streamed["depth_gt"].gt(0).float().mean()) > 0.3      # it carries the exact depth


def test_every_step_and_slot_renders_a_new_sequence_and_the_same_key_the_same_one() -> None:
    ds = _dataset([])
    seeds = {stream_seed(STREAM, 3, step, slot) for step in range(50) for slot in range(STREAM.slots)}
    assert len(seeds) == 50 * STREAM.slots
    assert stream_seed(STREAM, 4, 0, 0) not in seeds                 # another run seed, another stream
    a, b, again = ds[(2, 10)], ds[(2, 11)], ds[(2, 10)]
    assert not torch.equal(a["target"], b["target"])
    assert ds._motion == {}                                          # a streamed item's flow is never cached
    for name in a:
        assert torch.equal(a[name], again[name]), name
    # through a DataLoader worker process (the dataset pickles without its flow object)
    from torch.utils.data import DataLoader
    plan = [[(2, 10), (3, 10)]]
    (batch,) = list(DataLoader(ds, batch_sampler=plan, num_workers=1))
    assert torch.equal(batch["target"][0], a["target"]) and torch.equal(batch["motion"][0], a["motion"])


def test_stream_slots_are_ground_truth_items_the_plan_draws(tmp_path: Path) -> None:
    video = tmp_path / "clip"
    write_sequence(generate(training_config(20003, 3, SynthConfig(height=H, width=W, frames=6))), video)
    clip = open_clips(video, (H, W))[0]
    clip.depth = None                                               # a clip without GT: stands for real video
    ds = _dataset([clip])
    assert len(ds) == 4 + STREAM.slots and ds.gt_items == list(range(4, 4 + STREAM.slots))
    plan = BatchPlan(len(ds), 4, 0, 0, 3, ds.gt_items, prior_steps=0, real_fraction=0.5)
    for keys in plan:
        assert sum(k[0] >= 4 for k in keys) == 2                     # half of each batch streamed
    # the camera the run trains for: the median of the clip's and the stream's nominal camera (their mean here)
    np.testing.assert_allclose(ds.reference_k(), 0.5 * (clip.k + nominal_k((H, W))))
    np.testing.assert_allclose(_dataset([]).reference_k(), nominal_k((H, W)))   # not a random item's camera
    assert nominal_k((H, W))[0, 0] == pytest.approx(0.58 * W)
    # a batch never holds one slot twice (it would be an identical copy), whichever way it is drawn
    few = _dataset([clip], StreamConfig(slots=4, synth=STREAM.synth))
    for prior, real in ((8, 0.0), (0, 0.5), (0, 0.0)):
        plan = BatchPlan(len(few), 4, 0, 0, 8, few.gt_items, prior, real, len(few.items))
        for keys in plan:
            streamed = [k[0] for k in keys if k[0] >= 4]
            assert len(streamed) == len(set(streamed)), (prior, real, keys)
    with pytest.raises(DimdeError, match="batch size"):
        BatchPlan(len(few), 8, 0, 0, 1, few.gt_items, 1, 0.0, len(few.items))
    with pytest.raises(DimdeError, match="slots"):
        StreamConfig(slots=-1)
    with pytest.raises(DimdeError, match="integer"):
        StreamConfig(slots=1.5)
    with pytest.raises(DimdeError, match="frames"):
        StreamConfig(synth=SynthConfig(frames=2))
    with pytest.raises(DimdeError, match="seed span"):
        stream_seed(StreamConfig(slots=10 ** 6), 0, 10 ** 4, 0)


def test_cli_trains_on_the_stream_alone_and_records_it(tmp_path: Path) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"train": {"stream": {"synth": {"frames": 6, "height": 2 * H, "width": 2 * W}},
                                         "prior_steps": 1}}))                   # then a self-supervised step
    args = ["--out", str(tmp_path / "r"), "--size", f"{W}x{H}", "--batch-size", "2", "--quiet",
            "--config", str(cfg), "--threads", "1"]
    res = CliRunner().invoke(train_cli, args + ["--steps", "2"])
    assert res.exit_code == 2 and "--stream-synth" in res.output        # no data and no stream
    res = CliRunner().invoke(train_cli, args + ["--steps", "2", "--stream-synth", "64"])
    assert res.exit_code == 0, res.output
    ckpt = load_checkpoint(tmp_path / "r" / "ckpt_last.pt")
    assert ckpt["step"] == 2 and ckpt["train_config"]["stream"]["slots"] == 64
    assert ckpt["train_config"]["amp"] == "off"                         # "auto" recorded as what ran (CPU)
    log = [json.loads(line) for line in (tmp_path / "r" / "log.jsonl").read_text().splitlines()]
    assert log and "photo" in log[-1]                                   # the self-supervised step ran
    stream = [d for d in ckpt["data"] if "stream" in d]
    assert len(stream) == 1 and stream[0]["stream"]["slots"] == 64
    assert ckpt["data"][-2]["triplets"] == 0                             # no clip items, only slots


def test_train_bench_times_the_parts_and_counts_the_streamed_share(tmp_path: Path) -> None:
    from dimde_cli.bench import main as bench_main

    out = tmp_path / "t.json"
    args = ["--train", "--phase", "mixed", "--size", "128x64", "--batch", "2", "--steps", "2", "--warmup", "0",
            "--threads", "1", "--stream-synth", "3000", "--json", str(out)]
    res = CliRunner().invoke(bench_main, args[:-1] + [str(tmp_path)])          # a folder: refused first
    assert res.exit_code == 2 and "is a folder" in res.output and len(res.output.strip().splitlines()) == 1
    res = CliRunner().invoke(bench_main, args)
    assert res.exit_code == 0, res.output
    train = json.loads(out.read_text())["train"]
    assert train["stream_slots"] == 3000 and train["streamed_share"] > 0.9      # 30 rendered items beside
    assert train["samples_per_s"] == pytest.approx(2 * 2 / (2 * train["step_ms"] / 1e3), rel=1e-6)
    parts = train["ms_per_step"]
    assert all(parts[p] > 0 for p in ("data", "static", "pose", "losses", "backward", "optimiser")), parts
    assert sum(parts.values()) <= train["step_ms"] * 1.01
    assert 0 < train["peak_share"] < 2 and "% streamed" in res.output


def test_a_resumed_streamed_run_ends_where_the_straight_one_does(tmp_path: Path) -> None:
    stream = StreamConfig(slots=32, synth=SynthConfig(frames=6, height=2 * H, width=2 * W))
    tc = TrainConfig(height=H, width=W, batch_size=2, lr=1e-3, log_every=1, ckpt_every=1000, num_threads=1,
                     prior_steps=1, stream=stream)
    model_cfg = ModelConfig().replace(height=H, width=W)
    train([], tmp_path / "straight", model_cfg, tc, steps=3, progress=False)
    train([], tmp_path / "run", model_cfg, tc, steps=2, progress=False)
    train([], tmp_path / "run", model_cfg, tc, steps=3, resume=True, progress=False)
    a = load_checkpoint(tmp_path / "straight" / "ckpt_last.pt")["static_net"]
    b = load_checkpoint(tmp_path / "run" / "ckpt_last.pt")["static_net"]
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-5), k
    with pytest.raises(DimdeError, match="seed span"):                  # refused before the first step
        train([], tmp_path / "long", model_cfg, tc.streaming(10 ** 5), steps=20_000, progress=False)
    assert not (tmp_path / "long").exists()                              # no folder left behind
    with pytest.raises(DimdeError, match="batch size"):
        train([], tmp_path / "small", model_cfg, tc.streaming(1), steps=2, progress=False, nproc=2)
    assert not (tmp_path / "small").exists()
    with pytest.raises(DimdeError, match="stream.slots: 32 .* or --stream-synth 32$"):   # another recipe
        train([], tmp_path / "run", model_cfg, tc.streaming(64), steps=4, resume=True, progress=False)


def test_bad_photo_sources_are_refused_before_a_run(tmp_path: Path) -> None:
    """train.stream.synth.photos: a missing source is refused by check_run (before any folder or rank), and a
    string where the config wants a list is one line, not a tuple of characters."""
    stream = dataclasses.replace(STREAM, synth=dataclasses.replace(STREAM.synth, photos=(str(tmp_path / "missing"),)))
    with pytest.raises(DimdeError, match="photo texture source"):
        check_run(stream, 8, 10)
    with pytest.raises(DimdeError, match="expected a list"):
        TrainConfig.from_dict({"stream": {"synth": {"photos": "one/path"}}})


def test_train_bench_nproc_shares_each_batch_between_ranks(tmp_path: Path) -> None:
    """dimde-bench --train --nproc 2: each rank runs half of every batch (the ranks' FLOPs add up to one
    process's), samples/s counts the whole batch, and the JSON says how it ran."""
    from dimde_cli.bench import main as bench_main

    runs = {}
    for n in (1, 2):
        out = tmp_path / f"t{n}.json"
        res = CliRunner().invoke(bench_main, ["--train", "--phase", "prior", "--size", "96x32", "--batch", "2",
                                              "--steps", "1", "--warmup", "0", "--threads", "1", "--nproc", str(n),
                                              "--json", str(out)])
        assert res.exit_code == 0, res.output
        runs[n] = json.loads(out.read_text())["train"]
    assert runs[2]["nproc"] == 2 and runs[1]["nproc"] == 1 and "2 x 1 threads" in res.output
    assert runs[2]["flops_per_step"] == pytest.approx(runs[1]["flops_per_step"], rel=0.05)
    assert runs[2]["samples_per_s"] == pytest.approx(2 / (runs[2]["step_ms"] / 1e3), rel=1e-6)
    res = CliRunner().invoke(bench_main, ["--train", "--batch", "3", "--nproc", "2"])
    assert res.exit_code == 2 and "divide the batch size" in res.output


def test_the_reference_camera_is_the_clips_median_not_the_first_clips(tmp_path: Path) -> None:
    """A run's recorded camera (the runtime's focal fit shows every camera at it) does not depend on the
    order of --data: a random-camera sequence listed first had set it to its own narrow lens."""
    import dataclasses
    video = tmp_path / "clip"
    write_sequence(generate(training_config(20003, 3, SynthConfig(height=H, width=W, frames=6))), video)
    base = open_clips(video, (H, W))[0]
    clips = []
    for f in (3.0, 1.0, 1.2):                       # focal lengths as multiples of the clip's
        k = base.k.copy()
        k[0, 0] *= f
        k[1, 1] *= f
        clips.append(dataclasses.replace(base, k=k))
    for order in (clips, clips[::-1], clips[1:] + clips[:1]):
        ref = _dataset(order, StreamConfig(slots=0)).reference_k()
        assert ref[0, 0] == pytest.approx(1.2 * base.k[0, 0]) and ref[1, 1] == pytest.approx(1.2 * base.k[1, 1])
