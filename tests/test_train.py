"""Data readers, the triplet dataset, a short training run, resume, Ctrl-C and the dimde-train command."""
from __future__ import annotations

import copy

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from dimde_cli.train import main as train_cli  # noqa: E402
from dimde_infer.errors import DimdeError, InputError  # noqa: E402
from dimde_synth import SynthConfig, generate, write_sequence  # noqa: E402
from dimde_models.config import ModelConfig  # noqa: E402
from dimde_models.data import (AugmentConfig, DataConfig, TripletDataset, open_clips,  # noqa: E402
                               read_folder, read_gt_sequence, read_kitti, read_video)
from dimde_models.trainer import (CHECKPOINT_FORMAT, TrainConfig, _Run, forward_losses, load_checkpoint,  # noqa: E402
                                  nets_from_checkpoint, predict_depth, train)

pytestmark = pytest.mark.torch

H, W = 64, 192


@pytest.fixture(autouse=True)
def _one_thread():
    """Other tests run beside these: one torch thread avoids oversubscribing the cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def gt_seq(tmp_path_factory) -> tuple[Path, object]:
    """A 64x192 generator sequence written to disk (frames/, gt.npz, video.mp4) and its arrays."""
    seq = generate(SynthConfig(height=H, width=W, frames=16, seed=2, scenario="mixed"))
    out = tmp_path_factory.mktemp("gt") / "seq"
    write_sequence(seq, out)
    return out, seq


def _frames(n: int, h: int = 40, w: int = 64) -> list[np.ndarray]:
    """n distinct BGR uint8 frames: frame i has value 10 * i + 5 in its blue channel."""
    out = []
    for i in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        f[..., 0] = 10 * i + 5
        f[..., 1] = np.arange(w, dtype=np.uint8)[None, :]
        out.append(f)
    return out


def test_folder_reader_natural_order_size_and_default_k(tmp_path):
    frames = _frames(11)
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"img{i}.png"), f)   # img10 sorts after img9
    clip = read_folder(tmp_path, size=(32, 96))
    assert clip.frames.shape == (11, 32, 96, 3) and clip.frames.dtype == np.uint8
    assert [int(round(clip.frame(i)[..., 0].mean())) for i in range(11)] == [10 * i + 5 for i in range(11)]
    # no intrinsics: square pixels at the default FOV; the 64x40 source is cropped (centred) to the 3:1
    # training aspect (64x21 from row 9), so no pixel is squashed
    assert clip.crop == (9, 0, 21, 64)
    fov = 2 * np.degrees(np.arctan(0.5 * 96 / clip.k[0, 0]))
    assert fov == pytest.approx(70.0, rel=1e-6)
    sy = 32 / 21
    assert clip.k[1, 1] == pytest.approx(clip.k[0, 0], rel=0.02)       # 21 -> 32 rows vs 64 -> 96 columns
    # pixel centres at integers: c -> (c + 0.5) s - 0.5 after the crop (centre row 19.5 of the source)
    assert clip.k[0, 2] == pytest.approx(47.5) and clip.k[1, 2] == pytest.approx((19.5 - 9 + 0.5) * sy - 0.5)
    clip = read_folder(tmp_path, size=(32, 96), intrinsics=(50.0, 60.0, 32.0, 20.0))
    np.testing.assert_allclose(clip.k, [[50 * 1.5, 0, 32.5 * 1.5 - 0.5], [0, 60 * sy, (20 - 9 + 0.5) * sy - 0.5],
                                        [0, 0, 1]])


def test_video_reader(tmp_path):
    path = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 40))
    for f in _frames(6):
        writer.write(f)
    writer.release()
    clip = read_video(path, size=(32, 64))
    assert clip.frames.shape == (6, 32, 64, 3)
    f = 32 / np.tan(np.radians(35.0))          # 70 degrees over 64 columns, square pixels
    np.testing.assert_allclose(clip.k, [[f, 0, 31.5], [0, f, 19.5 - 4], [0, 0, 1]])  # rows 4..35 kept
    assert abs(float(clip.frames[5][..., 0].mean()) - 55) < 4   # frames in order


def test_gt_sequence_reader_uses_frames_and_k(gt_seq):
    path, seq = gt_seq
    clip = read_gt_sequence(path, size=(32, 96))
    assert clip.frames.shape == (16, 32, 96, 3)
    expected = seq.K.copy()
    expected[0, 0] *= 0.5
    expected[1, 1] *= 0.5
    expected[:2, 2] = (expected[:2, 2] + 0.5) * 0.5 - 0.5
    np.testing.assert_allclose(clip.k, expected)
    full = open_clips(path)[0]
    np.testing.assert_array_equal(full.frames, seq.frames)


def _kitti(root: Path, calib: bool = True, frames: int = 4) -> Path:
    """A fake KITTI raw layout: root/2011_09_26/{calib_cam_to_cam.txt, 2011_09_26_drive_0001_sync/image_02/data}."""
    date = root / "2011_09_26"
    data = date / "2011_09_26_drive_0001_sync" / "image_02" / "data"
    data.mkdir(parents=True)
    for i, f in enumerate(_frames(frames, 50, 150)):
        cv2.imwrite(str(data / f"{i:010d}.png"), f)
    if calib:
        (date / "calib_cam_to_cam.txt").write_text(
            "calib_time: 09-Jan-2012 13:57:47\n"
            "S_rect_02: 1.500000e+02 5.000000e+01\n"
            "P_rect_02: 7.2e+01 0.0e+00 7.4e+01 4.4e+01 0.0e+00 7.1e+01 2.4e+01 2.1e-01 "
            "0.0e+00 0.0e+00 1.0e+00 2.7e-03\n")
    return date


def test_kitti_reader_k_from_p_rect_02(tmp_path):
    date = _kitti(tmp_path)
    for path in (tmp_path, date, date / "2011_09_26_drive_0001_sync"):
        clips = open_clips(path, size=(25, 75))
        assert len(clips) == 1 and clips[0].frames.shape == (4, 25, 75, 3)
        np.testing.assert_allclose(clips[0].k, [[36.0, 0, 74.5 / 2 - 0.5], [0, 35.5, 24.5 / 2 - 0.5], [0, 0, 1]])


@pytest.mark.parametrize("case", ["missing", "bad_video", "two_frames", "kitti_no_calib", "gt_no_k", "empty"])
def test_bad_data_raises_one_line_errors(tmp_path, case):
    if case == "missing":
        path = tmp_path / "nope"
    elif case == "bad_video":
        path = tmp_path / "broken.mp4"
        path.write_text("not a video")
    elif case == "two_frames":
        path = tmp_path / "frames"
        path.mkdir()
        for i, f in enumerate(_frames(2)):
            cv2.imwrite(str(path / f"{i}.png"), f)
    elif case == "kitti_no_calib":
        path = _kitti(tmp_path, calib=False)
    elif case == "gt_no_k":
        path = tmp_path / "seq"
        (path / "frames").mkdir(parents=True)
        for i, f in enumerate(_frames(3)):
            cv2.imwrite(str(path / "frames" / f"{i:06d}.png"), f)
        np.savez(path / "gt.npz", depth=np.zeros((3, 40, 64), np.float32))
    else:
        path = tmp_path / "empty"
        path.mkdir()
    with pytest.raises(InputError) as info:
        open_clips(path, size=(32, 64))
    assert "\n" not in str(info.value) and str(info.value)
    if case == "kitti_no_calib":
        assert "calib" in str(info.value)
    if case == "two_frames":
        assert "at least 3 frames" in str(info.value)
    if case == "gt_no_k":
        assert "intrinsics" in str(info.value)
    if case == "kitti_no_calib":
        with pytest.raises(InputError):
            read_kitti(path)


# ---------------------------------------------------------------- dataset


def test_dataset_samples_shapes_k_and_motion(gt_seq):
    path, seq = gt_seq
    clips = open_clips(path, size=(H, W))
    ds = TripletDataset(clips, DataConfig(height=H, width=W, augment=AugmentConfig.off()))
    assert len(ds) == 14
    s = ds[0]
    for name in ("prev", "target", "next", "prev_aug", "target_aug", "next_aug", "motion"):
        assert s[name].shape == (3, H, W) and s[name].dtype == torch.float32
    assert s["mask"].shape == (1, H, W) and s["labels"].shape == (H, W)
    np.testing.assert_allclose(s["K"].numpy(), seq.K, rtol=1e-6)
    np.testing.assert_allclose((s["K"] @ s["K_inv"]).numpy(), np.eye(3), atol=1e-5)
    rgb = cv2.cvtColor(seq.frames[1], cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    np.testing.assert_allclose(s["target"].numpy().transpose(1, 2, 0), rgb, atol=1e-6)
    assert torch.equal(s["target"], s["target_aug"])           # augmentation off
    # motion channels: the mask channel matches the labels, flow is finite and not all zero
    assert torch.equal(s["motion"][2], (s["labels"] > 0).float())
    assert torch.isfinite(s["motion"]).all() and float(s["motion"][:2].abs().max()) > 0
    assert any(float(ds[i]["mask"].sum()) > 0 for i in range(len(ds)))  # moving objects are found


def test_augmentation_flip_and_jitter(gt_seq):
    path, _ = gt_seq
    clips = open_clips(path, size=(H, W))
    plain = TripletDataset(clips, DataConfig(height=H, width=W, augment=AugmentConfig.off()))
    flip = TripletDataset(clips, DataConfig(height=H, width=W, augment=AugmentConfig(
        flip_prob=1.0, jitter_prob=0.0, crop_prob=0.0)))
    a, b = plain[3], flip[3]
    assert torch.equal(b["target"], a["target"].flip(-1))
    assert torch.allclose(b["motion"][0], -a["motion"][0].flip(-1))   # u negated
    assert torch.allclose(b["motion"][1], a["motion"][1].flip(-1))
    assert float(b["K"][0, 2]) == pytest.approx(W - 1 - float(a["K"][0, 2]))
    jitter = TripletDataset(clips, DataConfig(height=H, width=W, augment=AugmentConfig(
        flip_prob=0.0, jitter_prob=1.0, crop_prob=0.0)))
    c = jitter[(3, 7)]
    assert torch.equal(c["target"], a["target"])                  # losses see un-jittered frames
    assert not torch.allclose(c["target_aug"], a["target"], atol=1e-3)
    # one set of jitter parameters for the whole triplet: the same pixel change ratio in all three
    assert torch.equal(jitter[(3, 7)]["prev_aug"], c["prev_aug"])  # deterministic per key
    crop = TripletDataset(clips, DataConfig(height=H, width=W, augment=AugmentConfig(
        flip_prob=0.0, jitter_prob=0.0, crop_prob=1.0, max_rescale=1.5)))
    d = crop[(3, 1)]
    assert d["target"].shape == (3, H, W)
    assert float(d["K"][0, 0]) > float(a["K"][0, 0])              # zoomed in: larger focal length


def test_exposure_augmentation_clips_the_nets_inputs_only(gt_seq):
    """Exposure: the nets' inputs of a triplet share one gain and gamma (bright draws clip at white), the
    losses' frames are untouched, and a range below 1 is refused."""
    from dimde_models.data import exposure
    path, _ = gt_seq
    clips = open_clips(path, size=(H, W))
    plain = TripletDataset(clips, DataConfig(height=H, width=W, augment=AugmentConfig.off()))
    cfg = replace(AugmentConfig.off(), exposure_prob=1.0, max_exposure=3.0, max_gamma=1.0)
    ds = TripletDataset(clips, DataConfig(height=H, width=W, augment=cfg))
    a = plain[3]
    outs = [ds[(3, k)] for k in range(8)]
    assert all(torch.equal(o["target"], a["target"]) for o in outs)       # losses see the original
    for o in outs:                                                         # one gain for the triplet
        dark = [float((o[f"{n}_aug"] / a[n].clamp(min=1e-3))[a[n] < 0.2].median()) for n in ("prev", "target", "next")]
        assert dark[0] == pytest.approx(dark[1], rel=1e-3) and dark[0] == pytest.approx(dark[2], rel=1e-3)
    assert max(abs(np.log(float((o["target_aug"] / a["target"].clamp(min=1e-3))[a["target"] < 0.2].median())))
               for o in outs) > np.log(1.2)                                # the gain varies between draws
    white = max(float((o["target_aug"] >= 1.0).float().mean()) for o in outs)
    assert white > 5 * float((a["target"] >= 1.0).float().mean()) + 0.01  # bright draws saturate
    rng = np.random.default_rng(0)
    im = [np.full((4, 4, 3), 0.25, np.float32)]
    g = exposure(im, rng, replace(AugmentConfig.off(), exposure_prob=1.0, max_exposure=1.0, max_gamma=2.0))[0]
    assert 0.25 ** 2 - 1e-6 <= float(g[0, 0, 0]) <= 0.25 ** 0.5 + 1e-6   # gamma alone in its range
    state = rng.bit_generator.state
    assert exposure(im, rng, AugmentConfig.off())[0] is im[0]             # off: unchanged, and no draw
    assert rng.bit_generator.state == state
    with pytest.raises(InputError):
        AugmentConfig(max_exposure=0.5)


def test_stretch_augmentation_keeps_the_geometry(gt_seq):
    """A widened sample (non-square pixels, fx / fy > 1) still warps exactly with its own K: the previous
    frame warped with the true depth and pose matches the target; the square-pixel K does not."""
    from dimde_models.geometry import relative_pose, warp
    path, seq = gt_seq
    clips = open_clips(path, size=(H, W))
    plain = TripletDataset(clips, DataConfig(height=H, width=W, augment=AugmentConfig.off()))
    wide = TripletDataset(clips, DataConfig(height=H, width=W, augment=AugmentConfig(
        flip_prob=0.0, jitter_prob=0.0, crop_prob=0.0, stretch_prob=1.0, max_stretch=2.5)))
    index = 4
    c, t = wide.items[index]
    rel = relative_pose(torch.from_numpy(seq.poses[t])[None], torch.from_numpy(seq.poses[t - 1])[None]).float()
    errors = {}
    for name, ds in (("plain", plain), ("wide", wide)):
        s = ds[(index, 3)]
        depth = s["depth_gt"][None]
        static = (s["labels"] == 0)[None, None] & (depth > 0)
        for kname, k in (("own", s["K"]), ("square", plain[index]["K"])):
            warped, valid = warp(s["prev"][None], depth.clamp(min=1e-3), rel, k[None], torch.inverse(k)[None])
            keep = static & (valid > 0)
            errors[name, kname] = float((warped - s["target"][None]).abs().mean(1, keepdim=True)[keep].mean())
    k_wide = wide[(index, 3)]["K"]
    assert float(k_wide[0, 0] / k_wide[1, 1]) > 1.05                 # the pixels are no longer square
    assert float(k_wide[1, 1]) == pytest.approx(float(plain[index]["K"][1, 1]), rel=1e-6)
    assert errors["wide", "own"] < 1.5 * errors["plain", "own"] + 0.005
    assert errors["wide", "square"] > 2.0 * errors["wide", "own"]


# ---------------------------------------------------------------- training


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr
    return float(spearmanr(a, b).correlation)


def _within_rows(depth: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """Mean Spearman of depth vs GT inside each image row ([F, H, W]): zero for any prior that depends on
    the row alone (a flat-road prior ranks every pixel of the whole image well, rho 0.69 on this data)."""
    rhos = []
    for f in range(depth.shape[0]):
        for r in range(depth.shape[1]):
            v = valid[f, r]
            if v.sum() >= 16 and np.ptp(gt[f, r][v]) > 0:
                rhos.append(_spearman(depth[f, r][v], gt[f, r][v]))
    return float(np.nanmean(rhos))


def _evaluate(nets, model_cfg, train_cfg, gt_path, seq) -> tuple[float, float]:
    """(photometric loss on every triplet, un-augmented; within-row Spearman of static depth vs GT)."""
    from torch.utils.data import default_collate
    ds = TripletDataset(open_clips(gt_path, size=(H, W)), DataConfig(height=H, width=W, augment=AugmentConfig.off()))
    batch = default_collate([ds[i] for i in range(len(ds))])
    for net in nets.values():
        net.eval()
    with torch.no_grad():
        photo = float(forward_losses(nets, batch, model_cfg, train_cfg)["photo"])
        rgb = torch.from_numpy(seq.frames[..., ::-1].copy()).permute(0, 3, 1, 2).float() / 255
        depth = predict_depth(nets, model_cfg, rgb)[:, 0].numpy()
    valid = seq.depth > 0
    return photo, _within_rows(depth, seq.depth, valid)


def _cfg(**kw) -> TrainConfig:
    return TrainConfig(height=H, width=W, batch_size=2, lr=1e-3, log_every=5, ckpt_every=1000, **kw)


def test_short_training_lowers_photometric_loss_and_learns_depth(gt_seq, tmp_path):
    path, seq = gt_seq
    from dimde_models import build_models
    model_cfg = ModelConfig().replace(height=H, width=W)
    torch.manual_seed(_cfg().seed)  # train() seeds the same way: these are its initial weights
    photo0, rho0 = _evaluate(build_models(model_cfg), model_cfg, _cfg(), path, seq)
    result = train([path], tmp_path / "run", model_cfg, _cfg(), steps=80, progress=False)
    assert result.step == 80 and result.frames_per_s > 0
    ckpt = load_checkpoint(tmp_path / "run" / "ckpt_last.pt")
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["step"] == 80
    assert set(ckpt) >= {"config", "train_config", "static_net", "dynamic_net", "iebins_head", "pose_net",
                         "optimizer", "intrinsics_norm"}
    np.testing.assert_allclose(ckpt["intrinsics_norm"][0][0], seq.K[0, 0] / W, rtol=1e-6)
    # what it trained on: the path, the generator's scenario and seed, and the frame count
    src, totals = ckpt["data"]
    assert src["path"] == str(path) and src["generator"]["seed"] == seq.meta["seed"]
    assert src["generator"]["scenario"] == seq.meta["scenario"] and totals["frames"] == len(seq.frames)
    nets, cfg = nets_from_checkpoint(ckpt)
    photo1, rho1 = _evaluate(nets, cfg, _cfg(), path, seq)
    assert photo1 <= 0.7 * photo0, (photo0, photo1)
    # within-row ranking: initial weights -0.01, after 80 steps 0.54; any row-only prior scores none
    assert rho1 > rho0 + 0.2 and rho1 > 0.35, (rho0, rho1)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in log] == list(range(5, 81, 5))
    for key in ("photo", "smooth", "multiscale", "photo_dyn", "scale", "iebins", "total", "lr",
                "frames_per_s", "elapsed_s"):
        assert key in log[-1]
    assert any(e["photo_dyn"] > 0 for e in log)   # the dynamic net was trained on masked frames


def test_resume_continues_from_the_step(gt_seq, tmp_path):
    path, _ = gt_seq
    run = tmp_path / "run"
    model_cfg = ModelConfig().replace(height=H, width=W)
    straight = train([path], tmp_path / "straight", model_cfg, _cfg(), steps=4, progress=False)
    train([path], run, model_cfg, _cfg(), steps=2, progress=False)
    with pytest.raises(DimdeError, match="--resume"):
        train([path], run, model_cfg, _cfg(), steps=4, progress=False)
    resumed = train([path], run, model_cfg, _cfg(), steps=4, resume=True, progress=False)
    assert resumed.step == 4 and load_checkpoint(run / "ckpt_last.pt")["step"] == 4
    a = load_checkpoint(tmp_path / "straight" / "ckpt_last.pt")["static_net"]
    b = load_checkpoint(run / "ckpt_last.pt")["static_net"]
    # same data order, same RNG: the resumed run ends where the uninterrupted one does
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-5), k
    assert resumed.losses["total"] == pytest.approx(straight.losses["total"], rel=1e-4)
    log = [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()]
    assert log == [2, 4]


def test_ctrl_c_saves_a_checkpoint(gt_seq, tmp_path, monkeypatch):
    path, _ = gt_seq
    real_step = _Run.step
    calls = {"n": 0}

    def step_then_interrupt(self, batch, lr, prior=False):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_step(self, batch, lr, prior)

    monkeypatch.setattr(_Run, "step", step_then_interrupt)
    model_cfg = ModelConfig().replace(height=H, width=W)
    with pytest.raises(KeyboardInterrupt):
        train([path], tmp_path / "run", model_cfg, _cfg(), steps=10, progress=False)
    assert load_checkpoint(tmp_path / "run" / "ckpt_last.pt")["step"] == 2


def test_cli_errors_and_summary(tmp_path, gt_seq):
    runner = CliRunner()
    res = runner.invoke(train_cli, ["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and res.output.strip().startswith("error:") and "not found" in res.output
    assert len(res.output.strip().splitlines()) == 1
    res = runner.invoke(train_cli, ["--data", str(gt_seq[0]), "--out", str(tmp_path / "r"), "--size", "100x7"])
    assert res.exit_code == 2 and "32" in res.output
    res = runner.invoke(train_cli, ["--data", str(gt_seq[0]), "--out", str(tmp_path / "r"), "--resume"])
    assert res.exit_code == 2 and "--resume" in res.output
    res = runner.invoke(train_cli, ["--summary"])
    assert res.exit_code == 0 and "static_net" in res.output and "GFLOPs" in res.output
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"train": {"no_such_key": 1}}))
    res = runner.invoke(train_cli, ["--data", str(gt_seq[0]), "--out", str(tmp_path / "r"), "--config", str(cfg)])
    assert res.exit_code == 2 and "no_such_key" in res.output
    cfg.write_text(json.dumps({"model": {"bogus_width": 3}}))
    res = runner.invoke(train_cli, ["--data", str(gt_seq[0]), "--out", str(tmp_path / "r"), "--config", str(cfg)])
    assert res.exit_code == 2 and "bogus_width" in res.output


def test_cli_trains_and_resumes(tmp_path, gt_seq):
    runner = CliRunner()
    args = ["--data", str(gt_seq[0]), "--out", str(tmp_path / "r"), "--size", f"{W}x{H}", "--batch-size", "2",
            "--quiet"]
    res = runner.invoke(train_cli, args + ["--steps", "2"])
    assert res.exit_code == 0, res.output
    assert "step 2" in res.output
    res = runner.invoke(train_cli, args + ["--steps", "3", "--resume"])
    assert res.exit_code == 0 and "step 3" in res.output
    ckpt = load_checkpoint(tmp_path / "r" / "ckpt_last.pt")
    assert ckpt["step"] == 3 and ckpt["config"]["height"] == H and ckpt["train_config"]["batch_size"] == 2


def test_sigterm_becomes_keyboard_interrupt_so_the_run_saves() -> None:
    """A background run (SIGINT ignored by the shell) is stopped with kill: SIGTERM must reach the
    trainer's save-and-exit path, and the old handler comes back afterwards."""
    import os
    import signal

    from dimde_models.trainer import _stop_signals

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with _stop_signals():
            os.kill(os.getpid(), signal.SIGTERM)
            import time
            time.sleep(1.0)
    assert signal.getsignal(signal.SIGTERM) == before


def test_pose_net_runs_at_pose_scale() -> None:
    """TrainConfig.pose_scale: the pose net sees the pairs area-resized to that share of the size."""
    from dimde_models.trainer import predict_poses

    seen = []

    class Probe(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            seen.append(tuple(x.shape))
            return torch.zeros(x.shape[0], 6)

    t, s = torch.rand(2, 3, 96, 320), torch.rand(2, 3, 96, 320)
    full = predict_poses(Probe(), t, [s, s])
    half = predict_poses(Probe(), t, [s, s], scale=0.5)
    assert seen == [(4, 6, 96, 320), (4, 6, 48, 160)]
    assert len(full) == len(half) == 2 and half[0].shape == (2, 4, 4)


def test_presets_choose_the_pose_size_and_photometric_scales() -> None:
    """cpu: half-size pose net, photometric term at full resolution only; paper: both as the paper has them."""
    from dimde_models.trainer import TrainConfig

    cpu, paper = TrainConfig.preset("cpu"), TrainConfig.preset("paper")
    assert (cpu.pose_scale, cpu.loss.photo_scales) == (0.5, 1)
    assert (paper.pose_scale, paper.loss.photo_scales) == (1.0, 4)


def test_resume_refuses_a_checkpoint_trained_with_other_settings() -> None:
    """A checkpoint from before pose_scale / photo_scales existed trained at 1.0 / 4: resuming it with
    today's defaults would silently change the recipe."""
    from dimde_models.checkpoint import recipe_difference
    from dimde_models.trainer import TrainConfig

    legacy = TrainConfig.preset("cpu").to_dict()
    del legacy["pose_scale"]
    del legacy["loss"]["photo_scales"]
    assert recipe_difference(legacy, TrainConfig.preset("cpu").to_dict()) == \
        "loss.photo_scales: 4 (checkpoint) vs 1 (this run)"
    assert recipe_difference(legacy, TrainConfig.preset("cpu").replace(
        pose_scale=1.0, loss=TrainConfig().loss.__class__(photo_scales=4)).to_dict()) is None
    assert recipe_difference(TrainConfig().to_dict(), TrainConfig().replace(ckpt_every=7, num_workers=3).to_dict()) is None
    assert "lr: 0.0003" in recipe_difference(TrainConfig().to_dict(), TrainConfig().replace(lr=1e-3).to_dict())


def test_bf16_autocast_runs_the_nets_in_bf16_and_keeps_the_losses_in_float32(gt_seq, monkeypatch) -> None:
    """TrainConfig.amp: "bf16" autocasts the nets' convolutions (the losses see float32 outputs within
    bf16's precision of the fp32 ones); "auto" is off on CPU and on for CUDA."""
    from torch.utils.data import default_collate

    from dimde_models import build_models
    from dimde_models.precision import uses_bf16

    path, _ = gt_seq
    ds = TripletDataset(open_clips(path, size=(H, W)), DataConfig(height=H, width=W, augment=AugmentConfig.off()))
    batch = default_collate([ds[i] for i in range(2)])
    model_cfg = ModelConfig().replace(height=H, width=W)
    torch.manual_seed(0)
    nets = build_models(model_cfg)
    conv_dtypes: dict[str, list[torch.dtype]] = {"static_net": [], "iebins_head": []}
    handles = [m.register_forward_hook(lambda _m, _i, out, n=name: conv_dtypes[n].append(out.dtype))
               for name in conv_dtypes for m in nets[name].modules() if isinstance(m, torch.nn.Conv2d)]
    import dimde_models.trainer as trainer
    loss_autocast: list[bool] = []

    def total_loss(*args, **kwargs):
        loss_autocast.append(torch.is_autocast_enabled("cpu"))
        return real_total_loss(*args, **kwargs)

    real_total_loss = trainer.total_loss
    monkeypatch.setattr(trainer, "total_loss", total_loss)
    terms = {amp: forward_losses(nets, batch, model_cfg, _cfg(amp=amp)) for amp in ("off", "bf16")}
    for h in handles:
        h.remove()
    assert torch.float32 in conv_dtypes["static_net"] and torch.bfloat16 in conv_dtypes["static_net"]
    assert set(conv_dtypes["iebins_head"]) == {torch.float32}          # the head and its bins stay float32
    assert loss_autocast == [False, False]                              # the losses run outside autocast
    for name in ("photo", "total"):
        a, b = float(terms["off"][name].detach()), float(terms["bf16"][name].detach())
        assert terms["bf16"][name].dtype == torch.float32 and a != b and b == pytest.approx(a, rel=0.05), name
    assert not uses_bf16(_cfg(), "cpu") and uses_bf16(_cfg(), "cuda") and not uses_bf16(_cfg(amp="off"), "cuda")
    with pytest.raises(DimdeError, match="amp"):
        _cfg(amp="fp8")


def test_fused_adam_follows_plain_adam_on_channels_last_nets() -> None:
    """make_optimizer's fused Adam takes the same step as the plain one on the nets in their training
    layout (channels_last weights and gradients): it assumes a gradient laid out like its parameter. One
    step: after a few, Adam's normalised steps on near-zero gradients amplify the last-bit differences
    (about 2e-3 after 4 steps at lr 1e-3 between any two implementations that round differently)."""
    from dimde_models import build_models
    from dimde_models.config import ModelConfig
    from dimde_models.trainer import make_optimizer, to_layout
    torch.manual_seed(0)
    cfg = TrainConfig(height=64, width=96, lr=1e-3)
    nets = build_models(ModelConfig(height=64, width=96))
    to_layout(nets, cfg)
    net = nets["static_net"]
    twin = copy.deepcopy(net)
    fused = make_optimizer({"static_net": net}, cfg)
    plain = torch.optim.Adam(list(twin.parameters()), lr=cfg.lr, betas=(0.9, 0.999), foreach=False)
    x = torch.rand(2, 3, 64, 96).contiguous(memory_format=torch.channels_last)
    for model, opt in ((net, fused), (twin, plain)):
        opt.zero_grad()
        model(x)["disp"][0].mean().backward()
        opt.step()
    assert fused.param_groups[0]["fused"] is True
    for a, b in zip(net.parameters(), twin.parameters()):
        assert torch.allclose(a, b, atol=1e-6)
