"""Nets of the training side: shapes, depth range, export-friendliness, ONNX parity, config, summary."""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from torch import nn  # noqa: E402

from dimde_infer.errors import DimdeError  # noqa: E402
from dimde_infer.iebins import IEBinsConfig  # noqa: E402
from dimde_models import (DynamicDepthNet, ExportAdapter, IEBinsStep, MobileEncoder, ModelConfig,  # noqa: E402
                          PoseNet, ResNetEncoder, StaticDepthNet, build_models, disp_to_depth,
                          load_encoder_weights, pose_to_matrix)
from dimde_models.summary import count_macs, format_summary, summarize  # noqa: E402

pytestmark = pytest.mark.torch

SIZES = [(96, 320), (64, 192)]


@pytest.fixture(autouse=True)
def _one_thread(torch_single_thread):
    """One torch thread and seed 0 for every test here (tests/conftest.py)."""
    yield


def _centres(cfg: ModelConfig, b: int, h: int, w: int) -> torch.Tensor:
    """Random increasing bin centres [b, N, h, w] in metres."""
    start = torch.rand(b, 1, h, w) * 20 + 0.5
    width = torch.rand(b, 1, h, w) * 5 + 0.1
    k = (torch.arange(cfg.n_bins, dtype=torch.float32) + 0.5).reshape(1, -1, 1, 1)
    return start + k * width / cfg.n_bins


@pytest.mark.parametrize("preset", ["cpu", "paper"])
@pytest.mark.parametrize("size", SIZES)
def test_output_shapes_and_ranges(preset: str, size: tuple[int, int]) -> None:
    cfg = ModelConfig.preset(preset)
    H, W = size
    r = cfg.iebins_stride
    h, w = H // r, W // r
    nets = build_models(cfg)
    assert set(nets) == {"static_net", "dynamic_net", "iebins_head", "pose_net"}
    for net in nets.values():
        net.eval()
    image = torch.randn(2, 3, H, W)
    with torch.no_grad():
        s = nets["static_net"](image)
        assert [tuple(d.shape) for d in s["disp"]] == [(2, 1, H >> k, W >> k) for k in range(4)]
        assert tuple(s["depth"].shape) == (2, 1, H, W)
        assert tuple(s["depth_lr"].shape) == (2, 1, h, w)
        assert tuple(s["context"].shape) == (2, cfg.context_channels, h, w)
        assert tuple(s["hidden0"].shape) == (2, cfg.hidden_channels, h, w)
        assert s["context"].min() >= 0 and s["hidden0"].abs().max() <= 1
        for d in s["disp"]:
            assert d.min() >= 0 and d.max() <= 1
        assert s["depth"].min() >= cfg.d_min * (1 - 1e-6) and s["depth"].max() <= cfg.d_max * (1 + 1e-6)
        # depth_lr is the area mean of depth over r x r blocks
        blocks = s["depth"].reshape(2, 1, h, r, w, r).mean(dim=(3, 5))
        torch.testing.assert_close(s["depth_lr"], blocks, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(s["depth"], disp_to_depth(s["disp"][0], cfg.d_min, cfg.d_max))

        d = nets["dynamic_net"](image, torch.randn(2, 3, H, W))
        assert [tuple(x.shape) for x in d["disp"]] == [(2, 1, H >> k, W >> k) for k in range(4)]
        assert tuple(d["depth"].shape) == (2, 1, H, W)
        assert d["depth"].min() >= cfg.d_min * (1 - 1e-6) and d["depth"].max() <= cfg.d_max * (1 + 1e-6)

        centres = _centres(cfg, 2, h, w)
        st = nets["iebins_head"](s["context"], s["hidden0"], centres)
        assert tuple(st["prob"].shape) == (2, cfg.n_bins, h, w)
        torch.testing.assert_close(st["prob"].sum(dim=1), torch.ones(2, h, w))
        assert tuple(st["depth"].shape) == (2, 1, h, w) and tuple(st["sigma"].shape) == (2, 1, h, w)
        assert tuple(st["hidden_out"].shape) == (2, cfg.hidden_channels, h, w)
        assert (st["depth"] >= centres[:, :1] - 1e-4).all() and (st["depth"] <= centres[:, -1:] + 1e-4).all()

        pose = nets["pose_net"](torch.randn(2, 6, H, W))
        assert tuple(pose.shape) == (2, 6)


def test_dynamic_net_uses_motion_channels() -> None:
    cfg = ModelConfig.preset("cpu")
    net = DynamicDepthNet(cfg).eval()
    image = torch.randn(1, 3, 64, 192)
    with torch.no_grad():
        a = net(image, torch.zeros(1, 3, 64, 192))["depth"]
        b = net(image, torch.randn(1, 3, 64, 192))["depth"]
    assert not torch.allclose(a, b)


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_no_reflection_padding_or_grid_sample(preset: str) -> None:
    for name, net in build_models(ModelConfig.preset(preset)).items():
        for mod_name, m in net.named_modules():
            kind = type(m).__name__.lower()
            assert "reflection" not in kind and "gridsample" not in kind, f"{name}.{mod_name}: {kind}"
            if isinstance(m, nn.Conv2d):
                assert m.padding_mode in ("zeros", "replicate"), f"{name}.{mod_name}: {m.padding_mode}"


def test_encoders_pyramid() -> None:
    x = torch.randn(1, 3, 64, 96)
    for enc in (ResNetEncoder(3, 1.0), ResNetEncoder(3, 0.5), MobileEncoder(3, 1.0), MobileEncoder(3, 0.5)):
        feats = enc.eval()(x)
        assert [tuple(f.shape) for f in feats] == [(1, c, 64 >> (k + 1), 96 >> (k + 1))
                                                  for k, c in enumerate(enc.channels)]
    assert ResNetEncoder(3, 1.0).channels == (64, 64, 128, 256, 512)
    assert MobileEncoder(3, 1.0).channels == (16, 24, 32, 96, 320)
    assert sum(p.numel() for p in MobileEncoder(3, 0.5).parameters()) < \
        sum(p.numel() for p in MobileEncoder(3, 1.0).parameters())


def test_load_encoder_weights(tmp_path) -> None:
    src, dst = MobileEncoder(3, 0.5), MobileEncoder(3, 0.5)
    path = tmp_path / "enc.pt"
    state = src.state_dict()
    state["classifier.1.weight"] = torch.zeros(10, 4)  # classifier keys are ignored
    torch.save(state, path)
    assert load_encoder_weights(dst, path) == len(src.state_dict())
    for k, v in src.state_dict().items():
        assert torch.equal(v, dst.state_dict()[k])
    # a 3-plane stem tiles onto two stacked frames (6 planes), halved
    six = ResNetEncoder(6, 0.5)
    three = ResNetEncoder(3, 0.5)
    torch.save(three.state_dict(), tmp_path / "r.pt")
    load_encoder_weights(six, tmp_path / "r.pt")
    w3, w6 = three.conv1.weight, six.conv1.weight
    torch.testing.assert_close(w6, torch.cat([w3, w3], dim=1) / 2)
    with pytest.raises(DimdeError, match="do not fit"):
        load_encoder_weights(MobileEncoder(3, 1.0), tmp_path / "r.pt")
    with pytest.raises(DimdeError, match="shape"):
        load_encoder_weights(MobileEncoder(3, 1.0), path)
    with pytest.raises(DimdeError, match="not found"):
        load_encoder_weights(dst, tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DimdeError, match="cannot read"):
        load_encoder_weights(dst, tmp_path / "junk.pt")


def test_disp_to_depth_endpoints() -> None:
    d = disp_to_depth(torch.tensor([0.0, 1.0, 0.5]), 0.1, 100.0)
    torch.testing.assert_close(d[:2], torch.tensor([100.0, 0.1]))
    assert abs(float(d[2]) - 1.0 / (0.01 + 0.5 * (10 - 0.01))) < 1e-6


def test_pose_to_matrix_rodrigues() -> None:
    from scipy.spatial.transform import Rotation

    aa = torch.randn(5, 3, dtype=torch.float64)
    aa[0] = 0.0
    aa[1] = 1e-6
    t = torch.randn(5, 3, dtype=torch.float64)
    m = pose_to_matrix(aa, t)
    ref = Rotation.from_rotvec(aa.numpy()).as_matrix()
    np.testing.assert_allclose(m[:, :3, :3].numpy(), ref, atol=1e-10)
    np.testing.assert_allclose(m[:, :3, 3].numpy(), t.numpy(), atol=1e-12)
    np.testing.assert_allclose(m[:, 3].numpy(), np.tile([0, 0, 0, 1.0], (5, 1)))
    inv = pose_to_matrix(aa, t, invert=True)
    np.testing.assert_allclose((m @ inv).numpy(), np.tile(np.eye(4), (5, 1, 1)), atol=1e-10)
    aa.requires_grad_(True)
    pose_to_matrix(aa, t).sum().backward()
    assert torch.isfinite(aa.grad).all()


def test_pose_net_small_initial_motion() -> None:
    pose = PoseNet(ModelConfig.preset("cpu")).eval()(torch.randn(1, 6, 64, 96))
    assert pose.abs().max() < 1.0


def test_config_roundtrip_and_errors() -> None:
    cfg = ModelConfig.preset("paper")
    d = json.loads(json.dumps(cfg.to_dict()))
    d["some_future_key"] = 3
    assert ModelConfig.from_dict(d) == cfg
    # a checkpoint from before the pose scales were fields: Monodepth2's 0.01 for both, not the new default
    del d["pose_rotation_scale"], d["pose_translation_scale"]
    old = ModelConfig.from_dict(d)
    assert old.pose_rotation_scale == old.pose_translation_scale == 0.01 != cfg.pose_translation_scale
    assert ModelConfig.preset("cpu") == ModelConfig()
    assert cfg.iebins_config() == IEBinsConfig(n_bins=16, d_min=0.1, d_max=100.0, init_width_ratio=1.0,
                                               kappa=cfg.kappa, min_width_ratio=cfg.min_width_ratio)
    assert cfg.iebins_stride == 4 and cfg.hidden_channels == 128 and cfg.encoder == "resnet18"
    with pytest.raises(DimdeError, match="preset"):
        ModelConfig.preset("huge")
    with pytest.raises(DimdeError, match="encoder"):
        ModelConfig(encoder="vgg")
    with pytest.raises(DimdeError, match="multiples of 32"):
        ModelConfig(height=100)
    with pytest.raises(DimdeError, match="iebins_stride"):
        ModelConfig(iebins_stride=16)
    with pytest.raises(DimdeError, match="model config"):
        ModelConfig.from_dict({"height": "tall"})


def _calibrate_bn(net: nn.Module, inputs: tuple) -> None:
    """Set BatchNorm statistics from one batch (as after training), so that features do not vanish
    in eval mode and export-time BN folding is exercised."""
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = 1.0
    net.train()
    with torch.no_grad():
        net(*inputs)
    net.eval()


def _export_and_compare(net: nn.Module, inputs: tuple, second: tuple, path) -> None:
    """Export with dynamic batch / spatial axes; ONNX output equals torch at two sizes."""
    net.eval()
    names_in, names_out = list(net.input_names), list(net.output_names)
    axes = {n: {0: "batch", 2: "height", 3: "width"} for n in names_in}
    axes.update({n: {0: "batch"} for n in names_out})
    torch.onnx.export(ExportAdapter(net), inputs, str(path), opset_version=17, dynamo=False,
                      input_names=names_in, output_names=names_out, dynamic_axes=axes)
    import onnx

    model = onnx.load(str(path))
    for node in model.graph.node:
        assert node.op_type != "GridSample"
        if node.op_type == "Pad":
            modes = [a.s for a in node.attribute if a.name == "mode"]
            assert modes in ([], [b"constant"], [b"edge"]), modes
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    assert [o.name for o in sess.get_outputs()] == names_out
    assert not net.training, "export must leave the net in eval mode"
    for xs in (inputs, second):
        with torch.no_grad():
            ref = net.forward_export(*xs)
        got = sess.run(None, {n: x.numpy() for n, x in zip(names_in, xs)})
        for name, a, b in zip(names_out, got, ref):
            np.testing.assert_allclose(a, b.numpy(), rtol=1e-4, atol=1e-5, err_msg=name)


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_onnx_export_parity(preset: str, tmp_path) -> None:
    cfg = ModelConfig.preset(preset)
    r = cfg.iebins_stride
    nets = build_models(cfg)
    img = lambda b, h, w: torch.randn(b, 3, h, w)  # noqa: E731
    _calibrate_bn(nets["static_net"], (img(2, 64, 96),))
    _calibrate_bn(nets["dynamic_net"], (img(2, 64, 96), img(2, 64, 96)))
    _calibrate_bn(nets["pose_net"], (torch.randn(2, 6, 64, 96),))
    _export_and_compare(nets["static_net"], (img(1, 64, 96),), (img(2, 96, 128),), tmp_path / "s.onnx")
    _export_and_compare(nets["dynamic_net"], (img(1, 64, 96), img(1, 64, 96)),
                        (img(2, 96, 128), img(2, 96, 128)), tmp_path / "d.onnx")
    step = nets["iebins_head"]
    nn.init.normal_(step.head.weight, std=0.1)  # a non-uniform distribution

    def step_inputs(b: int, h: int, w: int) -> tuple:
        return (torch.rand(b, cfg.context_channels, h, w), torch.rand(b, cfg.hidden_channels, h, w) * 2 - 1,
                _centres(cfg, b, h, w))

    _export_and_compare(step, step_inputs(1, 64 // r, 96 // r), step_inputs(2, 96 // r, 128 // r),
                        tmp_path / "i.onnx")
    _export_and_compare(nets["pose_net"], (torch.randn(1, 6, 64, 96),), (torch.randn(2, 6, 96, 128),),
                        tmp_path / "p.onnx")


def test_count_macs_by_hand() -> None:
    conv = nn.Conv2d(4, 8, 3, padding=1)
    assert count_macs(conv, torch.zeros(1, 4, 10, 12)) == 8 * 10 * 12 * 4 * 9
    dw = nn.Conv2d(8, 8, 3, padding=1, groups=8)
    assert count_macs(dw, torch.zeros(1, 8, 10, 12)) == 8 * 10 * 12 * 9
    assert count_macs(nn.Linear(5, 7), torch.zeros(3, 5)) == 3 * 5 * 7


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_summary(preset: str) -> None:
    cfg = ModelConfig.preset(preset)
    rows = summarize(cfg, height=64, width=192)
    by = {r["net"]: r for r in rows}
    nets = build_models(cfg)
    for row_name, net_name in (("static_net", "static_net"), ("dynamic_net", "dynamic_net"),
                               ("iebins_step", "iebins_head"), ("pose_net", "pose_net")):
        assert by[row_name]["params"] == sum(p.numel() for p in nets[net_name].parameters())
        assert by[row_name]["gflops"] > 0
        assert by[row_name]["gflops"] == pytest.approx(2 * by[row_name]["gmacs"])
    t = cfg.default_iterations
    assert by[f"iebins_x{t}"]["gmacs"] == pytest.approx(t * by["iebins_step"]["gmacs"])
    assert by["runtime_total"]["gmacs"] == pytest.approx(
        by["static_net"]["gmacs"] + by["dynamic_net"]["gmacs"] + t * by["iebins_step"]["gmacs"])
    # FLOPs scale with the pixel count
    big = {r["net"]: r for r in summarize(cfg, height=128, width=384)}
    assert big["static_net"]["gmacs"] == pytest.approx(4 * by["static_net"]["gmacs"], rel=0.02)
    text = format_summary(rows)
    assert "static_net" in text and "iebins_step" in text and "GFLOPs" in text


def test_cpu_preset_budget() -> None:
    rows = {r["net"]: r for r in summarize(ModelConfig.preset("cpu"), height=192, width=640)}
    assert rows["runtime_total"]["gflops"] < 10.0
    weights = sum(rows[n]["weights_mb_fp32"] for n in ("static_net", "dynamic_net", "iebins_step", "pose_net"))
    assert weights < 15.0
