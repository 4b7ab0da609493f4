"""Checkpoint -> verified ONNX model bundle (static_net, dynamic_net, iebins_step + manifest.json).

Graphs are traced with the TorchScript exporter (`torch.onnx.export(..., dynamo=False)`): it gives
plain, deterministic graphs of standard operators for these nets (no data-dependent control flow).
Batch is fixed to 1; with `dynamic_size` the height and width are dynamic axes.

Opset: 13 by default. The graphs hold only Conv, Relu/Elu/Sigmoid/Tanh/Clip, Resize (nearest),
AveragePool, Concat, Softmax, Log/Sqrt/Pow, Reduce* and element-wise ops: no LayerNormalization
(opset 17) and no GRU operator (the ConvGRU is convolutions), so nothing needs a newer opset, and
TensorRT 8.2 - the last on the Jetson TX2 (JetPack 4.6) - parses opset 13 reliably (its parser
stops around 13-15). Opsets 13..20 are accepted for newer stacks.

The bundle is built in a temp folder beside the target, checked (ONNX checker, strict shape
inference, onnxruntime-vs-torch parity, the runtime loader reading it back) and only then renamed
into place; an existing bundle given `force` is replaced only after the new one passed.
"""
from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import shutil
import time
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from dimde_infer.bundle import (FORMAT_VERSION, GRAPH_IO, GRAPH_NAMES, MANIFEST_NAME, DepthRange, GraphInfo,
                                IEBinsInfo, InputSize, Manifest, Normalize, TensorSpec, create_sessions,
                                load_bundle, sha256_file)
from dimde_infer.errors import DimdeError
from dimde_models.checkpoint import read_checkpoint as _read_checkpoint

from . import parity as par
from . import quantize as qz

NET_KEYS = {"static_net": "static_net", "dynamic_net": "dynamic_net", "iebins_step": "iebins_head"}
PRECISIONS = ("fp32", "fp16", "int8")
OPSETS = range(13, 21)
DEFAULT_MEAN, DEFAULT_STD = (0.45, 0.45, 0.45), (0.225, 0.225, 0.225)
DEFAULT_K_NORM = ((0.58, 0.0, 0.5), (0.0, 1.92, 0.5), (0.0, 0.0, 1.0))  # KITTI-like, normalised
# Dynamic axis names of each tensor (height/width of the net input, h/w at 1/r of it).
FULL, LOW = {2: "height", 3: "width"}, {2: "h", 3: "w"}
DYNAMIC_AXES = {
    "static_net": {"image": FULL, "disp": FULL, "depth": FULL, "depth_lr": LOW, "context": LOW, "hidden0": LOW},
    "dynamic_net": {"image": FULL, "motion": FULL, "disp": FULL, "depth": FULL},
    "iebins_step": {n: LOW for n in ("context", "hidden", "centres", "prob", "depth", "sigma", "hidden_out")},
}


@dataclass(frozen=True)
class ExportOptions:
    """What to export: net size (pixels, multiples of 32), opset, precision and checks."""

    height: int = 192
    width: int = 640
    opset: int = 13
    precision: str = "fp32"                  # "fp32" | "fp16" | "int8"
    calibration: Path | None = None          # int8: folder of frames or a video; None: generator frames
    calibration_frames: int = 8
    dynamic_size: bool = False
    check_size: tuple[int, int] | None = None  # second (height, width) checked with dynamic_size
    force: bool = False
    name: str | None = None
    iterations: int | None = None            # T of the end-to-end parity loop; None: config default
    seed: int = 0
    threads: int = 1                         # torch / onnxruntime CPU threads while exporting
    tolerance: par.ParityTolerance = field(default_factory=par.ParityTolerance)


@dataclass(frozen=True)
class LoadedCheckpoint:
    """Nets (eval mode, keyed by graph name), their config and the checkpoint's other fields."""

    path: Path
    sha256: str
    config: Any  # dimde_models.ModelConfig
    nets: Mapping[str, nn.Module]
    train_config: Mapping[str, Any]
    step: int | None
    intrinsics_norm: tuple[tuple[float, ...], ...]
    intrinsics_source: str
    normalize: Normalize
    data: Any = None  # what the run trained on (dimde_models.trainer.describe_data), if recorded
    averaged_steps: list[int] | None = None  # a weight average: the snapshots' steps


# ------------------------------------------------------------------------------------ validation

def check_options(opts: ExportOptions) -> None:
    """DimdeError with one line for an unusable option (size, opset, precision, calibration)."""
    for what, (h, w) in (("size", (opts.height, opts.width)), ("check size", opts.check_size or (32, 32))):
        if h <= 0 or w <= 0 or h % 32 or w % 32:
            raise DimdeError(f"{what} {w}x{h} (WxH): width and height must be positive multiples of 32")
    if opts.opset not in OPSETS:
        raise DimdeError(f"opset {opts.opset} is not supported (use {OPSETS.start}..{OPSETS.stop - 1}; 13 for TensorRT 8.2)")
    if opts.precision not in PRECISIONS:
        raise DimdeError(f"precision {opts.precision!r} is not one of {', '.join(PRECISIONS)}")
    if opts.calibration is not None and opts.precision != "int8":
        raise DimdeError("--calibration is only used with --int8")
    if opts.calibration is not None and not Path(opts.calibration).exists():
        raise DimdeError(f"{opts.calibration}: calibration folder or video not found")
    if opts.calibration_frames < 1:
        raise DimdeError(f"calibration frames must be >= 1 (got {opts.calibration_frames})")
    if opts.threads < 1:
        raise DimdeError(f"threads must be >= 1 (got {opts.threads})")
    if opts.iterations is not None and not 0 <= opts.iterations <= 8:
        raise DimdeError(f"parity iterations must be in 0..8 (got {opts.iterations})")


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint (dimde_models.checkpoint.read_checkpoint: no pickled code runs) with every net present."""
    ckpt = _read_checkpoint(path)
    missing = [k for k in ("config", *NET_KEYS.values()) if k not in ckpt]
    if missing:
        raise DimdeError(f"{path}: checkpoint is missing {', '.join(missing)}")
    return ckpt


def load_state_checked(net: nn.Module, state: Any, key: str, path: Path) -> None:
    """Load a state dict after checking keys and shapes against the net built from the config."""
    if not isinstance(state, Mapping):
        raise DimdeError(f"{path}: checkpoint entry {key!r} is not a state dict")
    want = net.state_dict()
    missing = [k for k in want if k not in state]
    extra = [k for k in state if k not in want]
    if missing or extra:
        names = (["missing " + missing[0]] if missing else []) + (["unexpected " + extra[0]] if extra else [])
        raise DimdeError(f"{path}: {key} does not match its config ({len(missing)} missing, {len(extra)} "
                         f"unexpected tensors; {', '.join(names)})")
    for k, v in want.items():
        got = tuple(getattr(state[k], "shape", ()))
        if got != tuple(v.shape):
            raise DimdeError(f"{path}: {key}.{k} has shape {list(got)} but the config builds {list(v.shape)}")
    net.load_state_dict(state, strict=True)


def _matrix3(value: Any) -> tuple[tuple[float, ...], ...] | None:
    """A 3x3 nested list as a tuple of float tuples, or None if it is not one."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        return None
    return tuple(tuple(float(v) for v in row) for row in arr)


def load_checkpoint(path: str | os.PathLike) -> LoadedCheckpoint:
    """Rebuild the three runtime nets of a checkpoint (eval mode); DimdeError for anything unusable."""
    from dimde_models import ModelConfig, build_models

    path = Path(path)
    ckpt = read_checkpoint(path)
    try:
        cfg = ModelConfig.from_dict(ckpt["config"])
    except DimdeError as exc:
        raise DimdeError(f"{path}: bad config ({exc})") from None
    except TypeError as exc:
        raise DimdeError(f"{path}: bad config ({exc})") from None
    built = build_models(cfg)
    nets: dict[str, nn.Module] = {}
    for graph, key in NET_KEYS.items():
        load_state_checked(built[key], ckpt[key], key, path)
        nets[graph] = built[key].eval()
    k_norm = _matrix3(ckpt.get("intrinsics_norm"))
    train_cfg = ckpt.get("train_config") or {}
    norm = ckpt.get("normalize") or {}
    mean = tuple(float(v) for v in norm.get("mean", DEFAULT_MEAN))
    std = tuple(float(v) for v in norm.get("std", DEFAULT_STD))
    step = ckpt.get("step")
    return LoadedCheckpoint(path=path, sha256=sha256_file(path), config=cfg, nets=nets,
                            train_config=dict(train_cfg) if isinstance(train_cfg, Mapping) else {},
                            step=int(step) if isinstance(step, (int, np.integer)) else None,
                            intrinsics_norm=k_norm or DEFAULT_K_NORM,
                            intrinsics_source="checkpoint" if k_norm else "default (KITTI-like)",
                            normalize=Normalize(mean, std), data=ckpt.get("data"),
                            averaged_steps=ckpt.get("averaged_steps"))


# -------------------------------------------------------------------------------- output folder

def is_bundle_dir(path: Path) -> bool:
    """True if path is a folder whose manifest.json declares a dimde bundle format."""
    try:
        data = json.loads((path / MANIFEST_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and str(data.get("format", "")).startswith("dimde-bundle/")


def check_target(out: Path, force: bool) -> None:
    """DimdeError if `out` may not be (re)written: exists and is not a bundle, or a bundle without force."""
    if out.exists() or out.is_symlink():
        if out.is_dir() and not any(out.iterdir()):
            return
        if out.is_dir() and is_bundle_dir(out):
            if not force:
                raise DimdeError(f"{out}: a bundle already exists; pass --force to replace it")
            return
        if not force:
            raise DimdeError(f"{out}: exists and is not a model bundle; pass --force to replace it "
                             f"(its contents will be deleted)")


def guard_target(out: Path, checkpoint: Path) -> None:
    """DimdeError if replacing `out` could delete the checkpoint, the working folder or the home folder."""
    target = out.resolve()
    protected = {Path.home().resolve(), Path.cwd().resolve(), Path(target.anchor)}
    if target in protected or Path.cwd().resolve().is_relative_to(target) \
            or checkpoint.resolve().is_relative_to(target):
        raise DimdeError(f"{out}: refusing to write the bundle there (it holds the checkpoint, the working "
                         f"folder or your home); choose a new folder")


def _existing_parent(path: Path) -> Path:
    """Nearest existing ancestor folder of path."""
    p = path.parent
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def make_workdir(out: Path) -> tuple[Path, list[Path]]:
    """Create the temp folder beside `out` (and missing parents): (temp folder, parents created)."""
    anchor = _existing_parent(out)
    if not anchor.is_dir():
        raise DimdeError(f"{anchor}: not a folder, cannot create {out}")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise DimdeError(f"{anchor}: no write permission")
    created: list[Path] = []
    try:
        missing = [p for p in reversed(out.parents) if not p.exists()]
        for p in missing:
            p.mkdir()
            created.append(p)
        tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:12]}"
        tmp.mkdir(mode=0o777)  # the umask applies, as for any folder the user creates
    except OSError as exc:
        _remove_created(created)
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise DimdeError(f"{out.parent}: no write permission ({exc.strerror})") from None
        raise DimdeError(f"{out.parent}: cannot write there ({exc.strerror or type(exc).__name__})") from None
    return tmp, created


def _remove_created(created: list[Path]) -> None:
    """Remove the (empty) parent folders this export created, deepest first."""
    for p in reversed(created):
        try:
            p.rmdir()
        except OSError:
            pass


def commit(tmp: Path, out: Path) -> None:
    """Move the finished temp folder onto out; a previous out is moved aside first and removed after."""
    old = None
    if out.exists() or out.is_symlink():
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(out, old)
    try:
        os.rename(tmp, out)
    except OSError:
        if old is not None:
            os.rename(old, out)
        raise
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink()


# ---------------------------------------------------------------------------------------- export

class _Adapter(nn.Module):
    """Calls a net's forward_export (the ONNX output order)."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Inputs in the net's input order -> outputs in GRAPH_IO order."""
        return self.net.forward_export(*inputs)


def example_inputs(graph: str, cfg: Any, height: int, width: int) -> tuple[torch.Tensor, ...]:
    """Deterministic tracing inputs for one graph at height x width pixels (batch 1)."""
    gen = torch.Generator().manual_seed(0)
    h, w = height // cfg.iebins_stride, width // cfg.iebins_stride
    if graph == "static_net":
        return (torch.randn(1, 3, height, width, generator=gen),)
    if graph == "dynamic_net":
        return torch.randn(1, 3, height, width, generator=gen), torch.randn(1, 3, height, width, generator=gen)
    centres = torch.linspace(1.0, 20.0, cfg.n_bins).reshape(1, -1, 1, 1).expand(1, cfg.n_bins, h, w).contiguous()
    return (torch.rand(1, cfg.context_channels, h, w, generator=gen),
            torch.rand(1, cfg.hidden_channels, h, w, generator=gen), centres)


def trace_graph(net: nn.Module, graph: str, cfg: Any, opts: ExportOptions) -> onnx.ModelProto:
    """torch.onnx.export (TorchScript, dynamo=False) of one net to an in-memory ONNX model."""
    ins, outs = GRAPH_IO[graph]
    if tuple(net.input_names) != ins or tuple(net.output_names) != outs:
        raise DimdeError(f"{graph}: net I/O {net.input_names}/{net.output_names} differ from the contract")
    adapter = _Adapter(net).eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(adapter, example_inputs(graph, cfg, opts.height, opts.width), buf, dynamo=False,
                          opset_version=opts.opset, input_names=list(ins), output_names=list(outs),
                          dynamic_axes=DYNAMIC_AXES[graph] if opts.dynamic_size else None,
                          do_constant_folding=True)
    net.eval()  # export restores the adapter's mode; keep the net in eval for parity
    model = onnx.load_from_string(buf.getvalue())
    model.graph.name = graph
    return model


def graph_metadata(graph: str, precision: str, ckpt: LoadedCheckpoint, opts: ExportOptions) -> dict[str, str]:
    """metadata_props of one graph (strings): format version, depth range, bins, kappa, input size."""
    cfg = ckpt.config
    return {"dimde.format": FORMAT_VERSION, "dimde.graph": graph, "dimde.precision": precision,
            "dimde.input_height": str(opts.height), "dimde.input_width": str(opts.width),
            "dimde.dynamic_size": str(bool(opts.dynamic_size)).lower(),
            "dimde.d_min": repr(float(cfg.d_min)), "dimde.d_max": repr(float(cfg.d_max)),
            "dimde.n_bins": str(cfg.n_bins), "dimde.kappa": repr(float(cfg.kappa)),
            "dimde.iebins_stride": str(cfg.iebins_stride), "dimde.default_iterations": str(cfg.default_iterations),
            "dimde.flow_scale": repr(float(cfg.flow_scale)),
            "dimde.normalize_mean": ",".join(repr(v) for v in ckpt.normalize.mean),
            "dimde.normalize_std": ",".join(repr(v) for v in ckpt.normalize.std)}


def finalize(model: onnx.ModelProto, graph: str, meta: Mapping[str, str]) -> bytes:
    """ONNX checker + strict shape inference, metadata_props set; serialised bytes (deterministic)."""
    del model.metadata_props[:]
    for key in sorted(meta):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, meta[key]
    model.doc_string = f"DI-MDE {graph} ({FORMAT_VERSION})"
    try:
        onnx.checker.check_model(model, full_check=False)
        inferred = onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
        onnx.checker.check_model(inferred)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DimdeError(f"{graph}: exported graph fails the ONNX checker ({first[:200]})") from None
    return inferred.SerializeToString(deterministic=True)


def tensor_specs(values: Any) -> tuple[TensorSpec, ...]:
    """Manifest specs of graph inputs/outputs (dim_param names for dynamic axes)."""
    names = {onnx.TensorProto.FLOAT: "float32", onnx.TensorProto.FLOAT16: "float16"}
    specs = []
    for v in values:
        tt = v.type.tensor_type
        shape = tuple(d.dim_param if d.dim_param else int(d.dim_value) for d in tt.shape.dim)
        specs.append(TensorSpec(v.name, shape, names.get(tt.elem_type, str(tt.elem_type))))
    return tuple(specs)


def cpu_session(data: bytes, threads: int = 1) -> ort.InferenceSession:
    """onnxruntime CPU session of a serialised graph (for parity and calibration)."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.log_severity_level = 3
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(data, sess_options=so, providers=["CPUExecutionProvider"])


# ---------------------------------------------------------------------------------------- parity

def second_size(height: int, width: int) -> tuple[int, int]:
    """Another net size (pixels, multiples of 32) to check a dynamic-size bundle at."""
    return (height - 32 if height >= 96 else height + 32, width - 64 if width >= 160 else width + 64)


def random_feeds(graph: str, cfg: Any, height: int, width: int, rng: np.random.Generator,
                 norm: Normalize) -> dict[str, np.ndarray]:
    """Random but plausible inputs of one graph at height x width (images, flow in pixels, depths in metres)."""
    h, w = height // cfg.iebins_stride, width // cfg.iebins_stride
    img = qz.normalise_bgr(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), norm.mean, norm.std)
    if graph == "static_net":
        return {"image": img}
    if graph == "dynamic_net":
        mask = np.zeros((1, 1, height, width), np.float32)
        mask[..., height // 4: 3 * height // 4, width // 3: 2 * width // 3] = 1.0
        flow = rng.normal(0.0, 3.0, (1, 2, height, width)).astype(np.float32) / np.float32(cfg.flow_scale)
        return {"image": img * mask, "motion": np.concatenate([flow * mask, mask], axis=1)}
    from dimde_infer.iebins import initial_bins

    depth0 = rng.uniform(1.0, 60.0, (1, 1, h, w)).astype(np.float32)
    centres, _ = initial_bins(depth0, cfg.iebins_config())
    return {"context": np.maximum(rng.standard_normal((1, cfg.context_channels, h, w)), 0).astype(np.float32),
            "hidden": np.tanh(rng.standard_normal((1, cfg.hidden_channels, h, w))).astype(np.float32),
            "centres": centres}


def frame_feeds(nets: Mapping[str, nn.Module], cfg: Any, frames: list[np.ndarray], K: np.ndarray,
                norm: Normalize) -> dict[str, dict[str, np.ndarray]]:
    """Inputs of each graph on generator frame 0 (motion against frame 1; IEBins inputs from the static net)."""
    from dimde_infer.iebins import initial_bins

    image = qz.normalise_bgr(frames[0], norm.mean, norm.std)
    with torch.no_grad():
        out = nets["static_net"](torch.from_numpy(image))
    centres, _ = initial_bins(out["depth_lr"].numpy(), cfg.iebins_config())
    return {"static_net": {"image": image},
            "dynamic_net": qz.motion_feeds(frames[1], frames[0], image, K, cfg.flow_scale),
            "iebins_step": {"context": out["context"].numpy(), "hidden": out["hidden0"].numpy(),
                            "centres": centres}}


def parity_at_size(sessions: Mapping[str, ort.InferenceSession], ckpt: LoadedCheckpoint, height: int,
                   width: int, opts: ExportOptions) -> dict[str, Any]:
    """Per-graph errors on random inputs and a generator frame, and the end-to-end loop, at one size."""
    cfg, nets = ckpt.config, ckpt.nets
    rng = np.random.default_rng(opts.seed)
    frames, K = qz.generator_frames(height, width, 2, opts.seed)
    ffeeds = frame_feeds(nets, cfg, frames, K, ckpt.normalize)
    report: dict[str, Any] = {}
    for graph in GRAPH_NAMES:
        report[graph] = {"random": par.graph_parity(sessions[graph], nets[graph],
                                                    random_feeds(graph, cfg, height, width, rng, ckpt.normalize)),
                         "frame": par.graph_parity(sessions[graph], nets[graph], ffeeds[graph])}
    T = cfg.default_iterations if opts.iterations is None else opts.iterations
    bins = cfg.iebins_config()
    report["loop"] = {
        "frame": par.loop_parity(sessions, nets, ffeeds["static_net"]["image"], T, bins),
        "random": par.loop_parity(sessions, nets, random_feeds("static_net", cfg, height, width, rng,
                                                               ckpt.normalize)["image"], T, bins)}
    return report


def depth_error_over_frames(sessions: Mapping[str, ort.InferenceSession], ckpt: LoadedCheckpoint,
                            frames: list[np.ndarray], T: int) -> dict[str, float]:
    """Median / p99 per-pixel relative error of the final depth (ONNX pipeline vs fp32 torch) over frames."""
    bins = ckpt.config.iebins_config()
    got, ref = [], []
    for frame in frames:
        image = qz.normalise_bgr(frame, ckpt.normalize.mean, ckpt.normalize.std)
        got.append(par.ort_pipeline(sessions, image, T, bins)["depth"])
        ref.append(par.torch_iebins_loop(ckpt.nets["static_net"], ckpt.nets["iebins_step"], image, T, bins)["depth"])
    stats = par.depth_error_quantiles(np.concatenate(got), np.concatenate(ref))
    return {**stats, "frames": len(frames), "iterations": T}


# -------------------------------------------------------------------------------------- pipeline

def build_graphs(ckpt: LoadedCheckpoint, opts: ExportOptions, workdir: Path) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Trace, convert (fp16/int8) and finalise the three graphs: ({graph: bytes}, calibration info)."""
    models = {g: trace_graph(ckpt.nets[g], g, ckpt.config, opts) for g in GRAPH_NAMES}
    info: dict[str, Any] = {}
    if opts.precision == "fp16":
        models = {g: qz.to_fp16(m) for g, m in models.items()}
    elif opts.precision == "int8":
        cal = qz.CalibrationConfig(source=opts.calibration, frames=opts.calibration_frames,
                                   iterations=ckpt.config.default_iterations, seed=opts.seed)
        K_default = np.asarray(ckpt.intrinsics_norm, np.float64) * np.array([[opts.width], [opts.height], [1.0]])
        frames, K = qz.calibration_frames(cal, opts.height, opts.width, K_default)
        feeds = qz.collect_feeds(ckpt.nets, frames, ckpt.normalize.mean, ckpt.normalize.std, K,
                                 ckpt.config.flow_scale, cal.iterations, ckpt.config.iebins_config())
        models = {g: qz.to_int8(m, feeds[g], workdir) for g, m in models.items()}
        info = {"source": str(opts.calibration) if opts.calibration else "generator",
                "frames": len(frames), "samples": {g: len(v) for g, v in feeds.items()}, "_frames": frames}
    data = {g: finalize(m, g, graph_metadata(g, opts.precision, ckpt, opts)) for g, m in models.items()}
    return data, info


def run_parity(data: Mapping[str, bytes], ckpt: LoadedCheckpoint, opts: ExportOptions,
               calib_frames: list[np.ndarray] | None) -> dict[str, Any]:
    """Parity report of the serialised graphs (raises DimdeError when a tolerance is exceeded)."""
    sessions = {g: cpu_session(b, opts.threads) for g, b in data.items()}
    sizes = [(opts.height, opts.width)]
    if opts.dynamic_size:
        sizes.append(opts.check_size or second_size(opts.height, opts.width))
    results = {f"{w}x{h}": parity_at_size(sessions, ckpt, h, w, opts) for h, w in sizes}
    where, rel, abs_err = par.worst(results)
    report: dict[str, Any] = {
        "reference": "PyTorch fp32 modules of the checkpoint", "runtime": f"onnxruntime {ort.__version__} CPU",
        "precision": opts.precision, "relative_error": par.RELATIVE_ERROR_DEFINITION,
        "tolerance": opts.tolerance.limit(opts.precision), "sizes": list(results),
        "worst": {"where": where, "max_rel": rel, "max_abs": abs_err}, "results": results}
    if opts.precision == "int8":
        T = ckpt.config.default_iterations if opts.iterations is None else opts.iterations
        frames = calib_frames or qz.generator_frames(opts.height, opts.width, 4, opts.seed)[0]
        report["int8_depth_error"] = depth_error_over_frames(sessions, ckpt, frames, T)
    par.enforce(results, opts.precision, opts.tolerance)
    return report


def graph_cost(cfg: Any, height: int, width: int) -> dict[str, dict[str, float]]:
    """Params and GFLOPs per graph at height x width (dimde_models.summary; GFLOPs = 2 x GMACs)."""
    from dimde_models.summary import summarize

    rows = {r["net"]: r for r in summarize(cfg, height, width)}
    return {g: {"params": int(rows[g]["params"]), "gflops": round(float(rows[g]["gflops"]), 4)} for g in GRAPH_NAMES}


def build_manifest(folder: Path, data: Mapping[str, bytes], ckpt: LoadedCheckpoint, opts: ExportOptions,
                   parity: Mapping[str, Any], export_info: Mapping[str, Any],
                   cost: Mapping[str, Mapping[str, float]]) -> Manifest:
    """The manifest of the graphs written in `folder` (docs/ARCHITECTURE.md "Bundle")."""
    cfg = ckpt.config
    graphs = {}
    for g in GRAPH_NAMES:
        model = onnx.load_from_string(data[g])
        path = folder / f"{g}.onnx"
        graphs[g] = GraphInfo(file=path.name, sha256=sha256_file(path), inputs=tensor_specs(model.graph.input),
                              outputs=tensor_specs(model.graph.output), size_bytes=path.stat().st_size,
                              params=cost[g]["params"], gflops=cost[g]["gflops"])
    return Manifest(
        format=FORMAT_VERSION, name=opts.name or ckpt.path.stem,
        input_size=InputSize(opts.height, opts.width), dynamic_size=bool(opts.dynamic_size),
        normalize=ckpt.normalize, depth_range=DepthRange(float(cfg.d_min), float(cfg.d_max)),
        iebins=IEBinsInfo(n_bins=cfg.n_bins, default_iterations=cfg.default_iterations, kappa=float(cfg.kappa),
                          init_width_ratio=float(cfg.init_width_ratio), min_width_ratio=float(cfg.min_width_ratio),
                          stride=cfg.iebins_stride, context_channels=cfg.context_channels,
                          hidden_channels=cfg.hidden_channels),
        flow_scale=float(cfg.flow_scale), intrinsics_norm=ckpt.intrinsics_norm, opset=opts.opset,
        precision={g: opts.precision for g in GRAPH_NAMES}, graphs=graphs,
        training={"config": cfg.to_dict(), "recipe": dict(ckpt.train_config), "step": ckpt.step,
                  "data": ckpt.data, **({"averaged_steps": ckpt.averaged_steps} if ckpt.averaged_steps else {}),
                  "intrinsics_source": ckpt.intrinsics_source,
                  "checkpoint": {"file": ckpt.path.name, "sha256": ckpt.sha256}},
        parity=parity, export=export_info)


def default_out_dir(checkpoint: Path) -> Path:
    """`<stem>_bundle` next to the checkpoint."""
    return checkpoint.parent / f"{checkpoint.stem}_bundle"


def export_bundle(checkpoint_path: str | os.PathLike, out_dir: str | os.PathLike | None = None,
                  options: ExportOptions | None = None) -> Path:
    """Export a checkpoint to a verified bundle folder (written whole or not at all); returns its path."""
    opts = options or ExportOptions()
    t0 = time.perf_counter()
    check_options(opts)
    with torch_threads(opts.threads):
        return _export(checkpoint_path, out_dir, opts, t0)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run a block with torch using n intra-op threads, then restore the previous count.

    One thread by default: exporting is light, and on a small shared machine torch's OpenMP pool
    was measured 10-50x slower than one thread when the cores are busy.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _export(checkpoint_path: str | os.PathLike, out_dir: str | os.PathLike | None, opts: ExportOptions,
            t0: float) -> Path:
    """export_bundle's body (inside the thread-count context)."""
    ckpt = load_checkpoint(checkpoint_path)
    out = Path(out_dir) if out_dir is not None else default_out_dir(ckpt.path)
    out = Path(os.path.abspath(out))
    guard_target(out, ckpt.path)
    check_target(out, opts.force)
    tmp, created = make_workdir(out)
    try:
        t1 = time.perf_counter()
        data, calib = build_graphs(ckpt, opts, tmp)
        for g, b in data.items():
            (tmp / f"{g}.onnx").write_bytes(b)
        t2 = time.perf_counter()
        parity = run_parity(data, ckpt, opts, calib.pop("_frames", None))
        t3 = time.perf_counter()
        cost = graph_cost(ckpt.config, opts.height, opts.width)
        t4 = time.perf_counter()
        export_info = {"tool": "dimde-export", "torch": torch.__version__, "onnx": onnx.__version__,
                       "onnxruntime": ort.__version__, "seed": opts.seed, "threads": opts.threads,
                       "time_s": {"load": round(t1 - t0, 3), "graphs": round(t2 - t1, 3),
                                  "parity": round(t3 - t2, 3), "cost": round(t4 - t3, 3),
                                  "total": round(t4 - t0, 3)},
                       "calibration": calib or None}
        manifest = build_manifest(tmp, data, ckpt, opts, parity, export_info, cost)
        (tmp / MANIFEST_NAME).write_text(manifest.to_json(), encoding="utf-8")
        create_sessions(load_bundle(tmp), provider="cpu", threads=1)  # the runtime loader reads it back
        _fsync_dir(tmp)
        commit(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_created(created)
        raise
    return out


def _fsync_dir(folder: Path) -> None:
    """Flush the files of a folder to disk before it is renamed into place."""
    for p in folder.iterdir():
        with open(p, "rb") as f:
            os.fsync(f.fileno())
