"""Relative camera pose net (Monodepth2-style): two stacked frames -> axis-angle + translation."""
from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .encoders import build_encoder


class PoseNet(nn.Module):
    """Frames [B, 6, H, W] (target then source, normalised) -> pose [B, 6] = (axis-angle rad, translation)."""

    input_names = ("frames",)
    output_names = ("pose",)

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.scale = (cfg.pose_rotation_scale, cfg.pose_translation_scale)
        self.encoder = build_encoder(cfg.pose_encoder, 6, cfg.pose_encoder_width)
        c = cfg.pose_channels
        self.decoder = nn.Sequential(
            nn.Conv2d(self.encoder.channels[-1], c, 1), nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=1), nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=1), nn.ReLU(),
            nn.Conv2d(c, 6, 1))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """[B, 6, H, W] -> [B, 6]: axis-angle (radians, [:, :3]) and translation (model units, [:, 3:])."""
        out = self.decoder(self.encoder(frames)[-1])
        raw = out.mean(dim=(2, 3))
        # small initial motions (Monodepth2); translation scaled up to meet the depth scale (ModelConfig)
        return torch.cat([self.scale[0] * raw[:, :3], self.scale[1] * raw[:, 3:]], dim=1)

    def forward_export(self, frames: torch.Tensor) -> tuple[torch.Tensor]:
        """ONNX outputs in `output_names` order."""
        return (self.forward(frames),)


def split_pose(pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose [B, 6] -> (axis-angle [B, 3] radians, translation [B, 3])."""
    return pose[:, :3], pose[:, 3:]
