"""FLOP / byte / parameter counter on small ONNX graphs whose costs are known by hand."""
from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from dimde_infer.errors import DimdeError  # noqa: E402
from dimde_measure.flops import count_graph, count_model  # noqa: E402


def _init(name: str, arr: np.ndarray) -> TensorProto:
    return numpy_helper.from_array(arr, name)


def _small_model(batch: int | str = 1, group: int = 4) -> onnx.ModelProto:
    """x[1,3,8,8] -> Conv 3->4 3x3 (+bias) -> depthwise Conv 4 3x3 -> Relu -> Reshape [1,4,64] -> MatMul [64,10] -> Softmax."""
    rng = np.random.default_rng(0)
    inits = [
        _init("w1", rng.normal(size=(4, 3, 3, 3)).astype(np.float32)),
        _init("b1", np.zeros(4, np.float32)),
        _init("wd", rng.normal(size=(4, 4 // group, 3, 3)).astype(np.float32)),
        _init("shape", np.array([1, 4, 64], np.int64)),
        _init("wm", rng.normal(size=(64, 10)).astype(np.float32)),
    ]
    nodes = [
        helper.make_node("Conv", ["x", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1]),
        helper.make_node("Conv", ["c1", "wd"], ["c2"], pads=[1, 1, 1, 1], group=group),
        helper.make_node("Relu", ["c2"], ["r"]),
        helper.make_node("Reshape", ["r", "shape"], ["flat"]),
        helper.make_node("MatMul", ["flat", "wm"], ["mm"]),
        helper.make_node("Softmax", ["mm"], ["y"], axis=-1),
    ]
    graph = helper.make_graph(nodes, "small", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [batch, 3, 8, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


# By hand: Conv 2 * (4*8*8) * (3*3*3) + 256 bias = 14080; depthwise 2 * 256 * 9 = 4608;
# Relu 256; MatMul 2 * (4*10) * 64 = 5120; Softmax 40.
CONV, DW, RELU, MM, SMAX = 14080, 4608, 256, 5120, 40


def test_known_flops_params_bytes() -> None:
    cost = count_model(_small_model(), "small")
    assert cost.by_op["Conv"] == CONV + DW
    assert cost.by_op["MatMul"] == MM
    assert cost.by_op["Relu"] == RELU and cost.by_op["Softmax"] == SMAX
    assert cost.flops == CONV + DW + RELU + MM + SMAX
    assert cost.macs == 256 * 27 + 256 * 9 + 40 * 64
    assert cost.params == 108 + 4 + 36 + 640
    assert cost.weight_bytes == (108 + 4 + 36 + 640) * 4 + 3 * 8
    # input read 192 floats; c1, c2, r written + read; reshape is a view; mm written + read; y written
    assert cost.activation_bytes == 4 * (192 + 2 * 256 * 3 + 2 * 40 + 40)
    assert cost.bytes_at(2) == cost.bytes - cost.float_bytes // 2
    assert cost.uncounted == ()
    js = cost.to_json()
    assert js["gflops"] == pytest.approx(cost.flops / 1e9)
    assert js["params_m"] == pytest.approx(788 / 1e6)


def test_depthwise_costs_one_input_channel() -> None:
    dense = count_model(_small_model(group=1), "small")
    assert dense.by_op["Conv"] - CONV == 4 * DW                  # a dense 4->4 conv: C_in = 4, not 1
    assert dense.params == 108 + 4 + 144 + 640


def test_symbolic_batch_and_explicit_shapes(tmp_path) -> None:
    path = tmp_path / "small.onnx"
    onnx.save(_small_model(batch="N"), str(path))
    cost = count_graph(path)                                    # symbolic batch -> 1
    assert cost.flops == CONV + DW + RELU + MM + SMAX
    assert cost.input_shapes == {"x": (1, 3, 8, 8)}


def test_ort_shape_fallback_agrees() -> None:
    a = count_model(_small_model(), "small")
    b = count_model(_small_model(), "small", force_ort_shapes=True)
    assert (a.flops, a.bytes, a.params) == (b.flops, b.bytes, b.params)


def test_conv_transpose_and_gemm() -> None:
    w = numpy_helper.from_array(np.ones((4, 2, 2, 2), np.float32), "w")
    g_w = numpy_helper.from_array(np.ones((512, 6), np.float32), "gw")
    g_c = numpy_helper.from_array(np.ones((6,), np.float32), "gc")
    shp = numpy_helper.from_array(np.array([1, 512], np.int64), "s")
    nodes = [helper.make_node("ConvTranspose", ["x", "w"], ["t"], strides=[2, 2]),
             helper.make_node("Reshape", ["t", "s"], ["f"]),
             helper.make_node("Gemm", ["f", "gw", "gc"], ["y"])]
    graph = helper.make_graph(nodes, "ct", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 8, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], [w, g_w, g_c, shp])
    cost = count_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), "ct")
    # ConvTranspose: 2 * (4*8*8 inputs) * (2 out channels) * (2*2) = 4096 -> out [1,2,16,16]
    assert cost.by_op["ConvTranspose"] == 4096
    assert cost.by_op["Gemm"] == 2 * 6 * 512 + 6


def test_missing_and_corrupt_graph(tmp_path) -> None:
    with pytest.raises(DimdeError, match="not found"):
        count_graph(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00not an onnx graph")
    with pytest.raises(DimdeError):
        count_graph(bad)
