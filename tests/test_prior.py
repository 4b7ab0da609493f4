"""The learned prior: SILog terms, the batch plan's phases, the prior step, weights-only checkpoints, --init."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dimde_infer.errors import DimdeError  # noqa: E402
from dimde_synth import SynthConfig, write_sequence  # noqa: E402
from dimde_models.config import ModelConfig  # noqa: E402
from dimde_models.losses import LossConfig, silog, supervised_terms  # noqa: E402
from dimde_models.plan import BatchPlan  # noqa: E402
from dimde_models.trainer import (TrainConfig, build_dataset, forward_losses, load_checkpoint,  # noqa: E402
                                  train)

pytestmark = pytest.mark.torch


def test_silog_is_zero_on_truth_and_scale_invariant_at_lambda_one() -> None:
    gt = torch.rand(2, 1, 8, 8) * 20 + 1
    valid = torch.ones_like(gt, dtype=torch.bool)
    assert float(silog(gt, gt, valid, 0.85)) == pytest.approx(0.0, abs=1e-3)
    assert float(silog(gt * 3.0, gt, valid, 1.0)) == pytest.approx(0.0, abs=1e-3)
    assert float(silog(gt * 3.0, gt, valid, 0.0)) == pytest.approx(np.log(3.0), rel=1e-4)
    noisy = gt * torch.exp(0.3 * torch.randn_like(gt))
    assert float(silog(noisy, gt, valid, 0.85)) > 0.1


def test_object_weight_makes_the_objects_error_count_more() -> None:
    """sup_object_weight: unit weights are the unweighted loss; weight on the object pixels raises the loss
    of a prediction wrong only there and lowers that of one wrong only off them."""
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(2, 1, 12, 16, generator=g) * 20 + 1
    valid = torch.ones_like(gt, dtype=torch.bool)
    mask = torch.zeros_like(gt)
    mask[:, :, 4:8, 5:11] = 1.0                          # a moving object
    noise = torch.exp(0.3 * torch.randn(gt.shape, generator=g))
    wrong_obj = torch.where(mask > 0, gt * noise, gt)
    wrong_bg = torch.where(mask > 0, gt, gt * noise)
    assert float(silog(wrong_obj, gt, valid, 0.85, torch.ones_like(gt))) == pytest.approx(
        float(silog(wrong_obj, gt, valid, 0.85)), rel=1e-5)

    def static(pred: torch.Tensor, weight: float) -> float:
        return float(supervised_terms([pred], [], None, gt, mask, LossConfig(sup_object_weight=weight))["sup_static"])

    assert static(wrong_obj, 4.0) > 1.3 * static(wrong_obj, 1.0)
    assert static(wrong_bg, 4.0) < static(wrong_bg, 1.0)

    def stage(pred: torch.Tensor, weight: float) -> float:      # the IEBins stages get the same weights
        cfg = LossConfig(sup_object_weight=weight)
        return float(supervised_terms([gt], [pred], None, gt, mask, cfg)["sup_iebins"])

    assert stage(wrong_obj, 4.0) > 1.3 * stage(wrong_obj, 1.0)
    with pytest.raises(DimdeError, match="sup_object_weight"):
        LossConfig(sup_object_weight=-1.0)


def test_supervised_terms_skip_images_without_gt_and_fill_the_sky() -> None:
    pred = torch.full((2, 1, 8, 8), 10.0, requires_grad=True)
    gt = torch.zeros(2, 1, 8, 8)
    gt[0, :, 4:] = 10.0                                  # image 0: ground truth below, sky (0) above
    cfg = LossConfig(sky_depth=80.0)
    out = supervised_terms([pred], [], None, gt, torch.zeros_like(gt), cfg)
    assert float(out["sup_static"]) > 0.5                # the sky rows at 80 m disagree with 10 m
    no_sky = supervised_terms([pred], [], None, gt, torch.zeros_like(gt), LossConfig(sky_depth=0.0))
    assert float(no_sky["sup_static"]) == pytest.approx(0.0, abs=1e-3)
    out["sup"].backward()
    assert pred.grad[1].abs().sum() == 0                 # image 1 has no GT: no gradient


def test_supervised_terms_of_a_mixed_batch_equal_those_of_its_gt_items() -> None:
    """Items without GT are dropped before the terms are computed: same values and gradients as the
    GT items alone (static scales, IEBins stages, the dynamic net on its mask)."""
    g = torch.Generator().manual_seed(0)
    b, h, w = 4, 12, 16
    gt = torch.rand(b, 1, h, w, generator=g) * 30 + 1
    gt[1] = 0.0                                          # real-clip items: no GT
    gt[3] = 0.0
    gt[0, :, :3] = 0.0                                   # sky rows
    mask = (torch.rand(b, 1, h, w, generator=g) > 0.5).float()
    leaves = [(torch.rand(b, 1, h, w, generator=g) * 20 + 1).requires_grad_() for _ in range(4)]
    cfg = LossConfig(sky_depth=80.0)
    full = supervised_terms(leaves[:2], [leaves[2]], leaves[3], gt, mask, cfg)
    full["sup"].backward()
    keep = torch.tensor([0, 2])
    sub_leaves = [x.detach()[keep].clone().requires_grad_() for x in leaves]
    sub = supervised_terms(sub_leaves[:2], [sub_leaves[2]], sub_leaves[3], gt[keep], mask[keep], cfg)
    sub["sup"].backward()
    for key in ("sup_static", "sup_iebins", "sup_dyn", "sup"):
        assert float(full[key]) == pytest.approx(float(sub[key]), rel=1e-6) and float(full[key]) > 0
    for x, y in zip(leaves, sub_leaves):
        assert torch.allclose(x.grad[keep], y.grad, atol=1e-7)
        assert float(x.grad[1].abs().sum() + x.grad[3].abs().sum()) == 0.0
    none = supervised_terms(leaves[:2], [leaves[2]], leaves[3], torch.zeros_like(gt), mask, cfg)
    assert float(none["sup"]) == 0.0 and none["sup"].requires_grad


def test_batch_plan_prior_draws_gt_items_then_mixes_real() -> None:
    gt_items = list(range(0, 40))
    plan = BatchPlan(60, 8, seed=1, start=0, stop=20, gt_items=gt_items, prior_steps=5, real_fraction=0.5)
    for step in range(5):
        assert plan.is_prior(step) and all(i < 40 for i, _ in plan.batch(step))
    later = [i for i, _ in plan.batch(7)]
    assert not plan.is_prior(7) and sum(i >= 40 for i in later) == 4
    assert plan.batch(7) == BatchPlan(60, 8, 1, 0, 20, gt_items, 5, 0.5).batch(7)   # deterministic


@pytest.fixture(scope="module")
def tiny_gt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("prior") / "seq"
    write_sequence(SynthConfig(height=64, width=192, frames=5, seed=3, scenario="vehicle"), out)
    return out


def test_prior_step_trains_depth_without_the_pose_net(tiny_gt: Path) -> None:
    tc = TrainConfig(height=32, width=96, batch_size=2, iebins_steps=2)
    mc = ModelConfig().replace(height=32, width=96)
    ds = build_dataset([tiny_gt], tc, mc.flow_scale)
    assert ds.gt_items == list(range(len(ds)))
    item = ds[0]
    assert item["depth_gt"].shape == (1, 32, 96) and float(item["depth_gt"].max()) > 1.0
    from torch.utils.data import default_collate

    from dimde_models import build_models
    nets = build_models(mc)
    batch = default_collate([ds[0], ds[1]])
    terms = forward_losses(nets, batch, mc, tc, prior=True)
    assert "photo" not in terms and float(terms["total"]) == pytest.approx(float(terms["sup"]))
    terms["total"].backward()
    assert all(p.grad is None for p in nets["pose_net"].parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in nets["static_net"].parameters())
    assert any(p.grad is not None for p in nets["iebins_head"].parameters())


class _Evil:
    """Unpickling this runs code (the fault a weights_only loader must refuse)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (os.mkdir, (self.marker,))


def test_checkpoint_with_code_is_refused_and_nothing_runs(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pt"
    torch.save({"format": "dimde-checkpoint/1", "config": {}, "x": _Evil(str(marker))}, path)
    with pytest.raises(DimdeError, match="objects other than tensors"):
        load_checkpoint(path)
    assert not marker.exists()


def test_init_starts_from_a_checkpoint(tiny_gt: Path, tmp_path: Path) -> None:
    tc = TrainConfig(height=32, width=96, batch_size=2, iebins_steps=1, prior_steps=2, ckpt_every=10)
    first = train([tiny_gt], tmp_path / "a", None, tc, steps=2, progress=False)
    ck = load_checkpoint(first.checkpoint)
    second = train([tiny_gt], tmp_path / "b", None, tc, steps=0, progress=False, init=first.checkpoint)
    ck2 = load_checkpoint(second.checkpoint)
    for name in ("static_net", "iebins_head"):
        for k, v in ck[name].items():
            assert torch.equal(v, ck2[name][k])
    with pytest.raises(DimdeError, match="--init"):
        train([tiny_gt], tmp_path / "c", None, tc, steps=1, progress=False, init=first.checkpoint, resume=True)


@pytest.mark.slow
def test_two_gloo_processes_match_one_process_on_the_same_global_batch(tiny_gt: Path, tmp_path: Path) -> None:
    from torch.utils.data import default_collate

    from dimde_models import build_models
    from dimde_models.trainer import seed_everything, to_layout

    tc = TrainConfig(height=32, width=96, batch_size=4, iebins_steps=1, prior_steps=3, ckpt_every=10,
                     num_threads=1, train_dynamic=False, grad_clip=None)
    two = train([tiny_gt], tmp_path / "two", None, tc, steps=1, progress=False, nproc=2)
    ck2 = load_checkpoint(two.checkpoint)
    log = [json.loads(x) for x in (tmp_path / "two" / "log.jsonl").read_text().splitlines()]
    assert ck2["world_size"] == 2 and ck2["step"] == 1 and log[-1]["world_size"] == 2
    # one process doing what the two ranks do: the same global batch, each rank's half through the nets
    # (batch-norm statistics per half, as per rank), the gradients averaged, one Adam step
    seed_everything(tc.seed)
    mc = ModelConfig().replace(height=32, width=96)
    ds = build_dataset([tiny_gt], tc, mc.flow_scale)
    nets = build_models(mc)
    to_layout(nets, tc)                                     # the ranks' memory layout (channels_last)
    params = [p for n, net in nets.items() if n != "dynamic_net" for p in net.parameters()]
    opt = torch.optim.Adam(params, lr=tc.lr)
    keys = BatchPlan(len(ds), 4, tc.seed, 0, 1, ds.gt_items, 3, 0.0).batch(0)
    total = 0.0
    for net in nets.values():
        net.train()
    for half in (keys[0::2], keys[1::2]):
        terms = forward_losses(nets, default_collate([ds[k] for k in half]), mc, tc, prior=True)
        (terms["total"] / 2).backward()
        total += float(terms["total"]) / 2
    opt.step()
    assert log[-1]["total"] == pytest.approx(total, rel=1e-4)     # the log holds the global batch's loss
    # weights (batch-norm running stats stay per rank). Adam's first step is lr * sign(g) where g is near 0,
    # so float rounding of the all-reduce may flip a few: all within 2 lr, 98 % within 1e-5
    diffs = torch.cat([(ck2[name][k] - v.detach()).abs().flatten() for name in ("static_net", "iebins_head")
                       for k, v in nets[name].named_parameters()])
    assert float(diffs.max()) <= 2 * tc.lr + 1e-6 and float((diffs > 1e-5).float().mean()) < 0.02


def test_slim_checkpoint_is_weights_only_and_starts_a_run(tiny_gt: Path, tmp_path: Path) -> None:
    from dimde_models.checkpoint import read_checkpoint, write_slim

    tc = TrainConfig(height=32, width=96, batch_size=2, iebins_steps=1, prior_steps=1, ckpt_every=10)
    full = train([tiny_gt], tmp_path / "a", None, tc, steps=1, progress=False).checkpoint
    size = write_slim(full, tmp_path / "slim.pt")
    assert size < 0.6 * full.stat().st_size
    raw = torch.load(tmp_path / "slim.pt", weights_only=True)
    assert "optimizer" not in raw and raw["weights_dtype"] == "float16"
    assert all(v.dtype == torch.float16 for v in raw["static_net"].values() if v.is_floating_point())
    back, orig = read_checkpoint(tmp_path / "slim.pt"), read_checkpoint(full)
    for k, v in orig["static_net"].items():
        if v.is_floating_point():
            assert back["static_net"][k].dtype == torch.float32
            torch.testing.assert_close(back["static_net"][k], v, rtol=2e-3, atol=1e-4)
    res = train([tiny_gt], tmp_path / "b", None, tc, steps=1, progress=False, init=tmp_path / "slim.pt")
    assert res.step == 1


def test_weight_average_of_snapshots(tiny_gt: Path, tmp_path: Path) -> None:
    from dimde_models.checkpoint import average, read_checkpoint, write_average

    tc = TrainConfig(height=32, width=96, batch_size=2, iebins_steps=1, prior_steps=4, ckpt_every=10,
                     snapshot_every=1)
    b = train([tiny_gt], tmp_path / "a", None, tc, steps=3, progress=False).checkpoint
    snaps = sorted((tmp_path / "a").glob("snap_*.pt"))
    assert [p.name for p in snaps] == ["snap_000001.pt", "snap_000002.pt", "snap_000003.pt"]
    shutil.copy(snaps[0], tmp_path / "s1.pt")
    ca, cb = read_checkpoint(tmp_path / "s1.pt"), read_checkpoint(b)
    avg = average([tmp_path / "s1.pt", b])
    assert avg["averaged_steps"] == [1, 3] and avg["step"] == 3
    moved = 0
    for k, v in cb["static_net"].items():
        if v.is_floating_point():
            torch.testing.assert_close(avg["static_net"][k], (ca["static_net"][k] + v) / 2)
            moved += int(not torch.equal(ca["static_net"][k], v))
        else:
            assert torch.equal(avg["static_net"][k], v)          # BN step counts: the last snapshot's
    assert moved > 0                                              # the two snapshots differ
    write_average([tmp_path / "s1.pt", b], tmp_path / "avg.pt")
    back = read_checkpoint(tmp_path / "avg.pt")
    assert back["averaged_steps"] == [1, 3] and "optimizer" not in back
    with pytest.raises(DimdeError, match="at least two"):
        average([b])
    # checkpoints recording different training cameras do not average into one that records either
    other = read_checkpoint(b)
    other["intrinsics_norm"] = [[2 * v for v in row] for row in other["intrinsics_norm"][:2]] + [[0.0, 0.0, 1.0]]
    torch.save(other, tmp_path / "other.pt")
    with pytest.raises(DimdeError, match="different cameras"):
        average([tmp_path / "s1.pt", tmp_path / "other.pt"])
    other.pop("intrinsics_norm")                     # one recording no camera: refused too, not skipped
    torch.save(other, tmp_path / "other.pt")
    with pytest.raises(DimdeError, match="different cameras"):
        average([tmp_path / "s1.pt", tmp_path / "other.pt"])


def test_a_time_budget_stops_training_with_a_checkpoint(tiny_gt: Path, tmp_path: Path) -> None:
    tc = TrainConfig(height=32, width=96, batch_size=2, iebins_steps=1, prior_steps=100, ckpt_every=1000,
                     max_minutes=1e-6)
    res = train([tiny_gt], tmp_path / "t", None, tc, steps=100, progress=False)
    assert res.step == 1 and load_checkpoint(res.checkpoint)["step"] == 1


def _bucket_rank(out: str, bucket_bytes: int) -> None:
    """A rank of the bucket test: gradients rank + 1 x a fixed tensor per parameter (some channels_last,
    one unused), averaged in buckets of bucket_bytes; rank 0 saves the results."""
    import torch.distributed as dist

    from dimde_models import distributed as dd

    info = dd.from_env("cpu")
    dd.BUCKET_BYTES = bucket_bytes
    gen = torch.Generator().manual_seed(0)
    params = [torch.nn.Parameter(torch.zeros(s)) for s in ((3, 4, 5, 6), (7,), (2, 8, 3, 3), (11, 13))]
    base = [torch.randn(p.shape, generator=gen) for p in params]
    for i, (p, b) in enumerate(zip(params, base)):
        if i < 3:
            p.grad = (b * (info.rank + 1)).contiguous(memory_format=torch.channels_last) if b.dim() == 4 \
                else b * (info.rank + 1)
    dd.average_gradients(params, info)          # the last parameter has no gradient: it counts as zero
    if info.main:
        torch.save({"grads": [p.grad for p in params], "base": base}, out)
    dist.barrier()


def test_gradients_are_averaged_in_buckets(tmp_path: Path) -> None:
    """average_gradients over 2 gloo ranks, one bucket and a bucket per tensor: every gradient is the
    ranks' mean (1.5 x the base here), a channels_last one keeps its layout, a missing one becomes 0."""
    from dimde_models.distributed import spawn

    for bucket in (2 ** 30, 1):
        out = tmp_path / f"g{bucket}.pt"
        spawn(_bucket_rank, 2, str(out), bucket)
        res = torch.load(out, weights_only=True)
        for i, (g, b) in enumerate(zip(res["grads"], res["base"])):
            torch.testing.assert_close(g, 1.5 * b if i < 3 else torch.zeros_like(b))
        assert res["grads"][0].is_contiguous(memory_format=torch.channels_last)
