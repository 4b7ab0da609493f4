"""IEBins refinement head (Paper Sec. 3.2) and the torch twins of dimde_infer.iebins.

`IEBinsStep` is the `iebins_step.onnx` graph: (context, hidden, centres) -> (prob, depth, sigma,
hidden_out). The bin arithmetic around it (`initial_bins`, `elastic_update`, `expectation`) uses
the same formulas as the NumPy runtime (docs/ARCHITECTURE.md, "IEBins rule"); `run_iebins` is the
training-time loop, with the final depth D_final = depth * upsample_bilinear(D_T / depth_lr).
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from dimde_infer.iebins import IEBinsConfig

from .config import ModelConfig
from .layers import upsample_bilinear

_SIGMA_EPS = 1e-12  # keeps d sigma / d var finite at a one-hot distribution; sigma stays exactly 0 there

DSAFn = Callable[[torch.Tensor, int], torch.Tensor]


def _bins_cfg(cfg: ModelConfig | IEBinsConfig) -> IEBinsConfig:
    """The bin settings from either config type."""
    return cfg.iebins_config() if isinstance(cfg, ModelConfig) else cfg


def bin_centres(start: torch.Tensor, width: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Centres of N equal bins over [start, start + width] (metres): [B, 1, h, w] -> [B, N, h, w]."""
    k = (torch.arange(n_bins, dtype=start.dtype, device=start.device) + 0.5).reshape(1, n_bins, 1, 1)
    return start + k * (width / n_bins)


def clamp_range(centre: torch.Tensor, width: torch.Tensor, cfg: IEBinsConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Range of `width` centred on `centre`, shifted/shrunk into [d_min, d_max]: (start, width), [B, 1, h, w]."""
    width = torch.clamp(width, max=cfg.d_max - cfg.d_min)
    start = torch.minimum(torch.clamp(centre - 0.5 * width, min=cfg.d_min), cfg.d_max - width)
    return start, width


def initial_bins(depth0: torch.Tensor, cfg: ModelConfig | IEBinsConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """First search range around the static depth D0 [B, 1, h, w] (metres): (centres [B, N, h, w], width)."""
    bc = _bins_cfg(cfg)
    depth0 = torch.clamp(depth0.detach(), bc.d_min, bc.d_max)
    start, width = clamp_range(depth0, bc.init_width_ratio * depth0, bc)
    return bin_centres(start, width, bc.n_bins), width


def expectation(prob: torch.Tensor, centres: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth (metres) and sigma of a bin distribution: prob, centres [B, N, h, w] -> ([B, 1, h, w], [B, 1, h, w])."""
    # Paper Sec. 3.2.2, regression depth: D_t = sum_n C_n P_n
    depth = torch.sum(prob * centres, dim=1, keepdim=True)
    # Paper Sec. 3.2.1, uncertainty: sigma^2 = sum_n (C_n - D)^2 P_n
    var = torch.clamp(torch.sum(prob * (centres - depth) ** 2, dim=1, keepdim=True), min=0.0)
    return depth, torch.sqrt(var + _SIGMA_EPS) - _SIGMA_EPS ** 0.5


def elastic_update(depth: torch.Tensor, sigma: torch.Tensor, width: torch.Tensor,
                   cfg: ModelConfig | IEBinsConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Next bins centred on depth [B, 1, h, w] (metres) by the elastic width rule: (centres [B, N, h, w], width).

    The bins are detached (no gradient flows through the update), as in IEBins.
    """
    bc = _bins_cfg(cfg)
    depth = torch.clamp(depth.detach(), bc.d_min, bc.d_max)
    # Paper Sec. 3.2.1 elastic width (w' = w (1 + kappa sigma)); ours: w' = min(w, max(kappa sigma, r_min D))
    new_width = torch.minimum(width.detach(), torch.maximum(bc.kappa * sigma.detach(), bc.min_width_ratio * depth))
    start, new_width = clamp_range(depth, new_width, bc)
    return bin_centres(start, new_width, bc.n_bins), new_width


class SepConvGRU(nn.Module):
    """Separable ConvGRU: a 1x5 pass then a 5x1 pass (zero padding), as in IEBins / RAFT."""

    def __init__(self, hidden: int, inp: int) -> None:
        super().__init__()
        self.zr1 = nn.Conv2d(hidden + inp, 2 * hidden, (1, 5), padding=(0, 2))
        self.q1 = nn.Conv2d(hidden + inp, hidden, (1, 5), padding=(0, 2))
        self.zr2 = nn.Conv2d(hidden + inp, 2 * hidden, (5, 1), padding=(2, 0))
        self.q2 = nn.Conv2d(hidden + inp, hidden, (5, 1), padding=(2, 0))

    @staticmethod
    def _gru(h: torch.Tensor, x: torch.Tensor, zr_conv: nn.Conv2d, q_conv: nn.Conv2d) -> torch.Tensor:
        """One GRU update: h' = (1 - z) h + z tanh(Wq [r h, x])."""
        z, r = torch.sigmoid(zr_conv(torch.cat([h, x], dim=1))).chunk(2, dim=1)
        q = torch.tanh(q_conv(torch.cat([r * h, x], dim=1)))
        return (1.0 - z) * h + z * q

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """hidden [B, Ch, h, w], input [B, Cin, h, w] -> new hidden [B, Ch, h, w]."""
        h = self._gru(h, x, self.zr1, self.q1)
        return self._gru(h, x, self.zr2, self.q2)


class IEBinsStep(nn.Module):
    """One IEBins refinement step at 1/r of the net size: probabilities over the current N bins."""

    input_names = ("context", "hidden", "centres")
    output_names = ("prob", "depth", "sigma", "hidden_out")

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        n, cb, ch, ci = cfg.n_bins, cfg.bin_channels, cfg.hidden_channels, cfg.gru_input_channels
        self.bin_encoder = nn.Sequential(nn.Conv2d(2 * n, cb, 3, padding=1), nn.ReLU())
        # 1x1 projection of [bin code, context] to the GRU input (keeps the 1x5 / 5x1 gates small)
        self.input_proj = nn.Sequential(nn.Conv2d(cb + cfg.context_channels, ci, 1), nn.ReLU())
        self.gru = SepConvGRU(ch, ci)
        self.head = nn.Conv2d(ch, n, 3, padding=1)
        # untrained, the head gives uniform bins, so D_1 is the centre of the first range (= D0)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    @staticmethod
    def encode_centres(centres: torch.Tensor) -> torch.Tensor:
        """Bin code [log C_n, log C_n - log mean(C)]: centres [B, N, h, w] (metres) -> [B, 2N, h, w].

        The second half is scale-invariant (the bins' spacing relative to their centre)."""
        log_c = torch.log(centres)
        return torch.cat([log_c, log_c - torch.log(centres.mean(dim=1, keepdim=True))], dim=1)

    def forward(self, context: torch.Tensor, hidden: torch.Tensor, centres: torch.Tensor) -> dict[str, torch.Tensor]:
        """context [B, Cc, h, w], hidden [B, Ch, h, w], centres [B, N, h, w] (metres) -> dict prob [B, N, h, w]
        (softmax over bins), depth [B, 1, h, w] (metres), sigma [B, 1, h, w] (metres), hidden_out [B, Ch, h, w]."""
        x = self.input_proj(torch.cat([self.bin_encoder(self.encode_centres(centres)), context], dim=1))
        hidden_out = self.gru(hidden, x)
        prob = torch.softmax(self.head(hidden_out), dim=1)
        depth, sigma = expectation(prob, centres)
        return {"prob": prob, "depth": depth, "sigma": sigma, "hidden_out": hidden_out}

    def forward_export(self, context: torch.Tensor, hidden: torch.Tensor,
                       centres: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """ONNX outputs in `output_names` order."""
        out = self.forward(context, hidden, centres)
        return out["prob"], out["depth"], out["sigma"], out["hidden_out"]


def run_iebins(step: IEBinsStep, context: torch.Tensor, hidden0: torch.Tensor, depth_lr: torch.Tensor,
               depth_full: torch.Tensor, T: int, cfg: ModelConfig | IEBinsConfig,
               dsa_fn: DSAFn | None = None) -> dict[str, torch.Tensor | list[torch.Tensor]]:
    """Run T refinement steps (docs/ARCHITECTURE.md "IEBins rule"); depths in metres.

    depth_lr [B, 1, h, w] and depth_full [B, 1, H, W] come from the static net. `dsa_fn(D, t)`, if
    given, re-aligns the step-t depth [B, 1, h, w] inside dynamic objects before the bins move.
    Returns dict: depths, sigmas, probs, centres (lists over steps, at h x w; centres are those each
    step searched), depth_lr_final (D_T [B, 1, h, w]) and depth [B, 1, H, W]
    = depth_full * upsample_bilinear(D_T / depth_lr); T = 0 gives depth_full.
    """
    if T < 0:
        raise ValueError(f"IEBins iterations must be >= 0, got {T}")
    centres, width = initial_bins(depth_lr, cfg)
    hidden = hidden0
    depth_t = depth_lr
    out: dict[str, list[torch.Tensor]] = {"depths": [], "sigmas": [], "probs": [], "centres": []}
    for t in range(T):
        res = step(context, hidden, centres)
        depth_t, sigma, hidden = res["depth"], res["sigma"], res["hidden_out"]
        if dsa_fn is not None:
            depth_t = dsa_fn(depth_t, t)
        for key, value in (("depths", depth_t), ("sigmas", sigma), ("probs", res["prob"]), ("centres", centres)):
            out[key].append(value)
        centres, width = elastic_update(depth_t, sigma, width, cfg)
    if T == 0:
        final = depth_full
    else:
        # docs/ARCHITECTURE.md IEBins rule 3: D_final = depth * upsample_bilinear(D_T / depth_lr)
        final = depth_full * upsample_bilinear(depth_t / depth_lr, tuple(depth_full.shape[-2:]))
    return {**out, "depth_lr_final": depth_t, "depth": final}
