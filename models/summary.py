"""Parameter and FLOP counts of the nets (forward hooks on conv / linear layers, GRU convs included).

Counted: multiply-accumulates (MACs) of every Conv2d and Linear (the ConvGRU gates are Conv2d);
GFLOPs = 2 x GMACs. Not counted: BatchNorm, activations, pooling, upsampling, softmax and other
element-wise work (a few percent). Run `python -m dimde_models.summary` for the presets.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .dynamic_net import DynamicDepthNet
from .iebins_head import IEBinsStep
from .pose_net import PoseNet
from .static_net import StaticDepthNet


def count_params(module: nn.Module) -> int:
    """Number of parameters (all, trainable or not; buffers excluded)."""
    return sum(p.numel() for p in module.parameters())


def count_macs(module: nn.Module, *inputs: torch.Tensor) -> int:
    """MACs of one forward pass on `inputs` (batch included), summed over Conv2d and Linear layers."""
    total = 0

    def conv_hook(m: nn.Conv2d, _inp: tuple, out: torch.Tensor) -> None:
        nonlocal total
        kh, kw = m.kernel_size
        total += out.numel() * (m.in_channels // m.groups) * kh * kw

    def linear_hook(m: nn.Linear, _inp: tuple, out: torch.Tensor) -> None:
        nonlocal total
        total += out.numel() * m.in_features

    handles = []
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            handles.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.Linear):
            handles.append(m.register_forward_hook(linear_hook))
    try:
        with torch.no_grad():
            module(*inputs)
    finally:
        for h in handles:
            h.remove()
    return total


def _row(net: str, encoder: str, params: int, macs: int, note: str) -> dict:
    """One summary row (params, GMACs, GFLOPs = 2 GMACs, fp32 weight MB)."""
    return {"net": net, "encoder": encoder, "params": params, "weights_mb_fp32": params * 4 / 1e6,
            "gmacs": macs / 1e9, "gflops": 2 * macs / 1e9, "note": note}


def summarize(cfg: ModelConfig, height: int = 192, width: int = 640) -> list[dict]:
    """Per-net params and GFLOPs (batch 1, height x width pixels): static, dynamic, one IEBins step,
    T = cfg.default_iterations steps, pose, and the per-frame runtime total (static + dynamic + T steps)."""
    cfg = cfg.replace(height=height, width=width)
    r, t = cfg.iebins_stride, cfg.default_iterations
    h, w = height // r, width // r
    image = torch.zeros(1, 3, height, width)
    nets = {"static": StaticDepthNet(cfg).eval(), "dynamic": DynamicDepthNet(cfg).eval(),
            "iebins": IEBinsStep(cfg).eval(), "pose": PoseNet(cfg).eval()}
    centres = torch.linspace(1.0, 20.0, cfg.n_bins).reshape(1, -1, 1, 1).expand(1, cfg.n_bins, h, w)
    macs = {
        "static": count_macs(nets["static"], image),
        "dynamic": count_macs(nets["dynamic"], image, image),
        "iebins": count_macs(nets["iebins"], torch.zeros(1, cfg.context_channels, h, w),
                             torch.zeros(1, cfg.hidden_channels, h, w), centres.contiguous()),
        "pose": count_macs(nets["pose"], torch.zeros(1, 6, height, width)),
    }
    params = {k: count_params(v) for k, v in nets.items()}
    size = f"{width}x{height}"
    rows = [
        _row("static_net", cfg.encoder, params["static"], macs["static"], size),
        _row("dynamic_net", cfg.dynamic_encoder, params["dynamic"], macs["dynamic"], size),
        _row("iebins_step", "-", params["iebins"], macs["iebins"], f"1 step at {w}x{h}"),
        _row(f"iebins_x{t}", "-", params["iebins"], t * macs["iebins"], f"{t} steps at {w}x{h}"),
        _row("pose_net", cfg.pose_encoder, params["pose"], macs["pose"], f"{size}, training only"),
    ]
    rows.append(_row("runtime_total", cfg.encoder, params["static"] + params["dynamic"] + params["iebins"],
                     macs["static"] + macs["dynamic"] + t * macs["iebins"], f"static + dynamic + {t} steps"))
    return rows


def format_summary(rows: list[dict]) -> str:
    """Text table of summarize() rows (GFLOPs = 2 x GMACs)."""
    head = f"{'net':<14} {'encoder':<9} {'params':>11} {'MB fp32':>8} {'GMACs':>8} {'GFLOPs':>8}  note"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['net']:<14} {r['encoder']:<9} {r['params']:>11,} {r['weights_mb_fp32']:>8.2f} "
                     f"{r['gmacs']:>8.3f} {r['gflops']:>8.3f}  {r['note']}")
    return "\n".join(lines)


def _main() -> None:
    """Print the summary of both presets with both encoders at 640x192."""
    for preset in ("cpu", "paper"):
        base = ModelConfig.preset(preset)
        for enc in ("mobile", "resnet18"):
            cfg = base.replace(encoder=enc, dynamic_encoder=enc)
            print(f"\npreset {preset}, encoders {enc}:")
            print(format_summary(summarize(cfg)))


if __name__ == "__main__":
    _main()
