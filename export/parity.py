"""Parity of exported graphs: onnxruntime (CPU) against the PyTorch modules they came from.

Relative error, as recorded in the manifest and compared with the tolerances, is per output:

    max_rel = max |onnx - torch| / (max |torch| + 1e-6)

i.e. the largest absolute deviation relative to the output's own range (not per element: a
per-element ratio explodes where the reference crosses zero, e.g. the context features after ReLU).
For int8 bundles the per-pixel relative depth error |d_int8 - d_fp32| / d_fp32 (depth in metres,
always >= d_min > 0) is summarised by its median and 99th percentile.

Checked per graph on (a) random inputs and (b) a frame of the synthetic generator, and end to end:
static net -> T IEBins steps -> final depth, where the ONNX side is the NumPy loop of
`dimde_infer.iebins` around `iebins_step.onnx` and the torch side is `dimde_models.run_iebins`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import cv2
import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from dimde_infer.errors import DimdeError
from dimde_infer.iebins import IEBinsConfig, elastic_update, initial_bins

REL_EPS = 1e-6
RELATIVE_ERROR_DEFINITION = ("max|onnx - ref| / (max|ref| + 1e-6), per output; ref = the torch module in "
                             "float64; the gate is max(tolerance, 2 x torch fp32's own error vs float64)")


@dataclass(frozen=True)
class ParityTolerance:
    """Largest accepted relative error (see module docstring) per graph precision."""

    fp32: float = 1e-4
    fp16: float = 1e-2
    int8: float | None = None  # int8 is reported (median / p99 depth error), not gated
    rounding_factor: float = 2.0  # also accept up to this many times torch fp32's own error vs float64

    def limit(self, precision: str) -> float | None:
        """Tolerance for a precision name ('fp32', 'fp16', 'int8')."""
        return {"fp32": self.fp32, "fp16": self.fp16, "int8": self.int8}[precision]


def error_stats(onnx_out: np.ndarray, torch_out: np.ndarray) -> dict[str, float]:
    """Max abs and max relative error of one output (any shape, float): {'max_abs', 'max_rel'}."""
    a = np.asarray(onnx_out, dtype=np.float64)
    b = np.asarray(torch_out, dtype=np.float64)
    if a.shape != b.shape:
        raise DimdeError(f"parity: output shape {a.shape} differs from torch's {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return {"max_abs": float("inf"), "max_rel": float("inf")}
    diff = float(np.max(np.abs(a - b))) if a.size else 0.0
    return {"max_abs": diff, "max_rel": diff / (float(np.max(np.abs(b))) + REL_EPS) if b.size else 0.0}


def depth_error_quantiles(depth: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Per-pixel relative depth error |d - ref| / ref (metres, ref > 0): median, p99 and max."""
    rel = np.abs(depth.astype(np.float64) - reference.astype(np.float64)) / np.maximum(reference, 1e-6)
    if not np.all(np.isfinite(rel)):
        return {"median_rel": float("inf"), "p99_rel": float("inf"), "max_rel": float("inf")}
    return {"median_rel": float(np.median(rel)), "p99_rel": float(np.percentile(rel, 99)),
            "max_rel": float(rel.max())}


def torch_outputs(net: nn.Module, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    """Run a net's `forward_export` on NumPy feeds (in its input_names order): outputs in ONNX order."""
    args = [torch.from_numpy(np.ascontiguousarray(feeds[n])) for n in net.input_names]
    with torch.no_grad():
        outs = net.forward_export(*args)
    return [o.detach().cpu().numpy() for o in outs]


def torch_outputs_f64(net: nn.Module, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    """The same module evaluated in float64 (a copy): the exact function the fp32 graphs approximate."""
    import copy

    net64 = copy.deepcopy(net).double()
    args = [torch.from_numpy(np.ascontiguousarray(feeds[n], dtype=np.float64)) for n in net.input_names]
    with torch.no_grad():
        outs = net64.forward_export(*args)
    return [o.detach().cpu().numpy() for o in outs]


def graph_parity(session: ort.InferenceSession, net: nn.Module,
                 feeds: Mapping[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Errors of every output of one graph on one set of feeds: {output: {'max_abs', 'max_rel', ...}}.

    A trained net in fp32 can round differently in PyTorch and onnxruntime by more than 1e-4 of the
    output range (measured: 1.1e-4 between torch fp32 and float64 on a trained dynamic net, while
    onnxruntime was 6.6e-5 from float64). So both are compared with the float64 evaluation of the
    module: `max_rel` is onnxruntime's error against it, `torch_fp32_max_rel` torch fp32's own, and
    `vs_torch_fp32_max_rel` the direct onnxruntime-vs-torch figure (reported, not gated).
    """
    got = session.run(None, {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in feeds.items()})
    ref32 = torch_outputs(net, feeds)
    ref64 = torch_outputs_f64(net, feeds)
    report = {}
    for name, g, r32, r64 in zip(net.output_names, got, ref32, ref64):
        stats = error_stats(g, r64)
        stats["torch_fp32_max_rel"] = error_stats(r32, r64)["max_rel"]
        stats["vs_torch_fp32_max_rel"] = error_stats(g, r32)["max_rel"]
        report[name] = stats
    return report


def upsample_ratio(depth_full: np.ndarray, depth_t: np.ndarray, depth_lr: np.ndarray) -> np.ndarray:
    """IEBins rule 3, D_final = depth * upsample_bilinear(D_T / depth_lr): float32 [1, 1, H, W] (metres)."""
    height, width = depth_full.shape[-2:]
    ratio = (depth_t / depth_lr)[0, 0].astype(np.float32)
    up = cv2.resize(ratio, (width, height), interpolation=cv2.INTER_LINEAR)  # half-pixel centres
    return (depth_full * up[None, None]).astype(np.float32)


def ort_iebins_loop(step: ort.InferenceSession, context: np.ndarray, hidden0: np.ndarray,
                    depth_lr: np.ndarray, depth_full: np.ndarray, iterations: int,
                    cfg: IEBinsConfig) -> dict[str, Any]:
    """The runtime's T-step loop in NumPy around iebins_step.onnx: D_T [1,1,h,w] and final depth [1,1,H,W]."""
    centres, width = initial_bins(depth_lr, cfg)
    hidden, depth_t = hidden0, depth_lr
    inputs: list[dict[str, np.ndarray]] = []
    for _ in range(iterations):
        feeds = {"context": context, "hidden": hidden, "centres": centres}
        inputs.append(feeds)
        _prob, depth_t, sigma, hidden = step.run(None, feeds)
        # IEBins rule 2: w' = min(w, max(kappa sigma, r_min D)), centred on D_t
        centres, width = elastic_update(depth_t, sigma, width, cfg)
    final = depth_full if iterations == 0 else upsample_ratio(depth_full, depth_t, depth_lr)
    return {"depth_lr_final": depth_t, "depth": final, "step_inputs": inputs}


def torch_iebins_loop(static_net: nn.Module, step_net: nn.Module, image: np.ndarray, iterations: int,
                      cfg: IEBinsConfig) -> dict[str, Any]:
    """Reference: torch static net + dimde_models.run_iebins on a normalised image [1, 3, H, W]."""
    from dimde_models import run_iebins

    with torch.no_grad():
        out = static_net(torch.from_numpy(image))
        res = run_iebins(step_net, out["context"], out["hidden0"], out["depth_lr"], out["depth"],
                         iterations, cfg)
    return {"depth_lr_final": res["depth_lr_final"].numpy(), "depth": res["depth"].numpy(),
            "static": {k: out[k].numpy() for k in ("depth", "depth_lr", "context", "hidden0")}}


def ort_pipeline(sessions: Mapping[str, ort.InferenceSession], image: np.ndarray, iterations: int,
                 cfg: IEBinsConfig) -> dict[str, Any]:
    """ONNX side end to end: static_net.onnx on the image, then the NumPy loop (no dynamic objects)."""
    _disp, depth, depth_lr, context, hidden0 = sessions["static_net"].run(None, {"image": image})
    return ort_iebins_loop(sessions["iebins_step"], context, hidden0, depth_lr, depth, iterations, cfg)


def loop_parity(sessions: Mapping[str, ort.InferenceSession], nets: Mapping[str, nn.Module],
                image: np.ndarray, iterations: int, cfg: IEBinsConfig) -> dict[str, Any]:
    """End-to-end errors of D_T and the final depth (ONNX + NumPy loop vs torch run_iebins)."""
    got = ort_pipeline(sessions, image, iterations, cfg)
    ref = torch_iebins_loop(nets["static_net"], nets["iebins_step"], image, iterations, cfg)
    return {"iterations": iterations,
            "depth_lr_final": error_stats(got["depth_lr_final"], ref["depth_lr_final"]),
            "depth": error_stats(got["depth"], ref["depth"]),
            "depth_quantiles": depth_error_quantiles(got["depth"], ref["depth"])}


def worst(report: Mapping[str, Any], path: str = "") -> tuple[str, float, float]:
    """Largest max_rel anywhere in a nested parity report: (where, max_rel, max_abs)."""
    best = ("", -1.0, 0.0)
    for key, value in report.items():
        if not isinstance(value, Mapping):
            continue
        where = f"{path}/{key}" if path else str(key)
        if "max_rel" in value and "max_abs" in value:
            cand = (where, float(value["max_rel"]), float(value["max_abs"]))
        else:
            cand = worst(value, where)
        if cand[1] > best[1] or not np.isfinite(cand[1]):
            best = cand
            if not np.isfinite(cand[1]):
                return best
    return best


def enforce(report: Mapping[str, Any], precision: str, tol: ParityTolerance) -> None:
    """DimdeError naming the graph/output and how far off it is, if a tolerance is exceeded or NaN/inf."""
    where, rel, abs_err = worst(report)
    if not np.isfinite(rel):
        raise DimdeError(f"parity check failed: {where} gives NaN/inf in onnxruntime ({precision}); "
                         f"bundle not written")
    limit = tol.limit(precision)
    if limit is None:
        return
    for where, entry in _entries(report):
        # the gate: no worse than the tolerance, or than twice torch fp32's own rounding error
        entry_limit = max(limit, tol.rounding_factor * float(entry.get("torch_fp32_max_rel", 0.0)))
        if float(entry["max_rel"]) > entry_limit:
            raise DimdeError(f"parity check failed: {where} is off by {float(entry['max_rel']):.2e} relative "
                             f"(max abs {float(entry['max_abs']):.2e}), limit {entry_limit:.2e} for "
                             f"{precision}; bundle not written (--parity-tol accepts more)")


def _entries(report: Mapping[str, Any], path: str = "") -> list[tuple[str, Mapping[str, Any]]]:
    """Every (where, {'max_abs', 'max_rel', ...}) leaf of a nested parity report."""
    out: list[tuple[str, Mapping[str, Any]]] = []
    for key, value in report.items():
        if not isinstance(value, Mapping):
            continue
        where = f"{path}/{key}" if path else str(key)
        if "max_rel" in value and "max_abs" in value:
            out.append((where, value))
        else:
            out.extend(_entries(value, where))
    return out

