"""FLOPs, bytes moved and parameters of an ONNX graph, counted from the graph itself.

Needs the `onnx` package (graph reading and shape inference); without it `count_graph` raises
DimdeError("FLOPs need `pip install onnx`"). Shapes come from ONNX shape inference with the graph
inputs fixed to the shapes served; tensors it leaves unknown are measured by one onnxruntime run
that exposes them as outputs.

Counting rules (FLOPs = floating-point operations, a multiply-add = 2):
  * Conv: 2 x out elements x (C_in / group) x kernel area, + 1 per out element for the bias
    (so grouped and depthwise convolutions cost C_in / group, not C_in);
  * ConvTranspose: 2 x in elements x (C_out / group) x kernel area, + bias as above;
  * MatMul: 2 x out elements x K; Gemm: the same, + 1 per out element when C is given;
  * elementwise, activation, normalisation, softmax, pooling and resize ops: 1 per OUTPUT element
    (a deliberate simplification: exp/sigmoid cost more in practice, a k x k pool more reads);
  * reductions (ReduceMean/Sum/..., ArgMax/Min): 1 per INPUT element;
  * data movement (Reshape, Transpose, Concat, Slice, Gather, Pad, Cast, ...): 0;
  * any other op type costs 0 and is listed in `uncounted`.
Bytes moved = weights (initializers and Constant tensors) read once + graph inputs read once +
every node output written once and, if another node consumes it, read once; outputs of pure view
ops (Reshape, Squeeze, Unsqueeze, Flatten, Identity) alias their input and count 0.
Params = elements of floating-point initializers and Constant tensors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dimde_infer.errors import DimdeError

ONNX_MISSING = "FLOPs need `pip install onnx`"

ELEMENTWISE_OPS = frozenset("""
Add Sub Mul Div Pow Sqrt Exp Log Abs Neg Reciprocal Relu LeakyRelu PRelu Elu Selu Celu Sigmoid
HardSigmoid HardSwish Tanh Softplus Softsign Erf Gelu Mish Clip Max Min Mean Sum Where Equal Less
Greater LessOrEqual GreaterOrEqual And Or Xor Not Floor Ceil Round Sign Mod Sin Cos IsNaN IsInf
Softmax LogSoftmax Hardmax MaxPool AveragePool GlobalAveragePool GlobalMaxPool LpPool
BatchNormalization InstanceNormalization LayerNormalization GroupNormalization
LpNormalization Resize Upsample QuantizeLinear DequantizeLinear
""".split())
REDUCE_OPS = frozenset("""
ReduceMean ReduceSum ReduceMax ReduceMin ReduceProd ReduceL1 ReduceL2 ReduceSumSquare ReduceLogSum
ReduceLogSumExp ArgMax ArgMin CumSum
""".split())
MOVEMENT_OPS = frozenset("""
Reshape Transpose Concat Split Slice Gather GatherElements GatherND Squeeze Unsqueeze Flatten
Identity Shape Size Constant ConstantOfShape Expand Pad Tile Cast CastLike DepthToSpace
SpaceToDepth Range NonZero ScatterElements ScatterND TopK Dropout
""".split())
VIEW_OPS = frozenset({"Reshape", "Squeeze", "Unsqueeze", "Flatten", "Identity", "Dropout"})
FLOAT_TYPES = frozenset({1, 10, 11, 16})  # FLOAT, FLOAT16, DOUBLE, BFLOAT16


@dataclass(frozen=True)
class GraphCost:
    """Cost of one graph at fixed input shapes: FLOPs, MACs, bytes moved, parameters."""

    name: str
    flops: float
    macs: float
    weight_bytes: int
    activation_bytes: int
    float_bytes: int          # part of the bytes held in floating-point tensors
    float_elems: int          # their element count (to re-price the bytes at another precision)
    params: int
    input_shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)
    by_op: dict[str, float] = field(default_factory=dict)
    uncounted: tuple[str, ...] = ()

    @property
    def bytes(self) -> int:
        """Bytes moved at the graph's own dtypes."""
        return self.weight_bytes + self.activation_bytes

    def bytes_at(self, bytes_per_float: int) -> int:
        """Bytes moved with every floating-point tensor stored at bytes_per_float (4 FP32, 2 FP16)."""
        return self.bytes - self.float_bytes + self.float_elems * bytes_per_float

    def to_json(self) -> dict[str, Any]:
        """JSON summary: gflops, gmacs, mbytes (1e6 bytes), params_m (1e6), per-op GFLOPs, input shapes."""
        return {
            "gflops": self.flops / 1e9,
            "gmacs": self.macs / 1e9,
            "mbytes": self.bytes / 1e6,
            "weight_mbytes": self.weight_bytes / 1e6,
            "params_m": self.params / 1e6,
            "input_shapes": {k: list(v) for k, v in self.input_shapes.items()},
            "by_op_gflops": {k: v / 1e9 for k, v in sorted(self.by_op.items(), key=lambda kv: -kv[1])},
            "uncounted_ops": list(self.uncounted),
        }


def onnx_available() -> bool:
    """Whether the `onnx` package can be imported."""
    try:
        import onnx  # noqa: F401
    except ImportError:
        return False
    return True


def _onnx() -> Any:
    """Import onnx or raise DimdeError with the install hint."""
    try:
        import onnx
    except ImportError:
        raise DimdeError(ONNX_MISSING) from None
    return onnx


def _fix_inputs(model: Any, input_shapes: dict[str, tuple[int, ...]]) -> dict[str, tuple[int, ...]]:
    """Set every graph input's dims to concrete values (given shapes; symbolic batch -> 1): the shapes used."""
    inits = {t.name for t in model.graph.initializer}
    used: dict[str, tuple[int, ...]] = {}
    for inp in model.graph.input:
        if inp.name in inits:
            continue
        dims = inp.type.tensor_type.shape.dim
        if inp.name in input_shapes:
            shape = tuple(int(v) for v in input_shapes[inp.name])
            if len(shape) != len(dims):
                raise DimdeError(f"input {inp.name!r} has rank {len(dims)}, got shape {shape}")
        else:
            shape = tuple(d.dim_value if d.HasField("dim_value") else (1 if i == 0 else -1)
                          for i, d in enumerate(dims))
            if any(v <= 0 for v in shape):
                raise DimdeError(f"input {inp.name!r} has a symbolic size: pass its shape to count FLOPs")
        for d, v in zip(dims, shape):
            d.Clear()
            d.dim_value = v
        used[inp.name] = shape
    return used


def _tensor_info(value_info: Any) -> tuple[tuple[int, ...] | None, int]:
    """(shape or None if not fully known, element type) of a ValueInfoProto."""
    tt = value_info.type.tensor_type
    if not tt.HasField("shape"):
        return None, tt.elem_type
    dims = []
    for d in tt.shape.dim:
        if not d.HasField("dim_value"):
            return None, tt.elem_type
        dims.append(int(d.dim_value))
    return tuple(dims), tt.elem_type


def _shapes_from_ort(model: Any, names: list[str], input_shapes: dict[str, tuple[int, ...]]) -> dict[str, tuple]:
    """Measure shapes of tensors `names` with one onnxruntime run on ones-filled inputs: name -> (shape, elem type)."""
    import onnxruntime as ort

    onnx = _onnx()
    from onnx import helper

    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    known = {o.name for o in probe.graph.output}
    for n in names:
        if n not in known:
            probe.graph.output.append(helper.make_empty_tensor_value_info(n))
    sess = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    feeds = {}
    for inp in sess.get_inputs():
        dtype = np.float32 if "float" in inp.type else np.int64
        feeds[inp.name] = np.ones(input_shapes[inp.name], dtype=dtype)
    outs = sess.run(names, feeds)
    types = {"float32": 1, "float16": 10, "float64": 11, "int64": 7, "int32": 6, "bool": 9, "uint8": 2}
    return {n: (tuple(a.shape), types.get(str(a.dtype), 0)) for n, a in zip(names, outs)}


def _elem_size(elem_type: int) -> int:
    """Bytes per element of an ONNX TensorProto data type."""
    from onnx import helper

    try:
        return int(np.dtype(helper.tensor_dtype_to_np_dtype(elem_type)).itemsize)
    except (KeyError, TypeError, ValueError):
        return 4


def _node_flops(node: Any, shape: dict[str, tuple[int, ...]]) -> tuple[float, float, bool]:
    """(FLOPs, MACs, counted?) of one node by the module's rules, from the tensor shapes."""
    op = node.op_type
    out = shape.get(node.output[0]) if node.output else None
    if op in MOVEMENT_OPS:
        return 0.0, 0.0, True
    if out is None:
        return 0.0, 0.0, False
    n_out = math.prod(out)
    has_bias = len(node.input) > 2 and node.input[2] != ""
    if op == "Conv":
        w = shape[node.input[1]]
        macs = n_out * w[1] * math.prod(w[2:])  # w = [C_out, C_in / group, k...]
        return 2.0 * macs + (n_out if has_bias else 0), float(macs), True
    if op == "ConvTranspose":
        x, w = shape[node.input[0]], shape[node.input[1]]
        macs = math.prod(x) * w[1] * math.prod(w[2:])  # w = [C_in, C_out / group, k...]
        return 2.0 * macs + (n_out if has_bias else 0), float(macs), True
    if op in ("MatMul", "MatMulInteger"):
        k = shape[node.input[0]][-1]
        return 2.0 * n_out * k, float(n_out * k), True
    if op == "Gemm":
        a = shape[node.input[0]]
        trans_a = next((x.i for x in node.attribute if x.name == "transA"), 0)
        k = a[0] if trans_a else a[1]
        return 2.0 * n_out * k + (n_out if has_bias else 0), float(n_out * k), True
    if op in ELEMENTWISE_OPS:
        return float(n_out), 0.0, True
    if op in REDUCE_OPS:
        x = shape.get(node.input[0])
        return (float(math.prod(x)) if x is not None else float(n_out)), 0.0, True
    return 0.0, 0.0, False


def count_model(model: Any, name: str, input_shapes: dict[str, tuple[int, ...]] | None = None,
                force_ort_shapes: bool = False) -> GraphCost:
    """Cost of an onnx.ModelProto at the given input shapes (symbolic batch -> 1); see the module rules."""
    onnx = _onnx()
    from onnx import numpy_helper

    model_copy = onnx.ModelProto()
    model_copy.CopyFrom(model)
    used = _fix_inputs(model_copy, dict(input_shapes or {}))
    inferred = onnx.shape_inference.infer_shapes(model_copy, data_prop=True)
    g = inferred.graph
    shape: dict[str, tuple[int, ...]] = {}
    etype: dict[str, int] = {}
    weight_bytes = params = float_bytes = float_elems = 0
    for t in g.initializer:
        arr = numpy_helper.to_array(t)
        shape[t.name], etype[t.name] = tuple(arr.shape), t.data_type
        weight_bytes += arr.nbytes
        if t.data_type in FLOAT_TYPES:
            params += arr.size
            float_bytes += arr.nbytes
            float_elems += arr.size
    for node in g.node:
        if node.op_type == "Constant":
            val = next((a.t for a in node.attribute if a.name == "value"), None)
            if val is not None:
                arr = numpy_helper.to_array(val)
                shape[node.output[0]], etype[node.output[0]] = tuple(arr.shape), val.data_type
                weight_bytes += arr.nbytes
                if val.data_type in FLOAT_TYPES:
                    params += arr.size
                    float_bytes += arr.nbytes
                    float_elems += arr.size
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        s, e = _tensor_info(vi)
        if s is not None and vi.name not in shape:
            shape[vi.name], etype[vi.name] = s, e
    missing = [o for n in g.node if n.op_type != "Constant" for o in n.output if o and o not in shape]
    if force_ort_shapes:
        missing = [o for n in g.node if n.op_type != "Constant" for o in n.output if o]
    if missing:
        for n, (s, e) in _shapes_from_ort(model_copy, missing, used).items():
            shape[n], etype[n] = s, e
    consumed = {i for n in g.node for i in n.input if i}
    act_bytes = 0
    for inp in g.input:
        if inp.name in used:
            nbytes = math.prod(shape[inp.name]) * _elem_size(etype[inp.name])
            act_bytes += nbytes
            if etype[inp.name] in FLOAT_TYPES:
                float_bytes += nbytes
                float_elems += math.prod(shape[inp.name])
    flops = macs = 0.0
    by_op: dict[str, float] = {}
    uncounted: set[str] = set()
    for node in g.node:
        f, m, ok = _node_flops(node, shape)
        flops += f
        macs += m
        if f:
            by_op[node.op_type] = by_op.get(node.op_type, 0.0) + f
        if not ok:
            uncounted.add(node.op_type)
        if node.op_type in VIEW_OPS or node.op_type == "Constant":
            continue
        for o in node.output:
            if not o or o not in shape:
                continue
            elems = math.prod(shape[o])
            times = 2 if o in consumed else 1
            act_bytes += times * elems * _elem_size(etype[o])
            if etype[o] in FLOAT_TYPES:
                float_bytes += times * elems * _elem_size(etype[o])
                float_elems += times * elems
    return GraphCost(name=name, flops=flops, macs=macs, weight_bytes=int(weight_bytes),
                     activation_bytes=int(act_bytes), float_bytes=int(float_bytes),
                     float_elems=int(float_elems), params=int(params), input_shapes=used,
                     by_op=by_op, uncounted=tuple(sorted(uncounted)))


def count_graph(path: str | Path, input_shapes: dict[str, tuple[int, ...]] | None = None,
                name: str | None = None) -> GraphCost:
    """Cost of the ONNX file at path with graph inputs fixed to input_shapes (name -> shape)."""
    onnx = _onnx()
    path = Path(path)
    if not path.is_file():
        raise DimdeError(f"graph not found: {path}")
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # onnx raises DecodeError and others on a corrupt file
        raise DimdeError(f"cannot read ONNX graph {path}: {exc}") from None
    return count_model(model, name or path.stem, input_shapes)


def bundle_input_shapes(height: int, width: int, stride: int, n_bins: int, context_channels: int,
                        hidden_channels: int) -> dict[str, dict[str, tuple[int, ...]]]:
    """Input shapes of the three graphs at net size H x W (pixels), per docs/ARCHITECTURE.md."""
    h, w = height // stride, width // stride
    return {
        "static_net": {"image": (1, 3, height, width)},
        "dynamic_net": {"image": (1, 3, height, width), "motion": (1, 3, height, width)},
        "iebins_step": {"context": (1, context_channels, h, w), "hidden": (1, hidden_channels, h, w),
                        "centres": (1, n_bins, h, w)},
    }
