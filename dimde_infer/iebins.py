"""Iterative elastic bins (IEBins) arithmetic in NumPy: bins, expectation, sigma, elastic update.

The ONNX step graph (`iebins_step.onnx`) maps (context, hidden, centres) to probabilities over the N
bins; everything around it — where the bins are and how they move — lives here, so that dynamic
scale alignment (DSA) can re-align object depth between steps. `dimde_models.iebins_head` holds the
torch twin of these functions; tests check the two agree.

Elastic rule (ours; see docs/ARCHITECTURE.md, "IEBins rule"):
  * step 1 searches a range of width ``init_width_ratio * D0`` centred on the static net's depth D0
    (self-supervised depth has the static net's scale; uniform bins over [d_min, d_max] would give
    6 m wide bins at N = 16, d_max = 100 m);
  * after each step, the next range is centred on the new depth D and has width
    ``w' = min(w, max(kappa * sigma, min_width_ratio * D))``: it narrows where sigma is small and keeps
    its width where sigma is large (the paper's w' = w (1 + kappa sigma) can only widen);
  * ranges are clamped to [d_min, d_max]; N equal bins, centres at the edge midpoints.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IEBinsConfig:
    """Bin arithmetic settings (depths in metres of the model's scale)."""

    n_bins: int = 16
    d_min: float = 0.1
    d_max: float = 100.0
    init_width_ratio: float = 1.0
    kappa: float = 3.0
    min_width_ratio: float = 0.02


def bin_centres(start: np.ndarray, width: np.ndarray, n_bins: int) -> np.ndarray:
    """Centres of N equal bins over [start, start + width]: float32 [1, N, h, w] from [1, 1, h, w]."""
    k = (np.arange(n_bins, dtype=np.float32) + 0.5).reshape(1, n_bins, 1, 1)
    return (start + k * (width / n_bins)).astype(np.float32)


def clamp_range(centre: np.ndarray, width: np.ndarray, cfg: IEBinsConfig) -> tuple[np.ndarray, np.ndarray]:
    """Range of `width` centred on `centre`, shifted/shrunk to lie in [d_min, d_max]: (start, width)."""
    width = np.minimum(width, cfg.d_max - cfg.d_min)
    start = np.clip(centre - 0.5 * width, cfg.d_min, cfg.d_max - width)
    return start.astype(np.float32), width.astype(np.float32)


def initial_bins(depth0: np.ndarray, cfg: IEBinsConfig) -> tuple[np.ndarray, np.ndarray]:
    """First search range around the static depth D0 [1, 1, h, w] (metres): (centres [1, N, h, w], width)."""
    depth0 = np.clip(depth0, cfg.d_min, cfg.d_max).astype(np.float32)
    start, width = clamp_range(depth0, cfg.init_width_ratio * depth0, cfg)
    return bin_centres(start, width, cfg.n_bins), width


def expectation(prob: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth and sigma of a bin distribution: prob, centres [1, N, h, w] -> ([1, 1, h, w], [1, 1, h, w])."""
    # Paper Sec. 3.2.2, regression depth: D_t = sum_n C_n P_n
    depth = np.sum(prob * centres, axis=1, keepdims=True)
    # Paper Sec. 3.2.1, uncertainty: sigma^2 = sum_n (C_n - D)^2 P_n
    var = np.sum(prob * (centres - depth) ** 2, axis=1, keepdims=True)
    return depth.astype(np.float32), np.sqrt(np.maximum(var, 0.0)).astype(np.float32)


def elastic_update(depth: np.ndarray, sigma: np.ndarray, width: np.ndarray,
                   cfg: IEBinsConfig) -> tuple[np.ndarray, np.ndarray]:
    """Next bins centred on depth [1, 1, h, w] with the elastic width rule: (centres [1, N, h, w], width)."""
    depth = np.clip(depth, cfg.d_min, cfg.d_max)
    # Paper Sec. 3.2.1 elastic width (w' = w (1 + kappa sigma)); ours: w' = min(w, max(kappa sigma, r_min D))
    new_width = np.minimum(width, np.maximum(cfg.kappa * sigma, cfg.min_width_ratio * depth))
    start, new_width = clamp_range(depth, new_width, cfg)
    return bin_centres(start, new_width, cfg.n_bins), new_width


def argmax_centre(prob: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Classification depth (paper Sec. 3.2.1, D = C_argmax): the centre of the most probable bin, [1, 1, h, w]."""
    idx = np.argmax(prob, axis=1)[:, None]
    return np.take_along_axis(centres, idx, axis=1).astype(np.float32)
