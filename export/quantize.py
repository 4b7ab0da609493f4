"""Lower-precision graphs: fp16 conversion and static int8 (QDQ) quantisation with real calibration frames.

fp16: weights and activations become float16, the graph's inputs and outputs stay float32 (Cast
nodes at the boundary), with onnxruntime's own converter (`onnxruntime.transformers.float16`,
shipped in the onnxruntime wheel, offline). Resize scales stay float32. onnxruntime's CPU provider
has float16 kernels for only part of the operators; for the others it inserts Cast nodes itself
and runs them in float32 (its InsertCastTransformer), so an fp16 bundle runs, and is checked, on
CPU; on CUDA/TensorRT it runs in float16 throughout.

int8: static QDQ quantisation with `onnxruntime.quantization` (uint8 activations, int8 per-channel
weights, MinMax calibration). Only Conv nodes are quantised: the bin arithmetic of the IEBins step
(sum C P over centres up to d_max = 100 m) and the disparity-to-depth mapping would lose metres if
their Mul/Add/ReduceSum were quantised to 256 levels. Calibration inputs come from real frames
(the user's folder or video) or generator frames, pushed through the fp32 torch nets so the
dynamic net and the IEBins step see the inputs they get at run time.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import onnx
import torch
from torch import nn

from dimde_infer import imaging
from dimde_infer.errors import DimdeError


@dataclass(frozen=True)
class CalibrationConfig:
    """Where calibration frames come from and how many (pixels of the net size)."""

    source: Path | None = None   # folder of images or a video; None: synthetic generator frames
    frames: int = 8              # frames used (consecutive pairs give the motion input)
    iterations: int = 5          # IEBins steps whose inputs calibrate iebins_step
    seed: int = 0                # generator seed when source is None


def to_fp16(model: onnx.ModelProto) -> onnx.ModelProto:
    """Float16 weights/activations with float32 inputs and outputs (Cast at the boundary)."""
    try:
        from onnxruntime.transformers.float16 import convert_float_to_float16
    except ImportError as exc:  # pragma: no cover - part of every onnxruntime wheel we support
        raise DimdeError(f"--fp16 needs onnxruntime.transformers ({exc})") from None
    converted = convert_float_to_float16(model, keep_io_types=True, disable_shape_infer=False)
    topo_sort(converted.graph)  # the converter appends its boundary Casts at the end
    onnx.checker.check_model(converted)
    return converted


def topo_sort(graph: onnx.GraphProto) -> None:
    """Reorder graph.node in place so every node comes after its producers (stable: keeps the order otherwise)."""
    available = {i.name for i in graph.input} | {t.name for t in graph.initializer} | {""}
    pending = list(graph.node)
    ordered: list[onnx.NodeProto] = []
    while pending:
        rest = []
        for node in pending:
            if all(name in available for name in node.input):
                ordered.append(node)
                available.update(node.output)
            else:
                rest.append(node)
        if len(rest) == len(pending):
            raise DimdeError(f"graph {graph.name}: cycle or missing input after fp16 conversion "
                             f"(node {rest[0].name} needs {[n for n in rest[0].input if n not in available]})")
        pending = rest
    copies = [onnx.NodeProto.FromString(n.SerializeToString()) for n in ordered]
    del graph.node[:]
    graph.node.extend(copies)


def normalise_bgr(frame_bgr: np.ndarray, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """Net-size BGR uint8 [H, W, 3] -> float32 [1, 3, H, W] RGB, (x / 255 - mean) / std."""
    rgb = frame_bgr[:, :, ::-1].astype(np.float32).transpose(2, 0, 1)[None] / 255.0
    m = np.asarray(mean, np.float32).reshape(1, 3, 1, 1)
    s = np.asarray(std, np.float32).reshape(1, 3, 1, 1)
    return np.ascontiguousarray((rgb - m) / s, dtype=np.float32)


def resize_to(frame_bgr: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize a BGR uint8 frame to height x width pixels (dimde_infer.imaging.resize)."""
    return imaging.resize(frame_bgr, (height, width))


def generator_frames(height: int, width: int, count: int, seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    """`count` (at least 2) consecutive generator frames, BGR uint8 [height, width, 3], and their K (pixels)."""
    from dimde_synth import SynthConfig, generate

    seq = generate(SynthConfig(height=height, width=width, frames=max(2, count), seed=seed))
    return [np.ascontiguousarray(f) for f in seq.frames], np.asarray(seq.K, np.float64)


def source_frames(path: Path, height: int, width: int, count: int) -> list[np.ndarray]:
    """Up to `count` frames spread over a folder or video, resized to height x width (BGR uint8)."""
    from dimde_infer.sources import SourceOptions, open_source

    probe = open_source(path)
    total = probe.frame_count() or count
    stride = max(1, total // max(count, 1))
    frames = [resize_to(f.image, height, width)
              for f in open_source(path, SourceOptions(stride=stride, max_frames=count))]
    if len(frames) < 1:
        raise DimdeError(f"{path}: no calibration frames could be read")
    return frames


def calibration_frames(cfg: CalibrationConfig, height: int, width: int,
                       K_default: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """BGR uint8 [height, width, 3] calibration frames and their K (pixels): the user's source
    (with K_default, the checkpoint's intrinsics at this size) or the generator (its own K)."""
    if cfg.frames < 1:
        raise DimdeError(f"calibration needs at least 1 frame (got {cfg.frames})")
    if cfg.source is None:
        return generator_frames(height, width, cfg.frames, cfg.seed)
    return source_frames(Path(cfg.source), height, width, cfg.frames), K_default


def motion_feeds(prev_bgr: np.ndarray, cur_bgr: np.ndarray, image: np.ndarray, K: np.ndarray,
                 flow_scale: float) -> dict[str, np.ndarray]:
    """Dynamic-net feeds for one frame: masked image [1,3,H,W] and (u, v, mask) motion [1,3,H,W]."""
    from dimde_infer.motion import MotionConfig, estimate_motion, motion_channels

    res = estimate_motion(prev_bgr, cur_bgr, K, MotionConfig())
    mask = res.mask.astype(np.float32)[None, None]
    # Paper Sec. 3.1.1: D_dyn = Theta_dyn(M_dyn * I_r) with the flow cues as extra channels
    return {"image": np.ascontiguousarray(image * mask, dtype=np.float32),
            "motion": np.ascontiguousarray(motion_channels(res, flow_scale)[None], dtype=np.float32)}


def collect_feeds(nets: Mapping[str, nn.Module], frames: Sequence[np.ndarray], mean: Sequence[float],
                  std: Sequence[float], K: np.ndarray, flow_scale: float, iterations: int,
                  bins_cfg: Any) -> dict[str, list[dict[str, np.ndarray]]]:
    """Inputs each graph sees at run time on these frames (fp32 torch nets): {graph: [feeds, ...]}."""
    from dimde_models import initial_bins, elastic_update

    feeds: dict[str, list[dict[str, np.ndarray]]] = {"static_net": [], "dynamic_net": [], "iebins_step": []}
    for i, frame in enumerate(frames):
        image = normalise_bgr(frame, mean, std)
        feeds["static_net"].append({"image": image})
        if len(frames) > 1:
            prev = frames[i - 1] if i > 0 else frames[1]
            feeds["dynamic_net"].append(motion_feeds(prev, frame, image, K, flow_scale))
        with torch.no_grad():
            out = nets["static_net"](torch.from_numpy(image))
            centres, width = initial_bins(out["depth_lr"], bins_cfg)
            hidden = out["hidden0"]
            for _ in range(max(1, iterations)):
                feeds["iebins_step"].append({"context": out["context"].numpy(), "hidden": hidden.numpy(),
                                             "centres": centres.numpy()})
                res = nets["iebins_step"](out["context"], hidden, centres)
                hidden = res["hidden_out"]
                centres, width = elastic_update(res["depth"], res["sigma"], width, bins_cfg)
    if not feeds["dynamic_net"]:
        image = feeds["static_net"][0]["image"]
        feeds["dynamic_net"].append({"image": image, "motion": np.zeros_like(image)})
    return feeds


class _FeedReader:
    """onnxruntime CalibrationDataReader over a list of feeds dicts."""

    def __init__(self, feeds: Sequence[Mapping[str, np.ndarray]]) -> None:
        self._it: Iterator[Mapping[str, np.ndarray]] = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        """Next feeds dict, or None at the end."""
        item = next(self._it, None)
        return None if item is None else dict(item)

    def rewind(self) -> None:  # pragma: no cover - not used by MinMax calibration
        """Not supported (one pass is enough for MinMax)."""


def to_int8(model: onnx.ModelProto, feeds: Sequence[Mapping[str, np.ndarray]], workdir: Path) -> onnx.ModelProto:
    """Static QDQ int8 (uint8 activations, int8 per-channel weights) of Conv nodes, MinMax-calibrated on feeds."""
    from onnxruntime.quantization import (CalibrationMethod, QuantFormat, QuantType, quantize_static)
    from onnxruntime.quantization.calibrate import CalibrationDataReader
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(_FeedReader, CalibrationDataReader):
        """The feed list as a CalibrationDataReader."""

    if not feeds:
        raise DimdeError("int8 calibration has no input frames")
    fd, src = tempfile.mkstemp(suffix=".onnx", dir=workdir)
    os.close(fd)
    dst = Path(src).with_suffix(".int8.onnx")
    pre = Path(src).with_suffix(".pre.onnx")
    try:
        onnx.save(model, src)
        # onnxruntime's recommended pre-processing: shape inference + basic graph optimisation
        quant_pre_process(src, str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(dst), Reader(feeds), quant_format=QuantFormat.QDQ,
                        op_types_to_quantize=["Conv"], per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax,
                        extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
        quantized = onnx.load(str(dst))
    finally:
        for p in (Path(src), dst, pre, Path(src + "-inferred.onnx"), Path(str(dst) + ".data")):
            if p.exists():
                p.unlink()
        for p in workdir.glob("augmented_model*.onnx"):
            p.unlink()
    onnx.checker.check_model(quantized)
    return quantized
