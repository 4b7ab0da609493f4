"""Object masks trimmed to their own colours: the static halo a flow mask leaves around a mover is cut off.

Two-frame flow follows an object's motion a little past its silhouette (DIS fits patches, the residual
is judged on blocks, the mask is closed and resized twice on its way to the source size), so a mask of a
car driving beside the camera also covers a band of the road and of the trees behind it: static pixels,
which the depth then pastes the object's depth onto (issue #11, "fewer false objects", "clean object
edges"). Inside the mask the band and the object differ in colour where the flow could not tell them
apart. Per object, a colour model of its core (the mask eroded by `core_frac` of the frame's width:
mostly the object) and one of the ring just outside it (`ring_frac`: not the object) judge each pixel of
the band between core and edge: it stays when the core's model explains it at least as well, and only
what stays connected to the core is kept. A second pass refits both models to that split (the core holds
some halo where the halo is wider than the erosion) and judges every pixel of the mask. Each model is a
mixture of `components` Gaussians in CIE Lab, from k-means (a car is body, glass and lights; its
surroundings road, walls and sky). An object too small for a core is left as it is.

It cures masks that overreach and costs masks that cover only part of their object (the ring then
holds the object's own colours) or objects coloured like their surroundings (a silver car on grey
road): README, "Masks from frames two apart, cut to their own colours", has the figures with and
without it (`--no-trim`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

Mixture = list[tuple[float, np.ndarray, np.ndarray, float]]   # (weight, mean [3], inverse covariance, log det)


@dataclass(frozen=True)
class ColourTrimConfig:
    """Halo trimming settings; lengths as shares of the frame's width, colours in 8-bit CIE Lab units."""

    enabled: bool = True          # --no-trim: off
    core_frac: float = 0.0125     # the core: the object's mask eroded by this (12 px of a 960-px frame)
    ring_frac: float = 0.025      # the surroundings: the ring this far outside the mask
    min_core_px: int = 30         # fewer core (or ring) pixels than this: the object is not trimmed
    components: int = 3           # Gaussians per colour model (k-means; fewer for few pixels)
    colour_floor: float = 4.0     # variance (Lab units squared) added to each Gaussian's covariance
    blur_px: int = 5              # Gaussian blur (odd kernel, px of the working size) before the colours
                                  # are read; 1 = none
    passes: int = 2               # the second refits both models to the first's split
    max_fit_px: int = 2000        # pixels (evenly strided) a colour model is fitted to


def _mixture(x: np.ndarray, cfg: ColourTrimConfig) -> Mixture:
    """Gaussian mixture of colours x float32 [N, 3]: k-means into up to cfg.components clusters (one per
    20 pixels at most), a Gaussian fitted to each, weighted by its share."""
    x = x[::max(1, -(-len(x) // cfg.max_fit_px))]
    k = min(cfg.components, max(1, len(x) // 20))
    labels = np.zeros(len(x), np.int32)
    if k > 1:
        # started from the lightness terciles (k quantile groups): deterministic without OpenCV's global RNG
        start = np.empty(len(x), np.int32)
        start[np.argsort(x[:, 0], kind="stable")] = np.arange(len(x)) * k // len(x)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 1.0)
        labels = cv2.kmeans(np.ascontiguousarray(x, np.float32), k, start[:, None], crit, 1,
                            cv2.KMEANS_USE_INITIAL_LABELS)[1].ravel()
    x64 = x.astype(np.float64)
    n = np.bincount(labels, minlength=k)
    used = np.flatnonzero(n >= 4)
    if used.size == 0:
        return []
    own = (labels[:, None] == used[None]).astype(np.float64)                            # [N, m] one-hot
    means = (own.T @ x64) / n[used, None]                                               # [m, 3]
    d = (x64[None] - means[:, None]) * own.T[:, :, None]                                # [m, N, 3], 0 off-cluster
    # each cluster's sample covariance (n - 1, as np.cov) plus the colour floor
    cov = d.transpose(0, 2, 1) @ d / (n[used] - 1)[:, None, None] + np.eye(3) * cfg.colour_floor
    icov, logdet = np.linalg.inv(cov), np.linalg.slogdet(cov)[1]
    return [(n[j] / len(x), means[i], icov[i], float(logdet[i])) for i, j in enumerate(used)]


def _nll(mix: Mixture, x: np.ndarray) -> np.ndarray:
    """Negative log-likelihood (up to a shared constant) of colours x float32 [N, 3] under a mixture."""
    mu = np.stack([m for _, m, _, _ in mix])                                            # [K, 3]
    icov = np.stack([c for _, _, c, _ in mix])                                          # [K, 3, 3]
    bias = np.array([np.log(w) - 0.5 * logdet for w, _, _, logdet in mix])
    d = x.astype(np.float64)[None] - mu[:, None]                                        # [K, N, 3]
    ll = bias[:, None] - 0.5 * ((d @ icov) * d).sum(axis=2)
    top = ll.max(axis=0)
    return -(top + np.log(np.exp(ll - top).sum(axis=0)))


def _trim_one(obj: np.ndarray, lab: np.ndarray, core_r: int, ring_r: int, cfg: ColourTrimConfig) -> np.ndarray | None:
    """Pixels of one object's mask obj (bool [h, w], its box's crop) that the colours keep, or None when
    the object has too little core or ring to judge; lab float32 [h, w, 3] the crop's colours."""
    inner = cv2.distanceTransform(obj.astype(np.uint8), cv2.DIST_L2, 3)
    outer = cv2.distanceTransform((~obj).astype(np.uint8), cv2.DIST_L2, 3)
    core, ring = inner > core_r, ~obj & (outer <= ring_r)
    if int(core.sum()) < cfg.min_core_px or int(ring.sum()) < cfg.min_core_px:
        return None
    keep, judged, fg, bg = core, obj & ~core, core, ring
    for _ in range(cfg.passes):
        x = lab[judged]
        split = keep & ~judged
        split[judged] = _nll(_mixture(lab[fg], cfg), x) <= _nll(_mixture(lab[bg], cfg), x)
        _, comp = cv2.connectedComponents(split.astype(np.uint8), connectivity=8)
        joined = np.unique(comp[split & core])
        lut = np.zeros(int(comp.max()) + 1, bool)
        lut[joined[joined > 0]] = True
        keep = lut[comp]
        if int(keep.sum()) < cfg.min_core_px:
            return None
        judged, fg, bg = obj, keep, ring | (obj & ~keep)
    return keep


def trim_labels(labels: np.ndarray, frame: np.ndarray, cfg: ColourTrimConfig) -> np.ndarray:
    """Object labels int32 [H, W] (0 static) with each object's static halo cut off by the colours of frame
    BGR uint8 [H, W, 3] (same size); the labels themselves when trimming is off or nothing is labelled."""
    if not cfg.enabled:
        return labels
    h, w = labels.shape
    core_r, ring_r = max(1, round(cfg.core_frac * w)), max(1, round(cfg.ring_frac * w))
    rows, cols = np.flatnonzero(labels.any(axis=1)), np.flatnonzero(labels.any(axis=0))
    if rows.size == 0:
        return labels
    pad = ring_r + cfg.blur_px
    y0, y1 = max(0, int(rows[0]) - pad), min(h, int(rows[-1]) + 1 + pad)     # the objects' box, grown
    x0, x1 = max(0, int(cols[0]) - pad), min(w, int(cols[-1]) + 1 + pad)
    crop = frame[y0:y1, x0:x1]
    if cfg.blur_px > 1:
        crop = cv2.GaussianBlur(crop, (cfg.blur_px, cfg.blur_px), 0)
    lab = cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_BGR2LAB).astype(np.float32)
    sub = labels[y0:y1, x0:x1]
    out = labels.copy()
    for lab_id in np.unique(sub[sub > 0]):
        obj = sub == lab_id
        ys, xs = np.nonzero(obj)
        a0, a1 = max(0, int(ys.min()) - pad), min(sub.shape[0], int(ys.max()) + 1 + pad)
        b0, b1 = max(0, int(xs.min()) - pad), min(sub.shape[1], int(xs.max()) + 1 + pad)
        keep = _trim_one(obj[a0:a1, b0:b1], lab[a0:a1, b0:b1], core_r, ring_r, cfg)
        if keep is not None:
            out[y0 + a0:y0 + a1, x0 + b0:x0 + b1][obj[a0:a1, b0:b1] & ~keep] = 0
    return out
