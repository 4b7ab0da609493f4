"""Bundle loader: manifest parsing, format version, sha256 integrity, sessions (no torch needed)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

import dimde_infer.bundle as bundle_mod
from dimde_infer.bundle import (FORMAT_VERSION, GRAPH_IO, DepthRange, GraphInfo, IEBinsInfo, InputSize,
                                Manifest, Normalize, TensorSpec, create_sessions, load_bundle,
                                load_manifest, resolve_providers, sha256_file, tensorrt_options,
                                verify_bundle)
from dimde_infer.errors import BundleError

H, W, R, CC, CH, N = 32, 64, 8, 4, 3, 16


def _vi(name: str, shape: list[int]) -> onnx.ValueInfoProto:
    """float32 value info."""
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def _static_graph() -> onnx.ModelProto:
    """image -> disp (sigmoid of channel mean), depth, depth_lr (r x r area mean), context, hidden0."""
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["m"], axes=[1], keepdims=1),
        helper.make_node("Sigmoid", ["m"], ["disp"]),
        helper.make_node("Reciprocal", ["disp"], ["depth"]),
        helper.make_node("AveragePool", ["depth"], ["depth_lr"], kernel_shape=[R, R], strides=[R, R]),
        helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[R, R], strides=[R, R]),
        helper.make_node("Concat", ["pooled", "depth_lr"], ["context"], axis=1),
        helper.make_node("Identity", ["pooled"], ["hidden0"]),
    ]
    g = helper.make_graph(nodes, "static_net", [_vi("image", [1, 3, H, W])],
                          [_vi("disp", [1, 1, H, W]), _vi("depth", [1, 1, H, W]), _vi("depth_lr", [1, 1, H // R, W // R]),
                           _vi("context", [1, CC, H // R, W // R]), _vi("hidden0", [1, CH, H // R, W // R])])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])


def _dynamic_graph() -> onnx.ModelProto:
    """(image, motion) -> disp, depth."""
    nodes = [helper.make_node("Add", ["image", "motion"], ["s"]),
             helper.make_node("ReduceMean", ["s"], ["m"], axes=[1], keepdims=1),
             helper.make_node("Sigmoid", ["m"], ["disp"]),
             helper.make_node("Reciprocal", ["disp"], ["depth"])]
    g = helper.make_graph(nodes, "dynamic_net", [_vi("image", [1, 3, H, W]), _vi("motion", [1, 3, H, W])],
                          [_vi("disp", [1, 1, H, W]), _vi("depth", [1, 1, H, W])])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])


def _step_graph() -> onnx.ModelProto:
    """(context, hidden, centres) -> prob (softmax of -centres), depth = sum C P, sigma, hidden_out."""
    h, w = H // R, W // R
    nodes = [helper.make_node("Neg", ["centres"], ["nc"]),
             helper.make_node("Softmax", ["nc"], ["prob"], axis=1),
             helper.make_node("Mul", ["prob", "centres"], ["pc"]),
             helper.make_node("ReduceSum", ["pc", "ax"], ["depth"], keepdims=1),
             helper.make_node("Sub", ["centres", "depth"], ["dc"]),
             helper.make_node("Mul", ["dc", "dc"], ["dc2"]),
             helper.make_node("Mul", ["prob", "dc2"], ["pv"]),
             helper.make_node("ReduceSum", ["pv", "ax"], ["var"], keepdims=1),
             helper.make_node("Sqrt", ["var"], ["sigma"]),
             helper.make_node("Tanh", ["hidden"], ["hidden_out"])]
    g = helper.make_graph(nodes, "iebins_step",
                          [_vi("context", [1, CC, h, w]), _vi("hidden", [1, CH, h, w]), _vi("centres", [1, N, h, w])],
                          [_vi("prob", [1, N, h, w]), _vi("depth", [1, 1, h, w]), _vi("sigma", [1, 1, h, w]),
                           _vi("hidden_out", [1, CH, h, w])],
                          initializer=[helper.make_tensor("ax", TensorProto.INT64, [1], [1])])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])


def _specs(model: onnx.ModelProto) -> tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]:
    """Tensor specs of a model's inputs and outputs."""
    def conv(vs):
        return tuple(TensorSpec(v.name, tuple(d.dim_value for d in v.type.tensor_type.shape.dim)) for v in vs)
    return conv(model.graph.input), conv(model.graph.output)


def make_bundle(folder: Path) -> Path:
    """Write a small valid bundle (three toy graphs with the contract's names + manifest)."""
    folder.mkdir(parents=True, exist_ok=True)
    graphs = {}
    for name, model in (("static_net", _static_graph()), ("dynamic_net", _dynamic_graph()),
                        ("iebins_step", _step_graph())):
        onnx.checker.check_model(model)
        onnx.save(model, folder / f"{name}.onnx")
        ins, outs = _specs(model)
        graphs[name] = GraphInfo(file=f"{name}.onnx", sha256=sha256_file(folder / f"{name}.onnx"),
                                 inputs=ins, outputs=outs, size_bytes=(folder / f"{name}.onnx").stat().st_size)
    manifest = Manifest(
        format=FORMAT_VERSION, name="toy", input_size=InputSize(H, W), dynamic_size=False,
        normalize=Normalize((0.45,) * 3, (0.225,) * 3), depth_range=DepthRange(0.5, 80.0),
        iebins=IEBinsInfo(n_bins=N, default_iterations=4, kappa=2.5, init_width_ratio=0.8,
                          min_width_ratio=0.03, stride=R, context_channels=CC, hidden_channels=CH),
        flow_scale=10.0, intrinsics_norm=((0.58, 0, 0.5), (0, 1.92, 0.5), (0, 0, 1)), opset=13,
        precision={k: "fp32" for k in graphs}, graphs=graphs, training={"config": {"encoder": "mobile"}},
        parity={"fp32": {"static_net": {"max_abs": 0.0}}})
    (folder / "manifest.json").write_text(manifest.to_json())
    return folder


@pytest.fixture()
def toy(tmp_path: Path) -> Path:
    """A fresh toy bundle folder."""
    return make_bundle(tmp_path / "toy_bundle")


def test_load_bundle_reads_manifest_and_config(toy: Path) -> None:
    b = load_bundle(toy)
    m = b.manifest
    assert m.format == FORMAT_VERSION and m.name == "toy"
    assert (m.input_size.height, m.input_size.width) == (H, W)
    assert m.iebins.context_channels == CC and m.iebins.default_iterations == 4
    assert m.graphs["iebins_step"].inputs[2] == TensorSpec("centres", (1, N, H // R, W // R), "float32")
    cfg = b.iebins_config()
    assert (cfg.n_bins, cfg.d_min, cfg.d_max, cfg.kappa, cfg.init_width_ratio, cfg.min_width_ratio) == \
        (N, 0.5, 80.0, 2.5, 0.8, 0.03)
    assert b.graph_path("dynamic_net") == toy / "dynamic_net.onnx"
    assert b.manifest_sha256 == sha256_file(toy / "manifest.json")
    with pytest.raises(BundleError, match="no graph named 'pose_net'"):
        b.graph_path("pose_net")


def test_manifest_round_trips_through_json(toy: Path) -> None:
    m = load_manifest(toy)
    again = bundle_mod.manifest_from_dict(json.loads(m.to_json()))
    assert again == m


def test_tampered_graph_is_refused_by_hash(toy: Path) -> None:
    path = toy / "iebins_step.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(BundleError) as info:
        load_bundle(toy)
    msg = str(info.value)
    assert "iebins_step.onnx" in msg and "sha256" in msg and "\n" not in msg


def test_wrong_format_version_is_refused(toy: Path) -> None:
    data = json.loads((toy / "manifest.json").read_text())
    data["format"] = "dimde-bundle/2"
    (toy / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(BundleError, match=r"format version 'dimde-bundle/2' is not supported"):
        load_bundle(toy)


def test_missing_graph_manifest_and_field_are_named(toy: Path, tmp_path: Path) -> None:
    (toy / "dynamic_net.onnx").unlink()
    with pytest.raises(BundleError, match=r"dynamic_net\.onnx: graph file is missing"):
        verify_bundle(toy)
    with pytest.raises(BundleError, match="manifest.json: missing"):
        load_bundle(tmp_path)
    other = make_bundle(tmp_path / "b2")
    data = json.loads((other / "manifest.json").read_text())
    del data["iebins"]["kappa"]
    (other / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(BundleError, match=r"missing field 'iebins\.kappa'"):
        load_bundle(other)
    (other / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="cannot be parsed as JSON"):
        load_bundle(other)


def test_unlisted_graph_and_path_escape_are_refused(toy: Path) -> None:
    data = json.loads((toy / "manifest.json").read_text())
    data["graphs"]["static_net"]["file"] = "../static_net.onnx"
    (toy / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(BundleError, match="plain file name"):
        load_bundle(toy)
    del data["graphs"]["static_net"]
    (toy / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(BundleError, match="graph 'static_net' is not listed"):
        load_bundle(toy)


def test_default_bundle_missing_is_a_bundle_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bundle_mod, "default_bundle_path", lambda: tmp_path / "nothing")
    with pytest.raises(BundleError, match="no default model bundle"):
        load_bundle(None)
    make_bundle(tmp_path / "nothing")
    assert load_bundle(None).name == "toy"


def test_cpu_sessions_run_the_graphs(toy: Path) -> None:
    b = load_bundle(toy)
    sessions = create_sessions(b, provider="cpu", threads=1)
    assert set(sessions) == set(GRAPH_IO)
    img = np.random.default_rng(0).standard_normal((1, 3, H, W)).astype(np.float32)
    disp, depth, depth_lr, context, hidden0 = sessions["static_net"].run(None, {"image": img})
    expect = 1.0 / (1.0 / (1.0 + np.exp(-img.mean(axis=1, keepdims=True))))
    np.testing.assert_allclose(depth, expect, rtol=1e-5)
    assert depth_lr.shape == (1, 1, H // R, W // R) and context.shape == (1, CC, H // R, W // R)
    centres = np.broadcast_to(np.arange(1, N + 1, dtype=np.float32).reshape(1, N, 1, 1),
                              (1, N, H // R, W // R)).copy()
    prob, d, sigma, hid = sessions["iebins_step"].run(None, {"context": context, "hidden": hidden0, "centres": centres})
    np.testing.assert_allclose(prob.sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(d, (prob * centres).sum(axis=1, keepdims=True), rtol=1e-5)
    auto = create_sessions(b, provider="auto")
    assert bundle_mod.session_providers(auto)["static_net"] in ort_available()


def ort_available() -> list[str]:
    """Providers onnxruntime offers here."""
    import onnxruntime as ort
    return ort.get_available_providers()


def test_graph_with_wrong_io_names_is_refused(toy: Path) -> None:
    model = _dynamic_graph()
    model.graph.output[1].name = "depthx"
    model.graph.node[-1].output[0] = "depthx"
    onnx.save(model, toy / "dynamic_net.onnx")
    data = json.loads((toy / "manifest.json").read_text())
    data["graphs"]["dynamic_net"]["sha256"] = sha256_file(toy / "dynamic_net.onnx")
    (toy / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(BundleError, match="do not match the contract"):
        create_sessions(load_bundle(toy), provider="cpu")


def test_provider_resolution() -> None:
    cpu, cuda, trt = "CPUExecutionProvider", "CUDAExecutionProvider", "TensorrtExecutionProvider"
    assert resolve_providers("auto", [cpu]) == [cpu]
    assert resolve_providers("auto", [trt, cuda, cpu]) == [trt, cuda, cpu]
    assert resolve_providers("auto", [cuda, cpu]) == [cuda, cpu]
    assert resolve_providers("cuda", [trt, cuda, cpu]) == [cuda, cpu]
    assert resolve_providers("tensorrt", [trt, cuda, cpu]) == [trt, cuda, cpu]
    assert resolve_providers("cpu", [trt, cuda, cpu]) == [cpu]
    with pytest.raises(BundleError, match="provider 'cuda' is not available"):
        resolve_providers("cuda", [cpu])
    with pytest.raises(BundleError, match="unknown provider 'gpu'"):
        resolve_providers("gpu", [cpu])
    opts = tensorrt_options(Path("/tmp/cache"), "fp32")
    assert opts["trt_engine_cache_enable"] and opts["trt_engine_cache_path"] == "/tmp/cache"
    assert not opts["trt_fp16_enable"] and tensorrt_options(Path("/c"), "fp16")["trt_fp16_enable"]


def test_requesting_missing_provider_in_create_sessions(toy: Path) -> None:
    if "CUDAExecutionProvider" in ort_available():
        pytest.skip("CUDA provider present")
    with pytest.raises(BundleError, match="not available"):
        create_sessions(load_bundle(toy), provider="cuda")


def test_runtime_loader_never_imports_torch_or_onnx() -> None:
    code = ("import sys, dimde_infer.bundle, dimde_infer.iebins; "
            "bad = [m for m in ('torch', 'onnx') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
