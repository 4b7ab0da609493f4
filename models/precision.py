"""Mixed precision for training: the nets' forward passes under bf16 autocast, their outputs back in float32
(TrainConfig.amp)."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import torch
from torch import nn

if TYPE_CHECKING:
    from .trainer import TrainConfig


def uses_bf16(cfg: TrainConfig, device_type: str) -> bool:
    """Whether the nets run under bf16 autocast on this device type ("cpu", "cuda")."""
    return cfg.amp == "bf16" or (cfg.amp == "auto" and device_type == "cuda")


def _to_float(out: Any) -> Any:
    """A net's outputs (tensor, or dict / list / tuple of them) with floating tensors cast to float32."""
    if isinstance(out, torch.Tensor):
        return out.float() if out.is_floating_point() else out
    if isinstance(out, dict):
        return {k: _to_float(v) for k, v in out.items()}
    if isinstance(out, (list, tuple)):
        return type(out)(_to_float(v) for v in out)
    return out


NetRunner = Callable[..., Any]


def net_runner(cfg: TrainConfig, device_type: str) -> NetRunner:
    """run(net, *inputs): the net's forward, under bf16 autocast when `uses_bf16` (outputs back in float32,
    so the losses and the warps' geometry stay in full precision), else plain."""
    if not uses_bf16(cfg, device_type):
        return lambda net, *inputs: net(*inputs)

    def run(net: nn.Module, *inputs: torch.Tensor) -> Any:
        with torch.autocast(device_type, dtype=torch.bfloat16):
            out = net(*inputs)
        return _to_float(out)
    return run
