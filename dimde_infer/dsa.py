"""Dynamic scale alignment (DSA): one depth scale per moving object, fitted to the static scene around it.

Paper Sec. 3.4: D_aligned(o) = beta_o D_dyn(o), where beta_o minimises the discrepancy between
beta_o D_dyn(o) and the static depth of the nearby static region.

Ours, closed form per object (NumPy + OpenCV, no torch):
  * support ring: the pixels within ``gap_px + ring_px`` of the object but more than ``gap_px`` from
    it (the gap skips the blurred depth right at the boundary), minus every object, with a valid
    static depth;
  * border band: the object's pixels within ``band_px`` of its boundary, with a valid dynamic depth;
  * each ring pixel is paired with its nearest band pixel; the log ratio
    ``r = log D_static(ring) - log D_dyn(band)`` is the per-pair scale;
  * ground contact: ring pixels below and beside the lower third of the object (where an object stands
    on the ground, the ground there has the object's depth) get ``bottom_weighting`` times the weight of
    the rest (the ring above an object sees the background behind it);
  * ground contact first: where the object stands on the ground, the ground pixels just below its
    lowest pixel in each column (``gap_px`` + 1 .. ``gap_px`` + ``contact_px`` rows down) have the depth
    of that lowest pixel. With at least ``min_contact`` such pairs and a consistent spread, beta comes
    from them alone (``support`` = "contact"); otherwise from the whole ring as below (the ring above
    and beside an object mostly sees the farther background, which biases beta up);
  * log beta = weighted median of r, refined by a few IRLS iterations with Huber weights, scale from
    the weighted MAD; beta is clamped to [beta_min, beta_max] (the training loss uses the clamped value);
  * fallback (keep the static depth, beta None, a reason): too little support, support too
    inconsistent (robust spread of r above ``max_support_spread``), no valid depth, (at run time,
    `align_objects`) a scale that hit the bounds, or (`keep_unless_hole`, the runtime's default) a static
    depth that is no hole behind the aligned one.

The runtime calls `align_objects` at net size at the end (and, with `dsa_between_steps`, at 1/8 of it
between IEBins steps: `DSAConfig.scaled(1 / 8)`; ring, gap and band widths in pixels scale with the size).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .errors import DimdeError

_MAD_TO_SIGMA = 1.4826


# DSAConfig's widths are pixels of an image this wide; training and run time scale them to the array's width
DSA_REFERENCE_WIDTH = 640


@dataclass(frozen=True)
class DSAConfig:
    """DSA settings; widths and areas in pixels of the working resolution (net size by default)."""

    ring_px: int = 6                  # support ring width (px)
    gap_px: int = 1                   # gap between object and ring (px), skips boundary blur
    band_px: int = 3                  # object border band width (px)
    bottom_weighting: float = 4.0     # weight of ground-contact ring pixels vs the rest (1 = uniform)
    min_support: int = 24             # fewest valid ring pixels (px) for a fit
    max_support_spread: float = 0.35  # robust spread (1.4826 MAD) of log ratios above which the fit is rejected
    beta_min: float = 0.2
    beta_max: float = 5.0
    irls_iters: int = 3               # Huber IRLS iterations after the weighted median
    huber_k: float = 1.345            # Huber threshold in units of the robust spread
    contact_px: int = 3               # ground rows below the object's lowest pixel per column (px)
    min_contact: int = 8              # fewest ground-contact pairs for a contact fit
    max_contact_spread: float = 0.6   # robust spread of contact log ratios above which the ring is used
    # the contact samples moved back to the object's foot along the road plane (its horizon; the runtime
    # gives it where it finds the plane, `contact_log_ratios`); False (default): the samples as they are.
    # Off by default: on the tune seeds it pays only with a hole-rule tolerance lower than the default's
    # (oracle masks; flat with the engine's), and at such a tolerance it pasted the dynamic net's poor
    # real-footage depth on twice the objects of the KITTI drive (README, "DSA")
    foot_horizon: bool = False

    def scaled(self, factor: float) -> "DSAConfig":
        """The same settings for an array `factor` times the size (e.g. 1/8): widths x factor, areas x factor^2."""
        if factor <= 0:
            raise ValueError(f"scale factor must be positive, got {factor}")
        return replace(self,
                       ring_px=max(1, int(round(self.ring_px * factor))),
                       gap_px=max(0, int(round(self.gap_px * factor))),
                       band_px=max(1, int(round(self.band_px * factor))),
                       contact_px=max(1, int(round(self.contact_px * factor))),
                       min_contact=max(2, int(round(self.min_contact * factor))),
                       min_support=max(4, int(round(self.min_support * factor * factor))))

    def crop_margin(self) -> int:
        """Pixels around an object's bounding box that its fit reads (ring, gap, contact rows): exact crops."""
        return self.gap_px + max(self.ring_px, self.contact_px) + 1


@dataclass(frozen=True)
class ObjectScale:
    """Scale fitted for one object: beta (None on fallback), support (ring pixels used), fallback reason."""

    label: int
    beta: float | None
    support: int
    fallback: str | None
    spread: float | None = None       # robust spread of the log ratios (1.4826 weighted MAD)
    clamped: bool = False             # beta hit [beta_min, beta_max]
    cue: str | None = None            # "contact" (ground below the object) or "ring"


def _valid(depth: np.ndarray) -> np.ndarray:
    """Pixels with a finite, positive depth: bool, same shape."""
    return np.isfinite(depth) & (depth > 0)


def _disk(radius: int) -> np.ndarray:
    """Elliptic structuring element of radius `radius` pixels ((2r+1) x (2r+1))."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def support_ring(obj_mask: np.ndarray, others_mask: np.ndarray, cfg: DSAConfig) -> np.ndarray:
    """Ring of static pixels around the object: bool [H, W], width ring_px after a gap of gap_px (pixels)."""
    obj = obj_mask.astype(np.uint8)
    outer = cv2.dilate(obj, _disk(cfg.gap_px + cfg.ring_px))
    inner = cv2.dilate(obj, _disk(cfg.gap_px)) if cfg.gap_px > 0 else obj
    return (outer > 0) & (inner == 0) & ~others_mask.astype(bool)


def border_band(obj_mask: np.ndarray, cfg: DSAConfig) -> np.ndarray:
    """Object pixels within band_px of its boundary: bool [H, W] (the image edge does not count as boundary)."""
    obj = obj_mask.astype(np.uint8)
    core = cv2.erode(obj, _disk(cfg.band_px), borderType=cv2.BORDER_REPLICATE)
    return (obj > 0) & (core == 0)


def ground_contact(obj_mask: np.ndarray) -> np.ndarray:
    """Rows at or below the top of the object's lower third: bool [H, 1] (broadcasts over columns)."""
    rows = np.flatnonzero(obj_mask.any(axis=1))
    h = obj_mask.shape[0]
    if rows.size == 0:
        return np.zeros((h, 1), dtype=bool)
    top, bottom = rows[0], rows[-1]
    start = bottom - (bottom - top + 1) / 3.0
    return (np.arange(h) > start)[:, None]


def contact_log_ratios(depth_static: np.ndarray, depth_dyn: np.ndarray, obj: np.ndarray, others: np.ndarray,
                       cfg: DSAConfig, horizon: np.ndarray | None = None) -> np.ndarray:
    """log D_static(ground below) - log D_dyn(object's lowest pixel), one per valid (column, row below)
    pair: float64 [N]. depth float [H, W] metres; obj, others bool [H, W]; horizon float [W]: the row
    (pixels of this array) of the road plane's vanishing line in each column, or None.

    The ground k = gap_px + 1 .. gap_px + contact_px rows below the contact row is nearer than the
    contact point: on a ground plane depth goes as 1 / (rows below the horizon), and the object's foot
    is the lower edge of its lowest pixel (half a row below that pixel's centre). Given the horizon, each
    sample is moved back to the foot by that ratio, log((b + k) / (b + 0.5)) for a lowest pixel b rows
    below the horizon, and pairs whose lowest pixel is not a row below the horizon (not standing on this
    plane) are left out; without it the samples are used as they are, and beta comes out low (the object
    too near) by about (k - 0.5) / b: held-out generator streets with oracle masks, median |log error|
    of beta 0.086 -> 0.046 (vehicles), 0.099 -> 0.066 (targets). A slope fitted to the static depth just
    below each object instead (an earlier version) halved the share of consistent fits: the net's depth
    there is not plane-like, and the horizon comes from the whole road's plane.
    """
    h = obj.shape[0]
    cols = np.flatnonzero(obj.any(axis=0))
    if cols.size == 0:
        return np.zeros(0)
    bottom = h - 1 - np.argmax(obj[::-1, cols], axis=0)           # lowest object row per column
    d_obj = depth_dyn[bottom, cols].astype(np.float64)
    out = []
    for k in range(cfg.gap_px + 1, cfg.gap_px + cfg.contact_px + 1):
        rows = bottom + k
        inside = rows < h
        r, c, d = rows[inside], cols[inside], d_obj[inside]
        ds = depth_static[r, c].astype(np.float64)
        ok = ~obj[r, c] & ~others[r, c] & np.isfinite(ds) & (ds > 0) & np.isfinite(d) & (d > 0)
        lr = np.log(ds[ok]) - np.log(d[ok])
        if horizon is not None:
            below = (r - k)[ok] - horizon[c[ok]]          # the lowest pixel's rows below the horizon
            keep = below >= 1.0
            lr = lr[keep] + np.log((below[keep] + k) / (below[keep] + 0.5))   # ground at b + k -> foot at b + 0.5
        out.append(lr)
    return np.concatenate(out) if out else np.zeros(0)


def _nearest_band_values(band: np.ndarray, values: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """For each ring pixel (row-major order), `values` at the nearest band pixel: float [n_ring]."""
    src = np.where(band, 0, 255).astype(np.uint8)
    _, nearest = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(nearest.max()) + 1, dtype=np.float64)
    lut[nearest[band]] = values[band]
    return lut[nearest[ring]]


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    """Weighted median of x [N] with weights w [N] >= 0 (sum > 0)."""
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def robust_log_scale(r: np.ndarray, w: np.ndarray, cfg: DSAConfig) -> tuple[float, float]:
    """Robust location of log ratios r [N] with weights w [N]: (mu, spread), both in log units."""
    mu = _weighted_median(r, w)
    spread = _MAD_TO_SIGMA * _weighted_median(np.abs(r - mu), w)
    scale = max(spread, 1e-3)
    for _ in range(cfg.irls_iters):
        # Huber IRLS: weight 1 inside k * scale, k * scale / |e| outside
        e = np.abs(r - mu) / (cfg.huber_k * scale)
        hw = w / np.maximum(e, 1.0)
        mu = float(np.sum(hw * r) / np.sum(hw))
    return mu, spread


def fit_beta(depth_static: np.ndarray, depth_dyn: np.ndarray, obj_mask: np.ndarray,
             others_mask: np.ndarray, cfg: DSAConfig, label: int = 1,
             horizon: np.ndarray | None = None) -> ObjectScale:
    """Scale beta for one object from float [H, W] static/dynamic depth (metres) and bool masks [H, W];
    horizon float [W] (rows of the road's vanishing line, `contact_log_ratios`) or None."""
    obj = obj_mask.astype(bool)
    ring = support_ring(obj, others_mask, cfg) & _valid(depth_static)
    band = border_band(obj, cfg) & _valid(depth_dyn)
    support = int(ring.sum())
    if not band.any():
        return ObjectScale(label, None, support, "no valid dynamic depth on the object border")
    if support < cfg.min_support:
        return ObjectScale(label, None, support, f"support too small ({support} < {cfg.min_support} px)")
    # Paper Sec. 3.4: beta_o minimises |beta_o D_dyn(o) - D_static(nearby static)|; ours in log space,
    # on the ground-contact pairs when there are enough of them and they agree, else on the ring
    r = contact_log_ratios(depth_static, depth_dyn, obj, others_mask.astype(bool), cfg, horizon)
    cue = "contact"
    mu, spread = robust_log_scale(r, np.ones_like(r), cfg) if r.size >= cfg.min_contact else (np.nan, np.inf)
    if not np.isfinite(mu) or spread > cfg.max_contact_spread:
        cue = "ring"
        dyn_pair = _nearest_band_values(band, depth_dyn.astype(np.float64), ring)
        r = np.log(depth_static[ring].astype(np.float64)) - np.log(dyn_pair)
        w = np.where(np.broadcast_to(ground_contact(obj), obj.shape)[ring], cfg.bottom_weighting, 1.0)
        mu, spread = robust_log_scale(r, w, cfg)
    if not np.isfinite(mu) or (cue == "ring" and spread > cfg.max_support_spread):
        return ObjectScale(label, None, support, f"support inconsistent (spread {spread:.2f} > "
                           f"{cfg.max_support_spread:.2f})", spread=float(spread))
    beta = float(np.exp(mu))
    clamped = not (cfg.beta_min <= beta <= cfg.beta_max)
    beta = float(np.clip(beta, cfg.beta_min, cfg.beta_max))
    return ObjectScale(label, beta, support, None, spread=float(spread), clamped=clamped, cue=cue)


def _as_2d(a: np.ndarray, name: str) -> np.ndarray:
    """[H, W] view of an [H, W] or [1, 1, H, W] array."""
    a = np.asarray(a)
    if a.ndim == 4 and a.shape[:2] == (1, 1):
        return a[0, 0]
    if a.ndim != 2:
        raise ValueError(f"{name} must be [H, W] or [1, 1, H, W], got shape {a.shape}")
    return a


def object_crop(obj: np.ndarray, margin: int) -> tuple[slice, slice]:
    """Bounding box of a bool mask [H, W] grown by `margin` pixels and clipped: (rows, cols) slices."""
    rows, cols = np.flatnonzero(obj.any(axis=1)), np.flatnonzero(obj.any(axis=0))
    h, w = obj.shape
    return (slice(max(0, rows[0] - margin), min(h, rows[-1] + margin + 1)),
            slice(max(0, cols[0] - margin), min(w, cols[-1] + margin + 1)))


def align_objects(depth_static: np.ndarray, depth_dyn: np.ndarray, labels: np.ndarray,
                  cfg: DSAConfig, horizon: np.ndarray | None = None) -> tuple[np.ndarray, list[ObjectScale]]:
    """Static depth with each object replaced by beta D_dyn: (float32, same shape as depth_static; scales).

    depth_static, depth_dyn: float [H, W] or [1, 1, H, W] (metres); labels int [H, W] or [1, 1, H, W]
    (0 = static, k = object k); horizon float [W]: the road's vanishing line's row per column (pixels of
    these arrays) for the ground-contact samples (`contact_log_ratios`), or None. Objects that fall
    back, or whose scale hits the bounds, keep the static depth; invalid dynamic depth (NaN, inf, <= 0)
    inside an object keeps the static depth there too.
    """
    ds, dd, lab = _as_2d(depth_static, "depth_static"), _as_2d(depth_dyn, "depth_dyn"), _as_2d(labels, "labels")
    if ds.shape != dd.shape or ds.shape != lab.shape:
        raise ValueError(f"shapes differ: static {ds.shape}, dynamic {dd.shape}, labels {lab.shape}")
    out = ds.astype(np.float32, copy=True)
    any_obj = lab > 0
    dyn_ok = _valid(dd)
    margin = cfg.crop_margin()
    scales: list[ObjectScale] = []
    for k in np.unique(lab[any_obj]):
        obj = lab == k
        rs, cs = object_crop(obj, margin)
        o = obj[rs, cs]
        hz = None if horizon is None else horizon[cs] - rs.start
        s = fit_beta(ds[rs, cs], dd[rs, cs], o, any_obj[rs, cs] & ~o, cfg, label=int(k), horizon=hz)
        if s.clamped:
            # the dynamic net's depth of this object is off by more than the bounds allow: the bound would
            # paste a wrong depth (a lorry alongside at 24 m), so the object keeps the static depth (the
            # training loss still uses the bounded scale, to pull the dynamic net towards the scene)
            s = replace(s, beta=None, fallback=f"scale outside [{cfg.beta_min}, {cfg.beta_max}]")
        scales.append(s)
        if s.beta is not None:
            # Paper Sec. 3.4: D_aligned(o) = beta_o D_dyn(o), replacing the static depth inside o
            put = obj & dyn_ok
            out[put] = (s.beta * dd[put]).astype(np.float32)
    return out.reshape(np.shape(depth_static)), scales


def keep_unless_hole(depth_static: np.ndarray, aligned: np.ndarray, labels: np.ndarray,
                     scales: list[ObjectScale], tol: float) -> tuple[np.ndarray, list[ObjectScale]]:
    """The aligned depth only on the objects whose static depth is a hole: (depth float32 like
    depth_static, scales with the others marked as fallbacks).

    DSA exists for the hole a self-supervised static net digs where something moves with the camera: the
    static depth inside the object lies behind the object's aligned depth. Where it is not behind it by
    more than `tol` (median ratio static / aligned over the pixels DSA pasted, relative: nearer, or within
    tol), the static depth, sharper than the dynamic net's, is kept on the object's valid static pixels.
    An object without a valid static pixel keeps its aligned depth. depth_static, aligned float [H, W]
    (metres), labels int [H, W] (0 static); scales from `align_objects`.
    """
    out = np.array(aligned, dtype=np.float32, copy=True)
    static_ok = _valid(depth_static)
    pasted_ok = static_ok & _valid(aligned) & (aligned != depth_static)   # once, not per object
    kept: list[ObjectScale] = []
    for s in scales:
        if s.beta is not None:
            obj = labels == s.label
            pasted = obj & pasted_ok
            if pasted.any():
                ratio = float(np.median(depth_static[pasted] / aligned[pasted]))
                if ratio <= 1.0 + tol:
                    keep = obj & static_ok
                    out[keep] = depth_static[keep]
                    s = replace(s, beta=None, fallback=f"static depth no hole (static / aligned {ratio:.2f})")
        kept.append(s)
    return out, kept


def check_hole_tol(tol: float | None, between_steps: bool) -> None:
    """DimdeError unless the hole rule's tolerance is a finite share >= 0 or None (the paper's rule); it
    decides once, at the end, so DSA between IEBins steps (the paper's placement) takes None."""
    if tol is not None and (not math.isfinite(tol) or tol < 0 or between_steps):
        raise DimdeError(f"dsa_hole_tol {tol!r}: a finite share >= 0, or None (None with dsa_between_steps: "
                         f"the rule decides at the end)")
