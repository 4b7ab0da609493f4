"""Dynamic-object depth net (Paper Sec. 3.1.1): D_dyn = Theta_dyn(M_dyn * I_r) with flow channels."""
from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .decoder import DepthDecoder
from .encoders import build_encoder
from .layers import disp_to_depth


class DynamicDepthNet(nn.Module):
    """Masked image + motion channels -> multi-scale disparity and depth (metres) of moving objects."""

    input_names = ("image", "motion")
    output_names = ("disp", "depth")

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = build_encoder(cfg.dynamic_encoder, 6, cfg.dynamic_encoder_width)
        self.decoder = DepthDecoder(self.encoder.channels, cfg.dynamic_decoder_channels, cfg.full_res_decoder,
                                    cfg.init_disp())

    def forward(self, image_masked: torch.Tensor, motion: torch.Tensor) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        """image_masked [B, 3, H, W] (normalised image x mask), motion [B, 3, H, W] = (u / flow_scale,
        v / flow_scale, mask), u, v in pixels -> dict: disp (4 scales, full res first), depth [B, 1, H, W]."""
        # Paper Sec. 3.1.1: D_dyn = Theta_dyn(M_dyn * I_r), flow cues concatenated to the input
        disps, _ = self.decoder(self.encoder(torch.cat([image_masked, motion], dim=1)))
        return {"disp": disps, "depth": disp_to_depth(disps[0], self.cfg.d_min, self.cfg.d_max)}

    def forward_export(self, image: torch.Tensor, motion: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """ONNX outputs in `output_names` order (disp at full resolution only)."""
        out = self.forward(image, motion)
        return out["disp"][0], out["depth"]
