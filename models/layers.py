"""Small export-friendly building blocks (zero padding only), disparity mapping and pose matrices."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ConvELU(nn.Module):
    """3x3 conv (zero padding) + ELU, as in the Monodepth2 decoder; keeps the spatial size."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 3, padding=1)
        self.act = nn.ELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, in_ch, H, W] -> [B, out_ch, H, W]."""
        return self.act(self.conv(x))


class ConvBNAct(nn.Sequential):
    """Conv (zero padding) + BatchNorm + optional activation; module names 0, 1, 2."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, groups: int = 1,
                 act: type[nn.Module] | None = nn.ReLU6) -> None:
        layers: list[nn.Module] = [nn.Conv2d(in_ch, out_ch, kernel, stride, kernel // 2, groups=groups, bias=False),
                                   nn.BatchNorm2d(out_ch)]
        if act is not None:
            layers.append(act())
        super().__init__(*layers)


def upsample2(x: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour x2 upsampling: [B, C, H, W] -> [B, C, 2H, 2W]."""
    return F.interpolate(x, scale_factor=2.0, mode="nearest")


def upsample_bilinear(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize with half-pixel centres (align_corners=False, as cv2.INTER_LINEAR): [B, C, h, w] -> size."""
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def disp_to_depth(disp: torch.Tensor, d_min: float, d_max: float) -> torch.Tensor:
    """Sigmoid disparity in [0, 1] -> depth in metres in [d_min, d_max] (Monodepth2 mapping)."""
    # scaled = 1/d_max + (1/d_min - 1/d_max) * disp, depth = 1 / scaled
    scaled = 1.0 / d_max + (1.0 / d_min - 1.0 / d_max) * disp
    return 1.0 / scaled


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices: v [B, 3] -> [B, 3, 3] with skew(v) @ x = v x x."""
    zero = torch.zeros_like(v[:, 0])
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    rows = [torch.stack([zero, -z, y], dim=1), torch.stack([z, zero, -x], dim=1), torch.stack([-y, x, zero], dim=1)]
    return torch.stack(rows, dim=1)


def rot_from_axisangle(axisangle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle [B, 3] (radians, angle = norm) -> rotation matrices [B, 3, 3]."""
    theta2 = (axisangle * axisangle).sum(dim=1)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    # R = I + (sin t / t) K + ((1 - cos t) / t^2) K^2, with K = skew(v); Taylor series near t = 0
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    k = skew(axisangle)
    eye = torch.eye(3, dtype=axisangle.dtype, device=axisangle.device).expand_as(k)
    return eye + a[:, None, None] * k + b[:, None, None] * (k @ k)


def pose_to_matrix(axisangle: torch.Tensor, translation: torch.Tensor, invert: bool = False) -> torch.Tensor:
    """Axis-angle [B, 3] + translation [B, 3] -> 4x4 transforms [B, 4, 4] ([R | t], or its inverse)."""
    rot = rot_from_axisangle(axisangle)
    t = translation.reshape(-1, 3, 1)
    if invert:
        rot = rot.transpose(1, 2)
        t = -(rot @ t)
    top = torch.cat([rot, t], dim=2)
    bottom = torch.zeros_like(top[:, :1, :])
    bottom[:, 0, 3] = 1.0
    return torch.cat([top, bottom], dim=1)


class ExportAdapter(nn.Module):
    """Wraps a net so that forward returns its `forward_export` tuple (the ONNX output order).

    The adapter takes the net's train/eval mode: torch.onnx.export restores the wrapper's mode
    afterwards, and a wrapper left in train mode would switch the net's BatchNorm to batch statistics.
    """

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net
        self.train(net.training)

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Inputs in the net's `input_names` order -> outputs in its `output_names` order."""
        return self.net.forward_export(*inputs)
