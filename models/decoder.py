"""U-Net disparity decoder (Monodepth2-style): 3x3 conv + ELU, nearest x2 upsampling, skips, 4 sigmoid scales."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .layers import ConvELU, upsample2


class DepthDecoder(nn.Module):
    """Decode a 5-level pyramid (strides 2..32) into sigmoid disparity at strides 1, 2, 4, 8.

    `channels[i]` is the width of decoder level i (level i output is at stride 2^i). The decoder
    feature at each level is kept in `forward`'s second return value, so heads can tap it.
    With `full_res=False` the last level stays at stride 2 and the scale-0 disparity is predicted
    as 2x2 sub-pixels (a 3x3 conv to 4 planes + depth-to-space): no feature map at full resolution,
    which is where CPU time goes (the full-resolution 3x3 convs cost more than the whole encoder).
    """

    def __init__(self, enc_channels: tuple[int, ...], channels: tuple[int, ...], full_res: bool = True,
                 init_disp: float | None = None) -> None:
        super().__init__()
        if len(enc_channels) != 5 or len(channels) != 5:
            raise ValueError("DepthDecoder needs 5 encoder levels and 5 decoder widths")
        self.channels = tuple(int(c) for c in channels)
        self.full_res = full_res
        self.pre = nn.ModuleList()   # conv before upsampling (level i, at stride 2^(i+1))
        self.post = nn.ModuleList()  # conv after upsampling + skip (level i, at stride 2^i)
        for i in range(5):
            in_ch = enc_channels[4] if i == 4 else self.channels[i + 1]
            skip = enc_channels[i - 1] if i > 0 else 0
            self.pre.append(ConvELU(in_ch, self.channels[i]))
            self.post.append(ConvELU(self.channels[i] + skip, self.channels[i]) if full_res or i > 0
                             else nn.Identity())
        head0 = 1 if full_res else 4
        self.disp_heads = nn.ModuleList(nn.Conv2d(self.channels[s], head0 if s == 0 else 1, 3, padding=1)
                                        for s in range(4))
        if init_disp is not None:
            if not 0.0 < init_disp < 1.0:
                raise ValueError(f"init_disp must be in (0, 1), got {init_disp}")
            for head in self.disp_heads:  # every pixel starts at the sigmoid disparity init_disp
                nn.init.constant_(head.bias, math.log(init_disp / (1.0 - init_disp)))

    def forward(self, feats: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Pyramid (strides 2..32) -> (disparities in (0, 1) [B, 1, H/2^s, W/2^s] for s = 0..3,
        decoder features for levels 0..4 at strides 1..16; level 0 at stride 2 if not full_res)."""
        x = feats[4]
        levels: list[torch.Tensor] = [x] * 5
        for i in range(4, -1, -1):
            x = self.pre[i](x)
            if i > 0 or self.full_res:
                x = upsample2(x)
            if i > 0:
                x = torch.cat([x, feats[i - 1]], dim=1)
            x = self.post[i](x)
            levels[i] = x
        disps = [torch.sigmoid(self.disp_heads[s](levels[s])) for s in range(4)]
        if not self.full_res:
            disps[0] = F.pixel_shuffle(disps[0], 2)  # [B, 4, H/2, W/2] -> [B, 1, H, W]
        return disps, levels
