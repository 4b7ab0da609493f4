"""The torch IEBins twins equal the NumPy runtime arithmetic; the training loop follows the IEBins rule."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
cv2 = pytest.importorskip("cv2")

from dimde_infer import iebins as npb  # noqa: E402
from dimde_models import IEBinsStep, ModelConfig, StaticDepthNet  # noqa: E402
from dimde_models import iebins_head as tb  # noqa: E402

pytestmark = pytest.mark.torch

CFG = ModelConfig.preset("cpu")
BCFG = CFG.iebins_config()


@pytest.fixture(autouse=True)
def _one_thread(torch_single_thread):
    """One torch thread and seed 0 for every test here (tests/conftest.py)."""
    yield


def _rand_depth(rng: np.random.Generator, shape=(1, 1, 6, 9)) -> np.ndarray:
    """Depths spanning and exceeding [d_min, d_max] (log-uniform 0.03 .. 150 m)."""
    return np.exp(rng.uniform(np.log(0.03), np.log(150.0), size=shape)).astype(np.float32)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_twins_equal_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    bcfg = npb.IEBinsConfig(init_width_ratio=float(rng.uniform(0.3, 2.0)), kappa=float(rng.uniform(1, 4)),
                            min_width_ratio=float(rng.uniform(0.01, 0.1)))
    d0 = _rand_depth(rng)
    c_np, w_np = npb.initial_bins(d0, bcfg)
    c_t, w_t = tb.initial_bins(_t(d0), bcfg)
    np.testing.assert_allclose(c_t.numpy(), c_np, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(w_t.numpy(), w_np, rtol=1e-6, atol=1e-5)

    logits = rng.normal(scale=3.0, size=(1, bcfg.n_bins, 6, 9)).astype(np.float32)
    prob = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    d_np, s_np = npb.expectation(prob.astype(np.float32), c_np)
    d_t, s_t = tb.expectation(_t(prob.astype(np.float32)), _t(c_np))
    np.testing.assert_allclose(d_t.numpy(), d_np, atol=1e-5, rtol=1e-6)
    np.testing.assert_allclose(s_t.numpy(), s_np, atol=1e-5, rtol=1e-6)

    depth = _rand_depth(rng)
    sigma = (rng.uniform(0, 2, size=depth.shape) * depth).astype(np.float32)
    width = (rng.uniform(0.01, 1.5, size=depth.shape) * depth).astype(np.float32)
    c2_np, w2_np = npb.elastic_update(depth, sigma, width, bcfg)
    c2_t, w2_t = tb.elastic_update(_t(depth), _t(sigma), _t(width), bcfg)
    np.testing.assert_allclose(c2_t.numpy(), c2_np, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(w2_t.numpy(), w2_np, rtol=1e-6, atol=1e-5)
    # the ModelConfig form gives the same bins as its IEBinsConfig
    torch.testing.assert_close(tb.initial_bins(_t(d0), CFG)[0], tb.initial_bins(_t(d0), BCFG)[0])


def test_bins_stay_in_range_and_are_equal_width() -> None:
    rng = np.random.default_rng(5)
    c, w = tb.initial_bins(_t(_rand_depth(rng, (2, 1, 8, 8))), BCFG)
    assert c.min() >= BCFG.d_min and c.max() <= BCFG.d_max
    steps = c[:, 1:] - c[:, :-1]
    torch.testing.assert_close(steps, (w / BCFG.n_bins).expand_as(steps), rtol=1e-4, atol=1e-4)


def test_one_hot_gives_zero_sigma_and_its_centre() -> None:
    rng = np.random.default_rng(3)
    centres, _ = tb.initial_bins(_t(_rand_depth(rng, (1, 1, 4, 5))), BCFG)
    idx = torch.from_numpy(rng.integers(0, BCFG.n_bins, size=(1, 1, 4, 5)))
    prob = torch.zeros_like(centres).scatter_(1, idx, 1.0)
    depth, sigma = tb.expectation(prob, centres)
    torch.testing.assert_close(depth, torch.gather(centres, 1, idx))
    assert torch.count_nonzero(sigma) == 0
    # and a spread distribution does not
    _, sigma_u = tb.expectation(torch.full_like(centres, 1.0 / BCFG.n_bins), centres)
    assert (sigma_u > 0).all()


def test_widths_shrink_as_sigma_shrinks() -> None:
    depth = torch.full((1, 1, 1, 50), 10.0)
    width = torch.full_like(depth, 8.0)
    sigma = torch.linspace(3.0, 0.0, 50).reshape(1, 1, 1, 50)
    _, new_w = tb.elastic_update(depth, sigma, width, BCFG)
    w = new_w.flatten()
    assert (w[1:] <= w[:-1] + 1e-6).all()         # narrower as sigma falls
    assert (w <= 8.0 + 1e-6).all()                 # never wider than before
    assert w[0] == pytest.approx(8.0)              # large sigma keeps the width
    assert w[-1] == pytest.approx(BCFG.min_width_ratio * 10.0)  # floor r_min * D
    # repeated updates with a small sigma keep narrowing towards the floor
    c, w_t = tb.initial_bins(depth, BCFG)
    for _ in range(4):
        prev = w_t.clone()
        _, w_t = tb.elastic_update(depth, torch.full_like(depth, 0.5), w_t, BCFG)
        assert (w_t <= prev).all()
    assert float(w_t.max()) == pytest.approx(BCFG.kappa * 0.5)


def test_elastic_update_detaches_bins() -> None:
    depth = torch.full((1, 1, 2, 2), 5.0, requires_grad=True)
    sigma = torch.full((1, 1, 2, 2), 0.5, requires_grad=True)
    c, w = tb.elastic_update(depth, sigma, torch.full((1, 1, 2, 2), 4.0), BCFG)
    assert not c.requires_grad and not w.requires_grad


def _numpy_loop(step: IEBinsStep, context, hidden0, depth_lr, depth_full, T: int):
    """The runtime rule with dimde_infer.iebins around the step (what the engine does per frame)."""
    centres, width = npb.initial_bins(depth_lr.numpy(), BCFG)
    hidden = hidden0
    d = depth_lr.numpy()
    depths = []
    for _ in range(T):
        with torch.no_grad():
            out = step(context, hidden, _t(centres))
        hidden = out["hidden_out"]
        d, s = npb.expectation(out["prob"].numpy(), centres)
        depths.append(d)
        centres, width = npb.elastic_update(d, s, width, BCFG)
    H, W = depth_full.shape[-2:]
    ratio = cv2.resize((d / depth_lr.numpy())[0, 0], (W, H), interpolation=cv2.INTER_LINEAR)
    return depths, depth_full.numpy()[0, 0] * ratio


def _trained_like_step() -> IEBinsStep:
    step = IEBinsStep(CFG).eval()
    torch.nn.init.normal_(step.head.weight, std=0.2)
    return step


def test_run_iebins_matches_numpy_runtime_loop() -> None:
    net = StaticDepthNet(CFG.replace(height=64, width=192)).eval()
    step = _trained_like_step()
    with torch.no_grad():
        s = net(torch.randn(1, 3, 64, 192))
        out = tb.run_iebins(step, s["context"], s["hidden0"], s["depth_lr"], s["depth"], 4, CFG)
    ref_depths, ref_final = _numpy_loop(step, s["context"], s["hidden0"], s["depth_lr"], s["depth"], 4)
    assert len(out["depths"]) == len(out["sigmas"]) == len(out["probs"]) == len(out["centres"]) == 4
    for got, ref in zip(out["depths"], ref_depths):
        np.testing.assert_allclose(got.numpy(), ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out["depth"].numpy()[0, 0], ref_final, rtol=1e-4, atol=1e-5)
    assert tuple(out["depth"].shape) == (1, 1, 64, 192)
    # the refinement changed the depth (the check above is not trivial)
    assert not torch.allclose(out["depth"], s["depth"])


def test_run_iebins_t0_and_untrained_identity() -> None:
    ctx, hid = torch.rand(1, CFG.context_channels, 4, 6), torch.rand(1, CFG.hidden_channels, 4, 6)
    depth_full = torch.rand(1, 1, 32, 48) * 30 + 1
    depth_lr = torch.nn.functional.avg_pool2d(depth_full, 8)
    step = IEBinsStep(CFG).eval()
    out0 = tb.run_iebins(step, ctx, hid, depth_lr, depth_full, 0, CFG)
    assert out0["depth"] is depth_full and out0["depths"] == []
    # an untrained head gives uniform bins: D_1 = centre of the first range = D0, so the depth is kept
    with torch.no_grad():
        out1 = tb.run_iebins(step, ctx, hid, depth_lr, depth_full, 1, CFG)
    torch.testing.assert_close(out1["depths"][0], depth_lr, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out1["depth"], depth_full, rtol=1e-5, atol=1e-5)


def test_run_iebins_dsa_hook_moves_the_bins() -> None:
    ctx, hid = torch.rand(1, CFG.context_channels, 4, 6), torch.rand(1, CFG.hidden_channels, 4, 6)
    depth_lr = torch.rand(1, 1, 4, 6) * 10 + 2
    depth_full = torch.nn.functional.interpolate(depth_lr, scale_factor=8.0, mode="nearest")
    step = IEBinsStep(CFG).eval()
    calls: list[int] = []

    def dsa(d: torch.Tensor, t: int) -> torch.Tensor:
        calls.append(t)
        return d * 1.2

    with torch.no_grad():
        out = tb.run_iebins(step, ctx, hid, depth_lr, depth_full, 3, CFG, dsa_fn=dsa)
    assert calls == [0, 1, 2]
    torch.testing.assert_close(out["depths"][0], depth_lr * 1.2, rtol=1e-5, atol=1e-5)
    # step 2 searched a range centred on the re-aligned depth
    torch.testing.assert_close(out["centres"][1].mean(dim=1, keepdim=True), depth_lr * 1.2, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out["depth_lr_final"], out["depths"][-1])


def test_run_iebins_gradients() -> None:
    net = StaticDepthNet(CFG.replace(height=64, width=192))
    step = _trained_like_step().train()
    s = net(torch.randn(1, 3, 64, 192))
    out = tb.run_iebins(step, s["context"], s["hidden0"], s["depth_lr"], s["depth"], 3, CFG)
    assert all(not c.requires_grad for c in out["centres"])
    out["depth"].mean().backward()
    assert step.head.weight.grad is not None and step.head.weight.grad.abs().sum() > 0
    assert net.context_head.weight.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in step.parameters() if p.grad is not None)
