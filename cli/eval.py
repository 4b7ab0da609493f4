"""`dimde-eval`: depth accuracy on generator sequences, real RGB-D / KITTI frames, or written outputs.

Thin wrapper over `dimde_measure.evaluate` and `dimde_measure.metrics`; never imports torch.
"""
from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import Any

import click

from dimde_cli.common import (COMMAND_SETTINGS, check_output_file, debug_option, handle_errors, mask_gap_for,
                              parse_size)
from dimde_infer.atomic import atomic_write_text
from dimde_infer.bundle import load_bundle
from dimde_infer.engine import EngineConfig
from dimde_infer.net_size import FITS
from dimde_infer.ground import GroundConfig
from dimde_infer.motion import MotionConfig
from dimde_infer.motion.colour_trim import ColourTrimConfig
from dimde_infer.motion.config import DepthGateConfig
from dimde_infer.source_mask import SourceMaskConfig
from dimde_infer.motion.persist import PersistConfig
from dimde_infer.motion.screen import ScreenConfig, with_grow
from dimde_infer.errors import DimdeError
from dimde_measure.evaluate import (EVAL_SEEDS, FORMATS, MASK_SOURCES, SYNTH_METRICS, EvalConfig, evaluate, markdown_ablation,
                                  markdown_results, markdown_scenarios, run_ablation, run_scenarios, score_dirs,
                                  summarise)
from dimde_measure.gt_formats import protocol_for
from dimde_measure.metrics import CROPS, json_safe


def _seeds(text: str | None) -> tuple[int, ...]:
    """`10000,10001` -> (10000, 10001); None -> the default evaluation seeds."""
    if not text:
        return EVAL_SEEDS
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise DimdeError(f"bad --seed {text!r}: expected integers separated by commas") from None
    if not seeds:
        raise DimdeError(f"bad --seed {text!r}: no seed in it (expected integers separated by commas)")
    return seeds


def _aspect(text: str | None) -> float | None:
    """--aspect 'W:H' or a ratio ('1.78') -> width / height, or None; one-line error otherwise."""
    if text is None:
        return None
    try:
        parts = [float(p) for p in text.split(":")]
    except ValueError:
        parts = []
    good = 1 <= len(parts) <= 2 and all(math.isfinite(p) and p > 0 for p in parts)
    value = parts[0] / (parts[1] if len(parts) == 2 else 1.0) if good else float("nan")
    if not (math.isfinite(value) and value > 0):
        raise DimdeError(f"--aspect must be W:H (e.g. 16:9) or a positive ratio, got {text!r}")
    return value


def _headline(name: str, metrics: dict[str, Any]) -> str:
    """One line per data set: median-scaled all-pixel metrics + dynamic / boundary / object figures."""
    return _row_line(name, summarise(metrics))


def _metric_line(name: str, metrics: dict[str, Any], plane: dict[str, int] | None = None) -> str:
    """The no-scaling figures of a metric run (--camera-height): Abs Rel, each frame's median of the
    pixels' GT / prediction and its ratio of medians (the median scale), and in how many frames a road
    plane was found (the others keep the model's own scale)."""
    r = summarise(metrics, "none")
    drift = metrics["scale_drift"]

    def listed(values: list[float]) -> str:
        """Per-frame figures in brackets ('-' for a frame without pixels); past 10 frames their median and range."""
        ok = sorted(v for v in values if v == v)
        if len(values) > 10 and ok:
            return f"median {ok[len(ok) // 2]:.3f} over {len(values)} frames, {ok[0]:.3f}-{ok[-1]:.3f}"
        return "[" + ", ".join("-" if v != v else f"{v:.3f}" for v in values) + "]"

    return (f"{name} (metric, no scaling): AbsRel {r['abs_rel']:.4f}  RMSE {r['rmse']:.3f}  d1 {r['a1']:.3f}  | "
            f"per frame: median(GT/pred) {listed(drift['frame_median_ratios'])}; median(GT)/median(pred) "
            f"{listed(drift['frame_scales'])} (1 = metric)"
            + ("" if plane is None else f"; road plane found in {plane['found']} of {plane['frames']} frames"))


def _f(v: Any, spec: str) -> str:
    """A figure for the one-line summary: '-' where there is none (NaN: no such pixels in the data)."""
    return "-" if v is None or (isinstance(v, float) and v != v) else format(v, spec)


def _row_line(name: str, r: dict[str, Any]) -> str:
    """One line of a summary row (see dimde_measure.evaluate.summarise); '-' for figures the data cannot give."""
    dyn = (f"dynamic AbsRel {_f(r['dyn_abs_rel'], '.4f')}  B-RMSE {_f(r['b_rmse'], '.3f')}  error bias "
           f"{_f(r['error_bias_pct'], '.1f')}% ({r['objects']} object-frames)") if r["objects"] else "no moving objects"
    return (f"{name}: AbsRel {_f(r['abs_rel'], '.4f')}  SqRel {_f(r['sq_rel'], '.4f')}  RMSE {_f(r['rmse'], '.3f')}  "
            f"RMSElog {_f(r['rmse_log'], '.4f')}  d1 {_f(r['a1'], '.3f')}  d2 {_f(r['a2'], '.3f')}  d3 {_f(r['a3'], '.3f')}  | "
            f"{dyn}  [median scaling; global-scale AbsRel {_f(r['global_abs_rel'], '.4f')}]")


@click.command("dimde-eval", **COMMAND_SETTINGS)
@click.option("--bundle", default=None, help="Model bundle folder (default: the bundle shipped with the package).")
@click.option("--data", default=None, help="Ground truth: a generator sequence (gt.npz) or real RGB-D / KITTI frames.")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default=None,
              help="Data format (default: synthetic when DIR holds gt.npz, else detected). stereo: a rectified pair "
                   "<name>-<last>.png + <name>-R-<last>.png beside a calib.json with K and stereo_bf_px_m "
                   "(SGBM pseudo ground truth).")
@click.option("--pred", "pred_dir", default=None, help="Score predictions already written (16-bit PNGs or .npy) ...")
@click.option("--gt", "gt_dir", default=None, help="... against this ground truth (gt.npz or depth files, same names).")
@click.option("--max-depth", type=float, default=None, help="GT cap in metres for --pred/--gt (default 80).")
@click.option("--crop", type=click.Choice(CROPS), default=None, help="Crop for --pred/--gt (default none).")
@click.option("--flicker", "flicker_dirs", multiple=True, type=click.Path(file_okay=False),
              help="dimde-infer output folder(s): road and pixel flicker of their depth PNGs (repeatable).")
@click.option("--boxes", "boxes", default=None, type=click.Path(dir_okay=False),
              help="Hand-labelled boxes (JSON) to score the masks of the run folder given with --run against.")
@click.option("--run", "run_dir", default=None, type=click.Path(file_okay=False),
              help="A dimde-infer output folder made with --save mask (for --boxes).")
@click.option("--ablation", is_flag=True, help="Full / no IEBins / no DSA / neither on generator scenarios (paper Table 2).")
@click.option("--scenarios", is_flag=True, help="Moving-target tables on generator scenarios (paper Tables 6-8).")
@click.option("--seed", "seed_text", default=None, help=f"Generator seeds, comma separated (default {','.join(map(str, EVAL_SEEDS))}).")
@click.option("--frames", type=click.IntRange(1, 1000), default=8, show_default=True,
              help="Frames per generated sequence (1-1000).")
@click.option("--size", default=None, help="Generated sequence size WxH (default: the bundle's net size).")
@click.option("--iterations", type=int, default=None, help="IEBins steps T (default: the bundle's).")
@click.option("--no-dsa", is_flag=True, help="Turn dynamic scale alignment off.")
@click.option("--dsa-everywhere", is_flag=True,
              help="DSA pastes every aligned object's depth (the paper's rule; as dimde-infer --dsa-everywhere).")
@click.option("--foot-horizon", is_flag=True,
              help="DSA's ground samples moved back to each object's foot along the road plane (as dimde-infer --foot-horizon).")
@click.option("--no-dynamic", is_flag=True, help="Turn the dynamic net off.")
@click.option("--motion-depth/--no-motion-depth", default=None,
              help="Depth-aware motion masks (static net first) or flow-only ones (default), as dimde-infer "
                   "(both drop objects flat on the road).")
@click.option("--no-depth-gate", is_flag=True, help="Flow-only masks on every frame, whatever the static depth (as "
              "dimde-infer --no-depth-gate).")
@click.option("--no-persist", is_flag=True, help="Declare every object the two-frame motion test finds (as dimde-infer --no-persist).")
@click.option("--grow/--no-grow", default=None,
              help="Grow declared objects over their own static depth (as dimde-infer; default: on).")
@click.option("--mask-gap", type=click.IntRange(1, 3), default=None,
              help=f"Road-bounded flow-only masks from frames t and t - N (as dimde-infer --mask-gap).  "
                   f"[default: {EngineConfig().mask_gap}]")
@click.option("--no-road-bound", is_flag=True, help="Flow-only masks without the road's bound on static parallax (as dimde-infer --no-road-bound).")
@click.option("--no-contact", is_flag=True, help="The road bound without each object's foot (as dimde-infer --no-contact).")
@click.option("--no-join-flow", is_flag=True, help="Gated frames keep the depth-aware test's objects alone (as dimde-infer --no-join-flow).")
@click.option("--no-nearer", is_flag=True, help="Depth-aware masks keep the objects a nearer static surface explains (as dimde-infer --no-nearer).")
@click.option("--no-trim", is_flag=True, help="Object masks as the flow gives them, not cut to their colours (as dimde-infer --no-trim).")
@click.option("--no-temporal", is_flag=True, help="No temporal fusion across frames (as dimde-infer --no-temporal).")
@click.option("--motion-scale", type=click.IntRange(1, 4), default=2, show_default=True,
              help="Motion masks at this multiple of the net size when the frames are that large.")
@click.option("--masks", type=click.Choice(MASK_SOURCES), default="flow", show_default=True,
              help="Moving-object masks: the engine's own (flow: flow-only, depth-aware with --motion-depth), or the "
                   "generator's labels (gt: an oracle that separates mask errors from depth and DSA errors; "
                   "generator data only).")
@click.option("--camera-height", type=float, default=None,
              help="Metres from the road to the camera: metric depth from the road plane; also scores without scaling.")
@click.option("--fit", type=click.Choice(FITS), default=EngineConfig().fit, show_default=True,
              help="Net input for frames whose camera differs from the model's (as dimde-infer --fit).")
@click.option("--aspect", "aspect_text", default=None,
              help="Real frames: centre-crop each (image, ground truth, K) to this aspect ratio first, W:H "
                   "(e.g. 16:9), as a camera of that shape sees the scene.")
@click.option("--provider", type=click.Choice(["auto", "cpu", "cuda", "tensorrt"]), default="auto", show_default=True,
              help="onnxruntime execution provider (auto: TensorRT, then CUDA, then CPU, whichever is installed).")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="CPU threads per session.")
@click.option("--json", "json_path", default=None, help="Write all results to FILE (JSON).")
@click.option("--markdown", "as_markdown", is_flag=True, help="Print README-ready markdown tables.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bar on stderr.")
@debug_option
@handle_errors
def main(bundle: str | None, data: str | None, fmt: str | None, pred_dir: str | None, gt_dir: str | None,
         flicker_dirs: tuple[str, ...], boxes: str | None, run_dir: str | None,
         max_depth: float | None, crop: str | None, ablation: bool, scenarios: bool, seed_text: str | None,
         frames: int, size: str | None, iterations: int | None, no_dsa: bool, dsa_everywhere: bool, foot_horizon: bool,
         no_dynamic: bool,
         motion_depth: bool | None, no_depth_gate: bool, no_persist: bool, grow: bool | None, mask_gap: int | None, no_road_bound: bool, no_contact: bool, no_join_flow: bool, no_nearer: bool, no_trim: bool, no_temporal: bool, motion_scale: int, masks: str, camera_height: float | None, fit: str, aspect_text: str | None, provider: str, threads: int | None, json_path: str | None, as_markdown: bool, progress: bool, debug: bool) -> None:
    """Score depth against ground truth: all / static / dynamic pixels, object scale errors, boundaries."""
    check_output_file(json_path, "--json")
    if (pred_dir is None) != (gt_dir is None):
        raise DimdeError("--pred and --gt go together")
    if (boxes is None) != (run_dir is None):
        raise DimdeError("--boxes and --run go together")
    if data is not None and not data.strip():
        raise DimdeError("--data needs a folder, got an empty name")
    if aspect_text is not None and data is None:
        raise DimdeError("--aspect crops the real frames given with --data")
    engine_flags = [f for f, on in (("--fit", fit != EngineConfig().fit), ("--no-dsa", no_dsa),
                                    ("--dsa-everywhere", dsa_everywhere), ("--foot-horizon", foot_horizon),
                                    ("--no-dynamic", no_dynamic)) if on]
    if engine_flags and not (data or ablation or scenarios):
        raise DimdeError(f"{engine_flags[0]} sets up the engine for frames it runs on (--data, --ablation, "
                         f"--scenarios); --pred/--gt, --flicker and --boxes score outputs already written")
    if not (data or pred_dir or ablation or scenarios or flicker_dirs or boxes):
        raise DimdeError("nothing to do: pass --data DIR, --pred DIR --gt DIR, --flicker DIR, --ablation or --scenarios")
    if masks == "gt" and motion_depth:
        raise DimdeError("--masks gt replaces the motion masks; --motion-depth (a way to compute them) "
                         "does not combine with it")
    if masks == "gt" and grow:
        raise DimdeError("--masks gt replaces the motion masks; --grow (a way to shape them) does not combine with it")
    mask_gap = mask_gap_for(mask_gap, bool(motion_depth), not no_road_bound, EngineConfig().mask_gap)
    engine = EngineConfig(iterations=iterations, use_dsa=not no_dsa, use_dynamic=not no_dynamic, provider=provider,
                          dsa_hole_tol=None if dsa_everywhere else EngineConfig().dsa_hole_tol,
                          dsa=replace(EngineConfig().dsa, foot_horizon=foot_horizon),
                          threads=threads, motion_depth=bool(motion_depth), depth_gate=DepthGateConfig(enabled=not no_depth_gate, join_flow=not no_join_flow),
                          motion_scale=motion_scale, fit=fit,
                          mask_gap=mask_gap,
                          ground=GroundConfig(camera_height=camera_height, enabled=camera_height is not None),
                          persist=PersistConfig(enabled=not no_persist), source_mask=SourceMaskConfig(trim=ColourTrimConfig(enabled=not no_trim)),
                          screen=with_grow(ScreenConfig(), grow),
                          motion=replace(MotionConfig(), ground_bound=replace(MotionConfig().ground_bound,
                                                                              enabled=not no_road_bound,
                                                                              contact=not no_contact),
                                         nearer=replace(MotionConfig().nearer, enabled=not no_nearer)),
                          temporal=replace(EngineConfig().temporal, enabled=not no_temporal))
    cfg = EvalConfig(engine=engine, progress=progress, masks=masks, aspect=_aspect(aspect_text))
    out: dict[str, Any] = {}
    text: list[str] = []
    if pred_dir is not None:
        base = protocol_for(fmt) if fmt and fmt != "synthetic" else SYNTH_METRICS
        mcfg = replace(base, max_depth=max_depth or base.max_depth, crop=crop or base.crop)
        res = score_dirs(pred_dir, gt_dir, mcfg)  # type: ignore[arg-type]
        out["files"] = res
        text.append(markdown_results({"files": res}) if as_markdown else _headline("files", res["metrics"]))
    if data is not None:
        res = evaluate(bundle, data, fmt, cfg)
        out.update(res)
        for name, r in res["results"].items():
            shown = name if cfg.aspect is None else f"{name} (cropped to {cfg.aspect:.3g}:1)"
            text.append(markdown_results({name: r}) if as_markdown else _headline(shown, r["metrics"]))
            if camera_height is not None and not r.get("baseline"):
                text.append(_metric_line(name, r["metrics"], r.get("road_plane")))
    if flicker_dirs:
        from dimde_measure.flicker import flicker_of_run
        out["flicker"] = [flicker_of_run(d) for d in flicker_dirs]
        text.extend(f"{r['source']}: road flicker {r['road_flicker']:.4f} (p90 {r['road_flicker_p90']:.4f}), pixel "
                    f"flicker {r['pixel_flicker']:.4f} over {r['pairs']} frame pairs" for r in out["flicker"])
    if boxes:
        from dimde_measure.boxes import score_run
        r = out["boxes"] = score_run(run_dir, boxes)
        text.append(f"{run_dir}: {r['found']} of {r['boxes']} labelled cars found ({r['found_rate']:.2f}; >= "
                    f"{100 * r['found_share']:.0f}% of the box masked), main (near) cars {r['main_found']} of "
                    f"{r['main_boxes']} ({r['main_found_rate']:.2f}); "
                    f"mask outside the boxes {100 * r['outside_share']:.2f}% of the frame ({r['frames']} frames)")
        if r["depth_boxes"]:
            text.append(f"{run_dir}: in the depth, {r['stand_out']} of {r['depth_boxes']} labelled cars stand out "
                        f"(upper body at most {r['rise_max']}x its foot's depth and {r['rise_max']}x nearer than "
                        f"what is above the box; median rise, body / foot, {r['median_depth_rise']:.2f} (passes "
                        f"<= {r['rise_max']}), contrast, above / body, {r['median_depth_contrast']:.2f} (passes "
                        f">= {r['rise_max']})), main (near) cars {r['main_stand_out']} of {r['main_depth_boxes']}")
        else:
            text.append(f"{run_dir}: the depth is not scored (no depth/ PNGs for the labelled frames, or no box "
                        f"tall enough for a profile)")
    gen_size = parse_size(size) if size else None
    if ablation or scenarios:
        b = load_bundle(bundle)
        seeds = _seeds(seed_text)
        if ablation:
            out["ablation"] = run_ablation(b, cfg, seeds, gen_size, frames)
            text.append(markdown_ablation(out["ablation"]) if as_markdown else
                        "\n".join(_row_line(f"ablation {v}", row) for v, row in out["ablation"]["table"].items()))
        if scenarios:
            out["scenarios"] = run_scenarios(b, cfg, seeds, gen_size, frames)
            text.append(markdown_scenarios(out["scenarios"]) if as_markdown else
                        "\n".join(_row_line(f"{s} {v}", row) for rows in out["scenarios"]["rows"].values()
                                  for s, per in rows.items() for v, row in per.items()))
    if json_path:
        atomic_write_text(json_path, json.dumps(json_safe(out), indent=2, allow_nan=False) + "\n")
    click.echo("\n".join(text))


if __name__ == "__main__":
    main()
