"""Temporal fusion: each frame's depth averaged with the last few frames' depths carried into it.

A frame's net-size depth d_t is noisy from frame to frame (the road just ahead jumps by ~5% between
frames on real clips, while the whole image's median stays within 1%): one scale per frame cannot
remove that. Each earlier frame's depth is carried into the current frame along the flow and the
ego-motion: for a static pixel x of depth d_t(x), X = d_t K^-1 x sits at depth
z(x) = d_t(x) (R K^-1 x)_z + s t_z in the previous camera (X_prev = R X + s t, t the essential
matrix's unit translation, s its length in the depth's units, fitted here), and lands at x + flow(x)
there. An earlier map that says the point was at depth D there says it is at (D - s t_z) / (R K^-1 x)_z
now (independent of d_t's own error).
The fused depth is the mean, in log depth, of d_t and each carried opinion that agrees with it within
`gate` (occlusions, moving objects and depth edges disagree and are left out; moving-object pixels
are never fused).

The output of frame t depends on exactly the `frames` frames before it (their raw depths, flows and
poses), never on the whole clip: a resumed run that replays those frames is byte-identical
(`DepthEngine.history_frames`). Everything runs at the net size (320 x 96: about 2 ms a frame).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .errors import DimdeError
from .motion import EgoMotion

MAX_VOTES = 8000   # pixels voting for the translation's length


@dataclass(frozen=True)
class TemporalConfig:
    """Per-pixel temporal fusion settings (log-depth units for the gate)."""

    enabled: bool = True
    frames: int = 3            # earlier frames fused into each frame (the output depends on these only)
    gate: float = 0.15         # |log D_carried - log d_t| above which a carried depth is not fused
    current_weight: float = 1.0   # weight of the frame's own depth; each carried one weighs 1

    def __post_init__(self) -> None:
        """One-line errors for values that cannot work."""
        if not 0 <= self.frames <= 16:
            raise DimdeError(f"temporal frames must be in 0..16 (got {self.frames})")
        if self.gate <= 0 or self.current_weight <= 0:
            raise DimdeError("temporal gate and current_weight must be > 0")


def _rays(K: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel grid x, y float32 [H, W] (pixels) and K^-1 (x, y, 1) as float32 [3, H, W]."""
    h, w = hw
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    kinv = np.linalg.inv(K).astype(np.float32)
    rays = np.einsum("ij,jhw->ihw", kinv, np.stack([x, y, np.ones_like(x)]))
    return x, y, rays


def _weighted_median(v: np.ndarray, w: np.ndarray) -> float:
    """Median of values v [N] under weights w [N] >= 0."""
    order = np.argsort(v)
    c = np.cumsum(w[order])
    return float(v[order][np.searchsorted(c, 0.5 * c[-1])])


def translation_length(depth: np.ndarray, z_rot: np.ndarray, carried: np.ndarray, t_z: float,
                       ok: np.ndarray) -> float | None:
    """Length s of the translation in the depth's units (metres, model scale) from static pixels.

    depth: d_t float32 [H, W]; z_rot: d_t (R K^-1 x)_z [H, W] (the previous-camera depth without the
    translation); carried: the previous frame's depth at x + flow(x) [H, W]; ok: bool [H, W] pixels to
    use. z_prev = z_rot + s t_z, so each pixel votes (carried - z_rot) / t_z, weighted by 1 / d^2 (the
    depth's error grows with it). 0 when the camera moves sideways (|t_z| < 0.1: the depth barely
    changes); None when fewer than 50 pixels vote (then nothing can be carried over).
    """
    if abs(t_z) < 0.1:
        return 0.0
    idx = np.flatnonzero(ok)
    if len(idx) < 50:
        return None
    idx = idx[:: -(-len(idx) // MAX_VOTES)]                 # a regular subsample: the median needs no more
    votes = (carried.flat[idx] - z_rot.flat[idx]) / t_z
    return max(0.0, _weighted_median(votes.astype(np.float64), 1.0 / np.square(depth.flat[idx].astype(np.float64))))


class TemporalFusion:
    """Per-clip state: the last `frames` frames' log depths carried into the latest frame's grid."""

    def __init__(self, cfg: TemporalConfig) -> None:
        self.cfg = cfg
        self._maps: list[np.ndarray] = []        # float32 [H, W] log depth, newest first; NaN: no opinion
        self._grid: tuple[Any, ...] | None = None  # (K bytes, hw, x, y, rays)

    def reset(self) -> None:
        """Start of a new clip (or a jump in it): nothing carried over."""
        self._maps = []

    def _geometry(self, K: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cached pixel grid and rays for K 3x3 (net pixels) and size hw."""
        key = (np.asarray(K, np.float64).tobytes(), hw)
        if self._grid is None or self._grid[0] != key:
            self._grid = (key, *_rays(np.asarray(K, np.float64), hw))
        return self._grid[1], self._grid[2], self._grid[3]

    def update(self, depth: np.ndarray, flow: np.ndarray | None, mask: np.ndarray | None,
               ego: EgoMotion | None, K: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Fused depth float32 [H, W] (metres, like `depth`) and a record {fused share, frames, s}.

        depth: this frame's depth float32 [H, W] (net size, metres, 0 = invalid); flow float32
        [H, W, 2] (net pixels, cur(x) ~ prev(x + flow(x))) and mask uint8 [H, W] (moving pixels) of
        this frame against the previous one; ego: their relative pose; K: 3x3 net-size intrinsics.
        Without flow or pose (first frame, pose estimation failed) nothing is fused and the history
        starts again from this frame.
        """
        valid = np.isfinite(depth) & (depth > 0)
        logd = np.where(valid, np.log(np.where(valid, depth, 1.0)), np.nan).astype(np.float32)
        still = ego is not None and ego.reason == "camera still"
        if not self.cfg.enabled or self.cfg.frames == 0 or flow is None or ego is None or \
                (ego.R is None and not still) or flow.shape[:2] != depth.shape:
            self._maps = [logd]
            return depth, {"fused": 0.0, "frames": 0, "t_length": None}
        x, y, rays = self._geometry(K, depth.shape)
        R = np.eye(3) if ego.R is None else ego.R
        t = ego.t if ego.mode == "essential" and ego.t is not None else np.zeros(3)
        x2, y2 = x + flow[..., 0], y + flow[..., 1]
        d = np.where(valid, depth, 0.0).astype(np.float32)
        m_z = np.tensordot(R[2].astype(np.float32), rays, axes=1)      # (R K^-1 x)_z
        z_rot = d * m_z
        static = valid & ((mask == 0) if mask is not None else True)
        sampled = [cv2.remap(m, x2, y2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
                   for m in self._maps]
        prev = np.exp(sampled[0]) if sampled else np.zeros_like(d)
        s = translation_length(d, z_rot, prev, float(t[2]), static & np.isfinite(prev) &
                               (np.abs(np.log(np.maximum(prev, 1e-6) / np.maximum(z_rot, 1e-6))) < 4 * self.cfg.gate))
        if s is None:                      # the translation cannot be sized: start again from this frame
            self._maps = [logd]
            return depth, {"fused": 0.0, "frames": 0, "t_length": None}
        shift = np.float32(s * t[2])
        total = np.zeros_like(d)
        count = np.zeros_like(d)
        carried = []
        for m in sampled:
            # an earlier depth D of this point in the previous camera says it is (D - s t_z) / (R K^-1 x)_z now
            now = (np.exp(m) - shift) / m_z
            good = static & np.isfinite(now) & (now > 0.05 * d) & (m_z > 0.1)
            gap = np.log(np.where(good, now, 1.0)).astype(np.float32) - np.where(good, logd, 0.0)
            ok = good & (np.abs(gap) < self.cfg.gate)
            total += np.where(ok, gap, 0.0)
            count += ok
            carried.append(np.where(ok, logd + gap, np.nan).astype(np.float32))
        fused = logd + total / (np.float32(self.cfg.current_weight) + count)
        self._maps = [logd, *carried][: self.cfg.frames]
        out = np.where(valid & (count > 0), np.exp(fused), depth).astype(np.float32)   # unfused: as they were
        share = float((count > 0).sum()) / max(1, int(valid.sum()))
        return out, {"fused": round(share, 4), "frames": len(sampled), "t_length": round(s, 4)}
