"""Depth accuracy metrics (Eigen et al. 2014) over frames and sequences, with region masks.

Protocol (what `DepthScorer` computes; all depths in metres):
  * valid pixels: GT finite and in (min_depth, max_depth) (cap 80 m KITTI, 10 m NYU), inside the crop
    ("garg" / "eigen" for KITTI, "nyu" for the NYU Eigen crop, "none");
  * three scalings, reported side by side:
      - "median": per-frame median scaling s_f = median(gt) / median(pred) (monocular protocol),
      - "global": one scale per sequence s = median(all gt) / median(all pred) (frames added with the
        same `sequence` id share it); the gap between "global" and "median" exposes scale drift,
      - "none": raw prediction (for metric-scale models);
  * after scaling, non-finite predictions become max_depth (so a NaN is penalised, and counted in
    `pred_invalid_pixels`), then predictions are clamped to [min_depth, max_depth];
  * regions: "all", "static" (GT dynamic label 0), "dynamic" (label > 0), "boundary" (valid pixels
    within `boundary_px` pixels of a GT depth discontinuity: the paper's B-RMSE / B-Abs Rel; only on
    frames whose GT is dense, i.e. covers >= `min_boundary_density` of the crop; sparse LiDAR has no
    reliable edges);
  * per-object scale error |median(s * pred / gt over the object) - 1|, one value per object per frame;
    `error_bias_pct` = 100 x its mean (the paper's Table 8 "Error Bias (%)").

Accumulation over frames: each region reports both
  * "frame_mean": the metrics of each frame averaged over the frames that have pixels in the region
    (the KITTI / Monodepth2 convention; RMSE is the mean of per-frame RMSEs), and
  * "pixel_weighted": one pool of all pixels of all frames (RMSE = sqrt(total squared error / n)).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from dimde_infer.errors import DimdeError

METRIC_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
REGIONS = ("all", "static", "dynamic", "boundary")
SCALINGS = ("median", "global", "none")
CROPS = ("none", "garg", "eigen", "nyu")

_REGION_BIT = {"static": 1, "dynamic": 2, "boundary": 4}
_N_SUMS = 8  # n, sum abs_rel, sum sq_rel, sum sq err, sum sq log err, n a1, n a2, n a3


@dataclass(frozen=True)
class MetricsConfig:
    """Evaluation protocol: depth range (metres), crop, boundary band (pixels) and edge rule."""

    min_depth: float = 1e-3
    max_depth: float = 80.0
    crop: str = "none"
    boundary_px: int = 3
    edge_ratio: float = 1.25
    min_boundary_density: float = 0.5

    @staticmethod
    def kitti() -> "MetricsConfig":
        """KITTI protocol: GT in (1e-3, 80) m, Garg crop."""
        return MetricsConfig(min_depth=1e-3, max_depth=80.0, crop="garg")

    @staticmethod
    def nyu() -> "MetricsConfig":
        """NYU protocol: GT in (1e-3, 10) m, Eigen NYU crop."""
        return MetricsConfig(min_depth=1e-3, max_depth=10.0, crop="nyu")


def crop_mask(height: int, width: int, crop: str) -> np.ndarray:
    """Crop as a bool [H, W] mask: Garg / Eigen (KITTI, fractions of the size) or NYU (Eigen, 480x640 rows 45:471)."""
    mask = np.zeros((height, width), dtype=bool)
    if crop == "none":
        mask[:] = True
    elif crop == "garg":
        mask[int(0.40810811 * height):int(0.99189189 * height),
             int(0.03594771 * width):int(0.96405229 * width)] = True
    elif crop == "eigen":
        mask[int(0.3324324 * height):int(0.91351351 * height),
             int(0.0359477 * width):int(0.96405229 * width)] = True
    elif crop == "nyu":
        # Eigen NYU crop: rows 45:471, cols 41:601 of 480x640, scaled to other sizes
        mask[round(45 / 480 * height):round(471 / 480 * height),
             round(41 / 640 * width):round(601 / 640 * width)] = True
    else:
        raise DimdeError(f"unknown crop {crop!r}: expected one of {', '.join(CROPS)}")
    return mask


def valid_mask(gt: np.ndarray, cfg: MetricsConfig) -> np.ndarray:
    """Valid GT pixels: finite, in (min_depth, max_depth) metres, inside the crop; bool [H, W]."""
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(gt) & (gt > cfg.min_depth) & (gt < cfg.max_depth)
    return ok & crop_mask(gt.shape[0], gt.shape[1], cfg.crop)


def depth_edges(gt: np.ndarray, valid: np.ndarray, edge_ratio: float) -> np.ndarray:
    """GT depth discontinuities: both pixels of each valid 4-neighbour pair whose depth ratio > edge_ratio; bool [H, W]."""
    safe = np.where(valid, gt, 1.0).astype(np.float64)
    log_d = np.log(safe)
    thr = math.log(edge_ratio)
    edges = np.zeros(gt.shape, dtype=bool)
    jump_x = (np.abs(log_d[:, 1:] - log_d[:, :-1]) > thr) & valid[:, 1:] & valid[:, :-1]
    jump_y = (np.abs(log_d[1:, :] - log_d[:-1, :]) > thr) & valid[1:, :] & valid[:-1, :]
    edges[:, 1:] |= jump_x
    edges[:, :-1] |= jump_x
    edges[1:, :] |= jump_y
    edges[:-1, :] |= jump_y
    return edges


def boundary_mask(gt: np.ndarray, valid: np.ndarray, cfg: MetricsConfig) -> np.ndarray | None:
    """Valid pixels within boundary_px pixels of a GT depth edge, bool [H, W]; None if the GT is too sparse."""
    in_crop = crop_mask(gt.shape[0], gt.shape[1], cfg.crop)
    density = float(valid.sum()) / max(int(in_crop.sum()), 1)
    if density < cfg.min_boundary_density:
        return None
    edges = depth_edges(gt, valid, cfg.edge_ratio).astype(np.uint8)
    k = 2 * cfg.boundary_px + 1
    band = cv2.dilate(edges, np.ones((k, k), dtype=np.uint8)) > 0
    return band & valid


def median_scale(pred: np.ndarray, gt: np.ndarray) -> float:
    """Median scaling factor median(gt) / median(pred) over 1-D arrays of valid pixels (finite, > 0 predictions only)."""
    ok = np.isfinite(pred) & (pred > 0)
    if not ok.any():
        return float("nan")
    return float(np.median(gt[ok]) / np.median(pred[ok]))


def median_ratio(pred: np.ndarray, gt: np.ndarray) -> float:
    """Median over valid pixels of gt / pred (1-D arrays, metres; finite, > 0 predictions only): how far a
    metric prediction's typical pixel is from the ground truth, unlike `median_scale`'s ratio of medians,
    which the depth distribution's shape moves too."""
    ok = np.isfinite(pred) & (pred > 0)
    if not ok.any():
        return float("nan")
    return float(np.median(gt[ok] / pred[ok]))


def prepare_pred(pred: np.ndarray, scale: float, cfg: MetricsConfig) -> tuple[np.ndarray, int]:
    """Scale a 1-D prediction (metres), set non-finite values to max_depth, clamp to the range: (pred, n non-finite)."""
    out = pred.astype(np.float64) * (scale if math.isfinite(scale) else 1.0)
    bad = ~np.isfinite(out)
    out[bad] = cfg.max_depth
    return np.clip(out, cfg.min_depth, cfg.max_depth), int(bad.sum())


def error_sums(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Sums behind the Eigen metrics for 1-D pred, gt (metres, > 0): float64 [8] (n, abs_rel, sq_rel, sq, sq_log, a1..a3 counts)."""
    pred = pred.astype(np.float64)
    gt = gt.astype(np.float64)
    thresh = np.maximum(gt / pred, pred / gt)
    diff = pred - gt
    log_diff = np.log(pred) - np.log(gt)
    return np.array([
        gt.size,
        np.sum(np.abs(diff) / gt),
        np.sum(diff ** 2 / gt),
        np.sum(diff ** 2),
        np.sum(log_diff ** 2),
        np.sum(thresh < 1.25),
        np.sum(thresh < 1.25 ** 2),
        np.sum(thresh < 1.25 ** 3),
    ], dtype=np.float64)


def metrics_from_sums(sums: np.ndarray) -> dict[str, float]:
    """Eigen metrics from error_sums (pooled or per frame): Abs Rel, Sq Rel, RMSE (m), RMSE log, delta<1.25^k."""
    n = sums[0]
    if n <= 0:
        return {k: float("nan") for k in METRIC_KEYS}
    return {
        "abs_rel": float(sums[1] / n),
        "sq_rel": float(sums[2] / n),
        "rmse": float(math.sqrt(sums[3] / n)),
        "rmse_log": float(math.sqrt(sums[4] / n)),
        "a1": float(sums[5] / n),
        "a2": float(sums[6] / n),
        "a3": float(sums[7] / n),
    }


def eigen_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Eigen metrics of 1-D pred, gt arrays (metres, > 0) in one call."""
    return metrics_from_sums(error_sums(pred, gt))


def object_ratios(pred: np.ndarray, gt: np.ndarray, labels: np.ndarray,
                  valid: np.ndarray) -> list[tuple[int, float, int]]:
    """Per object k > 0: (k, median(pred / gt) over its valid pixels, pixel count); raw, before any scaling."""
    out = []
    for k in np.unique(labels[valid & (labels > 0)]):
        sel = valid & (labels == k) & np.isfinite(pred) & (pred > 0)
        n = int(sel.sum())
        if n > 0:
            out.append((int(k), float(np.median(pred[sel] / gt[sel])), n))
    return out


@dataclass
class _Frame:
    """Valid pixels of one frame, kept until the sequence scale is known."""

    pred: np.ndarray      # float32 [n] raw prediction, metres
    gt: np.ndarray        # float32 [n] metres
    regions: np.ndarray   # uint8 [n] bit flags: 1 static, 2 dynamic, 4 boundary
    objects: list[tuple[int, float, int]] = field(default_factory=list)
    sequence: int = 0     # frames of one sequence share the "global" scale


class DepthScorer:
    """Accumulate frames (pred, GT, dynamic labels) and score them under the three scalings."""

    def __init__(self, cfg: MetricsConfig) -> None:
        """Start an empty sequence scored with protocol cfg."""
        self.cfg = cfg
        self._frames: list[_Frame] = []

    def add(self, pred: np.ndarray, gt: np.ndarray, dynamic: np.ndarray | None = None, sequence: int = 0) -> None:
        """Add a frame: pred, gt float [H, W] metres (GT 0/NaN = invalid), dynamic int [H, W] (0 static, k object k).

        `sequence` groups frames for the per-sequence "global" scale.
        """
        if pred.shape != gt.shape:
            raise DimdeError(f"prediction is {pred.shape[1]}x{pred.shape[0]} but ground truth is "
                             f"{gt.shape[1]}x{gt.shape[0]}: resize the prediction first")
        labels = np.zeros(gt.shape, np.int32) if dynamic is None else dynamic.astype(np.int32)
        valid = valid_mask(gt, self.cfg)
        band = boundary_mask(gt, valid, self.cfg)
        flags = np.where(labels > 0, _REGION_BIT["dynamic"], _REGION_BIT["static"]).astype(np.uint8)
        if band is not None:
            flags |= (band * _REGION_BIT["boundary"]).astype(np.uint8)
        self._frames.append(_Frame(pred=pred[valid].astype(np.float32), gt=gt[valid].astype(np.float32),
                                   regions=flags[valid], objects=object_ratios(pred, gt, labels, valid),
                                   sequence=int(sequence)))

    def __len__(self) -> int:
        """Number of frames added."""
        return len(self._frames)

    def frame_scales(self) -> list[float]:
        """Per-frame median scales median(gt) / median(pred) (NaN for frames without valid pixels)."""
        return [median_scale(f.pred, f.gt) if f.gt.size else float("nan") for f in self._frames]

    def frame_ratios(self) -> list[float]:
        """Per-frame median of the pixels' gt / pred, raw predictions (`median_ratio`; NaN without pixels)."""
        return [median_ratio(f.pred, f.gt) if f.gt.size else float("nan") for f in self._frames]

    def global_scales(self) -> dict[int, float]:
        """One scale per sequence id: median of all its GT over median of all its predictions."""
        out = {}
        for seq in sorted({f.sequence for f in self._frames}):
            frames = [f for f in self._frames if f.sequence == seq]
            out[seq] = median_scale(np.concatenate([f.pred for f in frames]), np.concatenate([f.gt for f in frames]))
        return out

    def result(self) -> dict:
        """Scores as a JSON-ready dict: protocol, scalings.<median|global|none>.<region>.<frame_mean|pixel_weighted>."""
        scales = self.frame_scales()
        g = self.global_scales()
        per_mode = {"median": scales, "global": [g[f.sequence] for f in self._frames],
                    "none": [1.0] * len(scales)}
        out: dict = {"protocol": asdict(self.cfg), "frames": len(self._frames),
                     "accumulation": "frame_mean = mean of per-frame metrics over frames with pixels "
                                     "in the region; pixel_weighted = all pixels pooled",
                     "scalings": {}}
        for mode, mode_scales in per_mode.items():
            out["scalings"][mode] = self._score(mode_scales)
        out["scalings"]["global"]["scale"] = g[0] if len(g) == 1 else float("nan")
        out["scalings"]["global"]["sequence_scales"] = {str(k): v for k, v in g.items()}
        finite = np.array([s for s in scales if math.isfinite(s)])
        out["scale_drift"] = {
            "frame_scales": [float(s) for s in scales],
            # the median of each frame's per-pixel gt / raw prediction (1 = metric; `median_ratio`)
            "frame_median_ratios": self.frame_ratios(),
            # spread of the per-frame scales (over all sequences: use one scorer per sequence for drift)
        "cv": float(finite.std() / finite.mean()) if finite.size else float("nan"),
            "max_over_min": float(finite.max() / finite.min()) if finite.size else float("nan"),
        }
        return out

    def _score(self, scales: list[float]) -> dict:
        """Metrics of every region with the given per-frame scales."""
        pooled = {r: np.zeros(_N_SUMS) for r in REGIONS}
        frame_metrics: dict[str, list[dict[str, float]]] = {r: [] for r in REGIONS}
        obj_errors: list[float] = []
        n_bad = 0
        for frame, s in zip(self._frames, scales):
            if frame.gt.size == 0:
                continue
            pred, bad = prepare_pred(frame.pred, s, self.cfg)
            n_bad += bad
            for region in REGIONS:
                sel = slice(None) if region == "all" else (frame.regions & _REGION_BIT[region]) > 0
                sums = error_sums(pred[sel], frame.gt[sel])
                if sums[0] > 0:
                    pooled[region] += sums
                    frame_metrics[region].append(metrics_from_sums(sums))
            # Per-object scale error |median(s pred / gt) - 1|: the median is scale-equivariant
            obj_errors += [abs(s * ratio - 1.0) for _, ratio, _ in frame.objects if math.isfinite(s)]
        res: dict = {}
        for region in REGIONS:
            fm = frame_metrics[region]
            res[region] = {
                "frame_mean": {k: float(np.mean([m[k] for m in fm])) if fm else float("nan") for k in METRIC_KEYS},
                "pixel_weighted": metrics_from_sums(pooled[region]),
                "pixels": int(pooled[region][0]),
                "frames": len(fm),
            }
        res["objects"] = {
            "count": len(obj_errors),
            "scale_error_mean": float(np.mean(obj_errors)) if obj_errors else float("nan"),
            "scale_error_median": float(np.median(obj_errors)) if obj_errors else float("nan"),
            "error_bias_pct": float(100.0 * np.mean(obj_errors)) if obj_errors else float("nan"),
        }
        res["pred_invalid_pixels"] = n_bad
        return res


def score_frames(preds: list[np.ndarray], gts: list[np.ndarray], dynamics: list[np.ndarray] | None,
                 cfg: MetricsConfig) -> dict:
    """Score a list of frames (pred, gt [H, W] metres; dynamic labels or None) in one call: DepthScorer.result()."""
    scorer = DepthScorer(cfg)
    for i, (p, g) in enumerate(zip(preds, gts)):
        scorer.add(p, g, None if dynamics is None else dynamics[i])
    return scorer.result()


def json_safe(obj: object) -> object:
    """A copy of a JSON-ready structure with NaN / inf floats as None (strict JSON) and tuples as lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (np.floating, np.integer)):
        return json_safe(obj.item())
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj

