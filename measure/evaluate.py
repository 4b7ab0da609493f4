"""Accuracy evaluation: run a bundle on ground-truth data (or read written outputs) and score it.

Sources of ground truth:
  * a generator sequence folder (gt.npz + frames/ or video.mp4, docs/ARCHITECTURE.md): every frame
    is run in order with motion against the previous frame (frame 0 against frame 1); scored on all /
    static / dynamic / boundary pixels with per-object scale errors (GT depth capped at 80 m);
  * real RGB-D frames (TUM / NYU / SUN pairs, KITTI object + Velodyne; `dimde_measure.gt_formats`):
    single-image evaluation (no previous frame, so no motion mask), with the dataset's protocol
    (KITTI: 80 m cap + Garg crop; NYU: 10 m + Eigen crop; TUM / SUN: 10 m);
  * already written predictions (`score_dirs`): 16-bit PNGs (depth x 256) or .npy against gt.npz or a
    folder of GT depth PNGs / .npy with the same file stems.
Generated tables (`run_ablation`, `run_scenarios`): sequences rendered on the fly with seeds from
EVAL_SEEDS (10_000 and up; generator sequences for training should use seeds below 10_000), each
scored with its own global scale; the headline numbers use per-frame median scaling, frame-mean.
Depths in metres throughout; a random-weight bundle gives meaningless numbers (the pipeline is what
is exercised then).
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from dimde_infer.bundle import Bundle, load_bundle
from dimde_infer.engine import DepthEngine, EngineConfig, PreparedFrame
from dimde_infer.errors import DimdeError, InputError
from .gt_formats import REAL_FORMATS, crop_to_aspect, detect_formats, find_frames, load, protocol_for
from .metrics import METRIC_KEYS, DepthScorer, MetricsConfig
from dimde_infer.motion import MotionResult, objects_from_labels, reference_index, resize_labels
from dimde_infer.motion.screen import grows
from dimde_infer.motion.segment import resize_flow
from dimde_infer.sources import natural_key
from dimde_infer.writers import read_depth_png

EVAL_SEEDS = (10_000, 10_001)
SYNTH_METRICS = MetricsConfig(min_depth=1e-3, max_depth=80.0, crop="none")
FORMATS = ("synthetic",) + REAL_FORMATS
# Paper Table 2 layout: full model, without IEBins (T = 0), without DSA, without both.
VARIANTS: dict[str, dict[str, Any]] = {
    "full": {},
    "no_iebins": {"iterations": 0},
    "no_dsa": {"use_dsa": False},
    "neither": {"iterations": 0, "use_dsa": False},
}
VARIANT_LABELS = {"full": "Full DI-MDE", "no_iebins": "Without IEBins (T = 0)", "no_dsa": "Without DSA",
                  "neither": "Without both"}
# Paper Tables 6-8: moving targets, motion complexity, object types.
SCENARIO_TABLES: dict[str, tuple[str, tuple[str, ...]]] = {
    "table6": ("Moving targets (paper Table 6)", ("targets3", "targets5", "targets10")),
    "table7": ("Motion complexity (paper Table 7)", ("speed-low", "speed-medium", "speed-high")),
    "table8": ("Object types (paper Table 8)", ("vehicle", "pedestrian", "animal")),
    "same_speed": ("Objects moving with the camera (ours)", ("same-speed",)),
}
ABLATION_SCENARIOS = ("mixed", "targets5")
MASK_SOURCES = ("flow", "gt")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings: the engine's own (EngineConfig), where the masks come from, a progress bar."""

    engine: EngineConfig = field(default_factory=EngineConfig)
    progress: bool = False
    # "flow": the engine's own motion masks; "gt": the generator's moving-object labels replace them
    # (an oracle, to tell mask errors from depth/DSA errors; never a figure of the product)
    masks: str = "flow"
    # real frames: centre-crop each to this aspect ratio (width / height) first, None: as they are
    aspect: float | None = None

    def __post_init__(self) -> None:
        """Check the mask source and the crop's aspect."""
        if self.masks not in MASK_SOURCES:
            raise DimdeError(f"masks must be one of {', '.join(MASK_SOURCES)}, got {self.masks!r}")
        if self.aspect is not None and not (math.isfinite(self.aspect) and self.aspect > 0):
            raise DimdeError(f"aspect must be a positive width / height ratio, got {self.aspect}")


def engine_config(cfg: EvalConfig) -> EngineConfig:
    """The engine settings an evaluation runs with: with oracle masks no screening, bonnet cut, trim or
    persistence stands between the generator's labels and DSA, and the flow comes from the flow-only
    path (the labels replace its mask, which `prepare` computes only there)."""
    engine = cfg.engine
    if cfg.masks == "gt":
        engine = replace(engine, screen=replace(engine.screen, enabled=False),
                         persist=replace(engine.persist, enabled=False), motion_depth=False,
                         depth_gate=replace(engine.depth_gate, enabled=False),
                         bonnet=replace(engine.bonnet, enabled=False), source_mask=replace(engine.source_mask, trim=replace(engine.source_mask.trim, enabled=False)))
    return engine


def make_engine(bundle: Bundle, cfg: EvalConfig) -> DepthEngine:
    """A DepthEngine for the bundle with the evaluation settings (`engine_config`)."""
    return DepthEngine(bundle, engine_config(cfg))


def _bar(total: int, desc: str, enabled: bool) -> Any:
    """tqdm progress bar on stderr (disabled: a no-op bar)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, leave=False, file=sys.stderr)


def oracle_motion(prepared: PreparedFrame, labels: np.ndarray, hw: tuple[int, int]) -> MotionResult:
    """The prepared frame's motion with its mask and objects replaced by GT labels int [H0, W0] resized
    (nearest) to the net size hw; flow and ego-motion kept (from the motion, or from the front that the
    road-bounded flow-only path computes in prepare; zero flow on a first frame)."""
    lab = resize_labels(labels.astype(np.int32), hw[0], hw[1])
    base = dict(residual=np.zeros(hw, np.float32), mask=(lab > 0).astype(np.uint8), labels=lab,
                objects=objects_from_labels(lab))
    if prepared.motion is not None:
        return MotionResult(flow=prepared.motion.flow, ego=prepared.motion.ego, **base)
    if prepared.front is not None:             # at the motion size: resampled to the net size
        return MotionResult(flow=resize_flow(prepared.front.flow, hw), ego=replace(prepared.front.ego), **base)
    return MotionResult(flow=np.zeros(hw + (2,), np.float32), **base)


def predict_sequence(engine: DepthEngine, frames: np.ndarray, K: np.ndarray | None,
                     progress: bool = False, gt_labels: np.ndarray | None = None,
                     masks_out: list[np.ndarray] | None = None) -> list[np.ndarray]:
    """Depth (metres, float32 [H, W]) of every frame of uint8 [F, H, W, 3], motion against the reference
    frame; gt_labels int [F, H, W] (oracle) replace the engine's motion masks; the engine's moving-object
    masks (uint8 [H, W]) are appended to masks_out when given."""
    if gt_labels is not None and engine.cfg.motion_depth:
        raise DimdeError("oracle labels need the flow-only path (motion_depth=False): the depth-aware one "
                         "computes its masks in infer and would replace them")
    engine.reset()
    out = []
    bar = _bar(len(frames), "frames", progress)
    for i in range(len(frames)):
        ref = reference_index(i, len(frames))
        prepared = engine.prepare(frames[i], prev_bgr=None if ref is None else frames[ref], K=K)
        if gt_labels is not None:            # at the net size this frame was prepared for (its fit)
            g = prepared.geometry or engine.geometry
            prepared = replace(prepared, motion=oracle_motion(prepared, gt_labels[i], (g.height, g.width)))
        res = engine.infer(prepared)
        out.append(res.depth)
        if masks_out is not None:
            masks_out.append(res.mask)
        bar.update(1)
    bar.close()
    return out


def score_sequence(scorer: DepthScorer, preds: list[np.ndarray], depth: np.ndarray, dynamic: np.ndarray | None,
                   sequence: int = 0) -> None:
    """Add a sequence's predictions (list of [H, W] metres) against GT depth [F, H, W] and labels [F, H, W]."""
    if len(preds) != depth.shape[0]:
        raise DimdeError(f"{len(preds)} predictions for {depth.shape[0]} ground-truth frames")
    for i, p in enumerate(preds):
        scorer.add(_fit(p, depth.shape[1:]), depth[i], None if dynamic is None else dynamic[i], sequence)


def _fit(pred: np.ndarray, hw: tuple[int, ...]) -> np.ndarray:
    """Prediction resized (bilinear) to the GT size (h, w) if it differs."""
    if pred.shape == tuple(hw):
        return pred
    return cv2.resize(pred.astype(np.float32), (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_LINEAR)


def evaluate_synthetic(bundle: Bundle, folder: str | os.PathLike, cfg: EvalConfig,
                       mcfg: MetricsConfig = SYNTH_METRICS) -> dict[str, Any]:
    """Run the bundle over a generator sequence folder and score it (all / static / dynamic / boundary)."""
    from dimde_synth import read_sequence

    seq = read_sequence(folder)
    engine = make_engine(bundle, cfg)
    preds = predict_sequence(engine, seq.frames, seq.K, cfg.progress,
                             seq.dynamic if cfg.masks == "gt" else None)
    scorer = DepthScorer(mcfg)
    score_sequence(scorer, preds, seq.depth, seq.dynamic)
    return {"source": str(folder), "format": "synthetic", "frames": len(preds),
            "scenario": seq.meta.get("scenario"), "seed": seq.meta.get("seed"), "metrics": scorer.result()}


DRIVING_FORMATS = ("kitti", "dgp", "stereo")   # formats whose frames come from a road vehicle: the prior applies
PRIOR_CAMERA_HEIGHT = 1.65   # metres (KITTI's); with median scaling the prior's score does not depend on it
PRIOR_FAR = 80.0             # metres, the prior's depth at and above the horizon row


def ground_plane_prior(K: np.ndarray, height: int, width: int, camera_height: float = PRIOR_CAMERA_HEIGHT,
                       far: float = PRIOR_FAR) -> np.ndarray:
    """A baseline that looks at no pixel: depth float32 [H, W] (metres) of a flat road seen by a level camera,
    h / ((v - cy) / fy) below the horizon row cy, `far` at and above it (capped at `far`)."""
    v = np.arange(height, dtype=np.float64)[:, None] - K[1, 2]
    with np.errstate(divide="ignore"):
        d = np.where(v > 0, camera_height * K[1, 1] / np.maximum(v, 1e-9), far)
    return np.broadcast_to(np.minimum(d, far), (height, width)).astype(np.float32)


def evaluate_real(bundle: Bundle, folder: str | os.PathLike, fmt: str | None, cfg: EvalConfig) -> dict[str, Any]:
    """Single-image evaluation on real RGB-D / KITTI frames; fmt None evaluates every format found in folder."""
    if cfg.masks == "gt":
        raise InputError(f"{folder}: --masks gt needs generator sequences (real data has no moving-object labels)")
    formats = [fmt] if fmt else detect_formats(folder)
    if not formats:
        raise InputError(f"{folder}: no gt.npz, KITTI layout, DGP scene, stereo pair or TUM/NYU/SUN RGB-D pairs "
                         f"found (pass --format)")
    engine = make_engine(bundle, cfg)
    out: dict[str, Any] = {}
    for f in formats:
        sources = find_frames(folder, f)
        # a cut frame carries its dataset's crop in its zeroed depth (crop_to_aspect), not in the protocol
        base = protocol_for(f)
        protocol = base if cfg.aspect is None else replace(base, crop="none")
        scorer, prior = DepthScorer(protocol), DepthScorer(protocol)
        names = []
        planes = 0
        bar = _bar(len(sources), f, cfg.progress)
        for k, src in enumerate(sources):
            frame = load(src)
            if cfg.aspect is not None:
                frame = crop_to_aspect(frame, cfg.aspect)
            engine.reset()
            res = engine.run(frame.image_bgr, K=frame.K)
            planes += bool(res.ground and res.ground.get("found"))
            gt = frame.depth
            scorer.add(_fit(res.depth, gt.shape), gt, None, sequence=k)  # independent images
            if f in DRIVING_FORMATS:
                prior.add(ground_plane_prior(frame.K, *gt.shape), gt, None, sequence=k)
            names.append(src.name)
            bar.update(1)
        bar.close()
        gt_kind = "stereo pseudo ground truth (SGBM, left-right checked), " if f == "stereo" else ""
        cropped = ("" if cfg.aspect is None else f"centre-cropped to aspect {cfg.aspect:.3g}:1 after the "
                   f"{base.crop} crop of the full frame; ")
        out[f] = {"source": str(folder), "format": f, "frames": len(names), "names": names,
                  "protocol": f"single image, no motion; {cropped}{gt_kind}" + _protocol_text(scorer.cfg),
                  "metrics": scorer.result()}
        if cfg.engine.ground.enabled:
            out[f]["road_plane"] = {"found": planes, "frames": len(names)}
        if f not in DRIVING_FORMATS:
            continue
        out[f"{f} ground-plane prior"] = {
            "source": str(folder), "format": f, "frames": len(names), "names": names, "baseline": True,
            "protocol": (f"baseline that looks at no pixel: flat road at {PRIOR_CAMERA_HEIGHT:g} m below a level "
                         f"camera, {PRIOR_FAR:g} m above the horizon; {cropped}" + _protocol_text(prior.cfg)),
            "metrics": prior.result()}
    return out


def _protocol_text(m: MetricsConfig) -> str:
    """One-line protocol description."""
    return f"GT in ({m.min_depth:g}, {m.max_depth:g}) m, crop {m.crop}"


def read_prediction(path: Path) -> np.ndarray:
    """A written prediction: 16-bit PNG (depth x 256, 0 invalid) or .npy (metres) -> float32 [H, W]."""
    if path.suffix.lower() == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read {path}: {exc}") from None
        arr = np.squeeze(arr)
        if arr.ndim != 2:
            raise InputError(f"{path}: expected a 2-D depth array, got shape {arr.shape}")
        return arr.astype(np.float32)
    depth = read_depth_png(path)
    if depth is None:
        raise InputError(f"{path}: not a 16-bit depth PNG")
    return depth


def _depth_files(folder: Path) -> list[Path]:
    """Depth files (.png / .npy) of folder (or folder/depth), naturally sorted."""
    for d in (folder / "depth", folder):
        if d.is_dir():
            files = [p for p in d.iterdir() if p.suffix.lower() in (".png", ".npy") and p.is_file()]
            if files:
                return sorted(files, key=lambda p: natural_key(p.name))
    raise InputError(f"{folder}: no depth .png or .npy files")


def score_dirs(pred_dir: str | os.PathLike, gt_dir: str | os.PathLike,
               mcfg: MetricsConfig = SYNTH_METRICS) -> dict[str, Any]:
    """Score written predictions against gt.npz (by frame order) or GT depth files (by matching stems)."""
    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    if not pred_dir.is_dir():
        raise InputError(f"prediction folder not found: {pred_dir}")
    if not gt_dir.is_dir():
        raise InputError(f"ground-truth folder not found: {gt_dir}")
    preds = _depth_files(pred_dir)
    scorer = DepthScorer(mcfg)
    if (gt_dir / "gt.npz").is_file():
        from dimde_synth import read_sequence

        seq = read_sequence(gt_dir)
        if len(preds) != seq.depth.shape[0]:
            raise InputError(f"{len(preds)} predictions in {pred_dir} but {seq.depth.shape[0]} GT frames in {gt_dir}")
        score_sequence(scorer, [read_prediction(p) for p in preds], seq.depth, seq.dynamic)
    else:
        gts = {p.stem: p for p in _depth_files(gt_dir)}
        pairs = [(p, gts[p.stem]) for p in preds if p.stem in gts]
        if not pairs:
            raise InputError(f"no prediction in {pred_dir} has a GT file with the same name in {gt_dir}")
        for p, g in pairs:
            gt = read_prediction(g)
            scorer.add(_fit(read_prediction(p), gt.shape), gt)
    metrics = scorer.result()
    if not metrics["scalings"]["median"]["all"]["pixels"]:
        raise InputError(f"no valid ground-truth pixel in {gt_dir} (depth in ({mcfg.min_depth:g}, "
                         f"{mcfg.max_depth:g}) m after the crop; check the units or --max-depth)")
    return {"source": str(pred_dir), "gt": str(gt_dir), "format": "files", "frames": len(scorer),
            "metrics": metrics}


def _render(scenario: str, seed: int, size: tuple[int, int], frames: int) -> Any:
    """Render a generator sequence in memory (frames, depth, dynamic, K)."""
    from dimde_synth import SynthConfig, generate

    return generate(SynthConfig(height=size[0], width=size[1], frames=frames, seed=seed, scenario=scenario))


def _variant_engines(bundle: Bundle, cfg: EvalConfig, variants: Iterable[str]) -> dict[str, DepthEngine]:
    """One engine per ablation variant (sessions built once each)."""
    return {v: make_engine(bundle, replace(cfg, engine=replace(cfg.engine, **VARIANTS[v]))) for v in variants}


def summarise(result: dict[str, Any], scaling: str = "median") -> dict[str, float]:
    """Table row: all-pixel frame-mean metrics, dynamic Abs Rel, boundary RMSE / Abs Rel, error bias (%)."""
    s = result["scalings"][scaling]
    row = {k: s["all"]["frame_mean"][k] for k in METRIC_KEYS}
    row.update({"dyn_abs_rel": s["dynamic"]["frame_mean"]["abs_rel"],
                "static_abs_rel": s["static"]["frame_mean"]["abs_rel"],
                "b_rmse": s["boundary"]["frame_mean"]["rmse"], "b_abs_rel": s["boundary"]["frame_mean"]["abs_rel"],
                "error_bias_pct": s["objects"]["error_bias_pct"], "objects": s["objects"]["count"],
                "global_abs_rel": result["scalings"]["global"]["all"]["frame_mean"]["abs_rel"]})
    return row


def _run_tables(bundle: Bundle, cfg: EvalConfig, groups: dict[str, tuple[str, ...]], variants: tuple[str, ...],
                seeds: tuple[int, ...], size: tuple[int, int] | None, frames: int) -> dict[str, Any]:
    """Score every (group, scenario, variant) over the seeds: rows[group][scenario][variant] = summary."""
    m = bundle.manifest
    size = size or (m.input_size.height, m.input_size.width)
    engines = _variant_engines(bundle, cfg, variants)
    scenarios = sorted({s for g in groups.values() for s in g})
    scorers = {(s, v): DepthScorer(SYNTH_METRICS) for s in scenarios for v in variants}
    # mask pixels: intersection, union, predicted, ground truth
    overlap = {(s, v): [0, 0, 0, 0] for s in scenarios for v in variants}
    bar = _bar(len(scenarios) * len(seeds) * len(variants), "sequences", cfg.progress)
    for s in scenarios:
        for k, seed in enumerate(seeds):
            seq = _render(s, seed, size, frames)
            for v in variants:
                masks: list[np.ndarray] = []
                preds = predict_sequence(engines[v], seq.frames, seq.K,
                                         gt_labels=seq.dynamic if cfg.masks == "gt" else None, masks_out=masks)
                for m, gt in zip(masks, seq.dynamic):
                    o = overlap[(s, v)]
                    o[0] += int(((m > 0) & (gt > 0)).sum())
                    o[1] += int(((m > 0) | (gt > 0)).sum())
                    o[2] += int((m > 0).sum())
                    o[3] += int((gt > 0).sum())
                score_sequence(scorers[(s, v)], preds, seq.depth,
                               seq.dynamic, sequence=k)
                bar.update(1)
    bar.close()
    rows = {g: {s: {v: {**summarise(scorers[(s, v)].result()), **_mask_scores(overlap[(s, v)])}
                    for v in variants} for s in sc} for g, sc in groups.items()}
    ec = engine_config(cfg)
    return {"seeds": list(seeds), "size": {"height": size[0], "width": size[1]}, "frames": frames,
            "variants": list(variants), "scaling": "median (per frame), frame-mean", "rows": rows,
            "masks": cfg.masks, "motion_depth": ec.motion_depth, "motion_scale": cfg.engine.motion_scale,
            "persist": ec.persist.enabled, "grow": grows(ec.screen, ec.motion_depth), "depth_gate": ec.depth_gate.enabled,
            "road_bound": ec.motion.ground_bound.enabled, "contact": ec.motion.ground_bound.contact,
            "nearer": ec.motion.nearer.enabled, "join_flow": ec.depth_gate.join_flow,
            "foot_horizon": ec.dsa.foot_horizon,
            "motion_fit": ec.motion_fit, "mask_gap": ec.mask_gap, "trim": ec.source_mask.trim.enabled,
            "metrics_protocol": _protocol_text(SYNTH_METRICS)}


def _mask_scores(o: list[int]) -> dict[str, float]:
    """Pooled mask IoU, precision and recall from (intersection, union, predicted, GT) pixel counts (NaN if empty)."""
    inter, union, pred, gt = o
    return {"mask_iou": _iou(inter, union), "mask_precision": inter / pred if pred else float("nan"),
            "mask_recall": inter / gt if gt else float("nan")}


def _iou(inter: int, union: int) -> float:
    """Pooled intersection over union of moving-object masks (NaN when neither has a pixel)."""
    return float(inter / union) if union else float("nan")


def run_ablation(bundle: Bundle, cfg: EvalConfig, seeds: tuple[int, ...] = EVAL_SEEDS,
                 size: tuple[int, int] | None = None, frames: int = 8,
                 scenarios: tuple[str, ...] = ABLATION_SCENARIOS) -> dict[str, Any]:
    """Paper Table 2 layout: full / no IEBins (T = 0) / no DSA / neither, averaged over generator scenarios."""
    res = _run_tables(bundle, cfg, {"ablation": scenarios}, tuple(VARIANTS), seeds, size, frames)
    pooled = {v: _mean_rows([res["rows"]["ablation"][s][v] for s in scenarios]) for v in VARIANTS}
    res["scenarios"] = list(scenarios)
    res["table"] = pooled
    return res


def _mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    """Mean of table rows over scenarios (NaN-aware; counts are summed; mask_iou is then the mean of the
    scenarios' pooled IoUs)."""
    out = {}
    for k in rows[0]:
        vals = [r[k] for r in rows if r[k] is not None and not (isinstance(r[k], float) and math.isnan(r[k]))]
        if k == "objects":
            out[k] = int(sum(vals))
        else:
            out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def run_scenarios(bundle: Bundle, cfg: EvalConfig, seeds: tuple[int, ...] = EVAL_SEEDS,
                  size: tuple[int, int] | None = None, frames: int = 8,
                  variants: tuple[str, ...] = ("full", "no_dsa"),
                  tables: tuple[str, ...] = tuple(SCENARIO_TABLES)) -> dict[str, Any]:
    """Paper Tables 6-8 on generator scenarios (3 / 5 / 10 targets; low / medium / high speed; object classes)."""
    groups = {t: SCENARIO_TABLES[t][1] for t in tables}
    res = _run_tables(bundle, cfg, groups, variants, seeds, size, frames)
    res["titles"] = {t: SCENARIO_TABLES[t][0] for t in tables}
    return res


def evaluate(bundle_path: str | os.PathLike | None, data: str | os.PathLike, fmt: str | None,
             cfg: EvalConfig) -> dict[str, Any]:
    """Evaluate a bundle on a data folder: synthetic when it holds gt.npz (or fmt says so), else real formats."""
    data = Path(data)
    if not data.exists():
        raise InputError(f"data folder not found: {data}")
    if fmt is not None and fmt not in FORMATS:
        raise DimdeError(f"unknown format {fmt!r}: expected one of {', '.join(FORMATS)}")
    bundle = load_bundle(bundle_path)
    header = {"format": "dimde-eval/1", "bundle": {"name": bundle.name, "path": str(bundle.path),
                                                   "manifest_sha256": bundle.manifest_sha256},
              "engine": {"iterations": cfg.engine.iterations, "use_dsa": cfg.engine.use_dsa,
                         "dsa_hole_tol": cfg.engine.dsa_hole_tol, "foot_horizon": cfg.engine.dsa.foot_horizon,
                         "use_dynamic": cfg.engine.use_dynamic, "provider": cfg.engine.provider, "masks": cfg.masks,
                         "motion_depth": engine_config(cfg).motion_depth, "motion_scale": cfg.engine.motion_scale,
                         "fit": cfg.engine.fit, "motion_fit": cfg.engine.motion_fit}, "aspect": cfg.aspect}
    if fmt == "synthetic" or (fmt is None and (data / "gt.npz").is_file()):
        if cfg.aspect is not None:
            raise InputError(f"{data}: --aspect crops real frames; a generator sequence has its own size")
        return {**header, "results": {"synthetic": evaluate_synthetic(bundle, data, cfg)}}
    return {**header, "results": evaluate_real(bundle, data, fmt, cfg)}


# ------------------------------------------------------------------------------------- tables

def _c(v: Any, nd: int = 3) -> str:
    """Table cell ('-' for None / NaN)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{nd}f}"


def markdown_results(results: dict[str, Any]) -> str:
    """Per data set: a table of the Eigen metrics per region (median scaling, frame-mean) + scale figures."""
    lines = []
    for name, r in results.items():
        m = r["metrics"]
        med = m["scalings"]["median"]
        lines += [f"**{name}** ({r['frames']} frames; {r.get('protocol', _protocol_text(MetricsConfig(**m['protocol'])))}; "
                  f"median scaling per frame, frame-mean)", "",
                  "| region | Abs Rel | Sq Rel | RMSE | RMSE log | d<1.25 | d<1.25^2 | d<1.25^3 | pixels |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for region in ("all", "static", "dynamic", "boundary"):
            fm = med[region]["frame_mean"]
            lines.append(f"| {region} | " + " | ".join(_c(fm[k]) for k in METRIC_KEYS) + f" | {med[region]['pixels']} |")
        g = m["scalings"]["global"]["all"]["frame_mean"]
        lines += ["", f"Global scale per sequence: Abs Rel {_c(g['abs_rel'])}, RMSE {_c(g['rmse'])} "
                      f"(scale drift: per-frame scale cv {_c(m['scale_drift']['cv'])}); per-object scale error "
                      f"{_c(med['objects']['scale_error_mean'])} over {med['objects']['count']} object-frames; "
                      f"invalid predictions {med['pred_invalid_pixels']} px.", ""]
    return "\n".join(lines)


def _mask_text(res: dict[str, Any]) -> str:
    """Which moving-object masks a table used."""
    if res.get("masks") == "gt":
        return "ORACLE masks: the generator's moving-object labels, not the engine's"
    kind = " (depth-aware, --motion-depth" if res.get("motion_depth") else " (flow only"
    if not res.get("motion_depth"):
        kind += ", no road bound" if res.get("road_bound") is False else ", road bound"
        kind += f", mask gap {res['mask_gap']}" if res.get("mask_gap", 1) != 1 else ""
        gated = res.get("depth_gate") and res.get("road_bound") is not False    # the gate needs the bound
        kind += ", depth-aware where the static depth agrees with the flow" if gated else ""
        kind += " (its objects alone)" if gated and res.get("join_flow") is False else ""
    kind += ", no foot contact" if res.get("contact") is False else ""
    kind += ", no nearer-surface test" if res.get("nearer") is False else ""
    kind += ", objects grown over their depth" if res.get("grow") else ""
    kind += ", trimmed to their colours" if res.get("trim") else ""
    return "the engine's own motion masks" + kind + (", no persistence)" if res.get("persist") is False else ")")


def markdown_ablation(res: dict[str, Any]) -> str:
    """Paper Table 2 layout with our dynamic-region and object figures beside."""
    lines = [f"Ablation on generator scenarios {', '.join(res['scenarios'])}, seeds {res['seeds']}, "
             f"{res['frames']} frames at {res['size']['width']}x{res['size']['height']} ({res['scaling']}); "
             f"{_mask_text(res)}.", "",
             "| variant | Abs Rel | RMSE | d<1.25 | d<1.25^2 | d<1.25^3 | static Abs Rel | dynamic Abs Rel | "
             "error bias % | mask IoU | mask precision | mask recall |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for v, row in res["table"].items():
        lines.append(f"| {VARIANT_LABELS[v]} | {_c(row['abs_rel'])} | {_c(row['rmse'])} | {_c(row['a1'])} | "
                     f"{_c(row['a2'])} | {_c(row['a3'])} | {_c(row.get('static_abs_rel'))} | {_c(row['dyn_abs_rel'])} | "
                     f"{_c(row['error_bias_pct'], 1)} | "
                     f"{_c(row.get('mask_iou'))} | {_c(row.get('mask_precision'))} | {_c(row.get('mask_recall'))} |")
    return "\n".join(lines) + "\n"


def markdown_scenarios(res: dict[str, Any]) -> str:
    """Paper Tables 6-8 layout: scenario x variant rows with Abs Rel, RMSE, d<1.25 (%), error bias (%)."""
    lines = []
    for t, rows in res["rows"].items():
        lines += [f"{res['titles'][t]}: seeds {res['seeds']}, {res['frames']} frames at "
                  f"{res['size']['width']}x{res['size']['height']} ({res['scaling']}); {_mask_text(res)}.", "",
                  "| scenario | variant | Abs Rel | RMSE | d<1.25 (%) | dynamic Abs Rel | error bias (%) | object-frames "
                  "| mask IoU | mask precision | mask recall |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for s, per in rows.items():
            for v, row in per.items():
                lines.append(f"| {s} | {VARIANT_LABELS[v]} | {_c(row['abs_rel'])} | {_c(row['rmse'])} | "
                             f"{_c(100 * row['a1'], 1)} | {_c(row['dyn_abs_rel'])} | "
                             f"{_c(row['error_bias_pct'], 1)} | {row['objects']} | {_c(row.get('mask_iou'))} | "
                             f"{_c(row.get('mask_precision'))} | {_c(row.get('mask_recall'))} |")
        lines.append("")
    return "\n".join(lines)
