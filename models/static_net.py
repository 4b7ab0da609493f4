"""Static-scene depth net (Paper Sec. 3.1: U-Net encoder-decoder, Monodepth2-style) with the IEBins inputs."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .decoder import DepthDecoder
from .encoders import build_encoder
from .layers import disp_to_depth


class StaticDepthNet(nn.Module):
    """Image -> multi-scale disparity, depth (metres), and the context / hidden features for IEBins."""

    input_names = ("image",)
    output_names = ("disp", "depth", "depth_lr", "context", "hidden0")

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = build_encoder(cfg.encoder, 3, cfg.encoder_width)
        self.decoder = DepthDecoder(self.encoder.channels, cfg.decoder_channels, cfg.full_res_decoder,
                                    cfg.init_disp())
        self.level = {4: 2, 8: 3}[cfg.iebins_stride]  # decoder level (and disparity scale) at stride r
        head_in = cfg.decoder_channels[self.level] + self.encoder.channels[self.level - 1] + 1
        # 1x1 heads on [decoder level, encoder skip, disparity] at stride r
        self.context_head = nn.Conv2d(head_in, cfg.context_channels, 1)
        self.hidden_head = nn.Conv2d(head_in, cfg.hidden_channels, 1)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        """Normalised image [B, 3, H, W] -> dict: disp (4 scales, full res first), depth [B, 1, H, W]
        (metres), depth_lr [B, 1, H/r, W/r] (area mean of depth), context [B, Cc, h, w] (ReLU),
        hidden0 [B, Ch, h, w] (tanh)."""
        feats = self.encoder(image)
        disps, levels = self.decoder(feats)
        depth = disp_to_depth(disps[0], self.cfg.d_min, self.cfg.d_max)
        r = self.cfg.iebins_stride
        depth_lr = F.avg_pool2d(depth, kernel_size=r, stride=r)
        tap = torch.cat([levels[self.level], feats[self.level - 1], disps[self.level]], dim=1)
        return {"disp": disps, "depth": depth, "depth_lr": depth_lr,
                "context": torch.relu(self.context_head(tap)), "hidden0": torch.tanh(self.hidden_head(tap))}

    def forward_export(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """ONNX outputs in `output_names` order (disp at full resolution only)."""
        out = self.forward(image)
        return out["disp"][0], out["depth"], out["depth_lr"], out["context"], out["hidden0"]
