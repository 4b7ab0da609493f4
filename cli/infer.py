"""`dimde-infer INPUT --out DIR`: depth for every frame of a video, image folder or image (thin CLI).

The work is in dimde_infer.pipeline.run_video; this file parses options, shows progress and turns
user errors into one line on stderr with exit code 2. Ctrl-C stops after the frame in flight
(exit 130); a second Ctrl-C aborts at once. This module never imports torch.
"""
from __future__ import annotations

import dataclasses
import math
import signal
import sys
import threading
from contextlib import contextmanager
from typing import Any, Callable, Iterator

import click
import numpy as np
from tqdm import tqdm

from dimde_cli.common import COMMAND_SETTINGS, EXIT_INTERRUPTED, debug_option, handle_errors, mask_gap_for, parse_save
from dimde_infer.engine import DepthEngine, EngineConfig
from dimde_infer.net_size import FITS, FOCAL_MAX_ROWS, FOCAL_MAX_SHARE, MIN_NET_SIDE, focal_limit
from dimde_infer.ground import GroundConfig
from dimde_infer.source_mask import SourceMaskConfig
from dimde_infer.errors import DimdeError
from dimde_infer.imaging import MOTION_FITS
from dimde_infer.motion.screen import with_grow
from dimde_infer.camera import DEFAULT_FOV_DEG, read_intrinsics
from dimde_infer.pipeline import SAVE_KINDS, InferOptions, assumed_intrinsics_text, run_video, tune_process_for_pipeline
from dimde_infer.sources import SourceOptions, open_source


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[list[int]]:
    """The first Ctrl-C (SIGINT) or SIGTERM (a service manager's stop) sets `stop`: the run finishes the
    frame in flight and writes its summary; a second one raises KeyboardInterrupt. Yields the list the
    signals received are appended to (the exit status is 128 + the first)."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return

    def handler(signum: int, frame: Any) -> None:
        """Ask the run to stop; a second signal aborts."""
        if stop.is_set():
            raise KeyboardInterrupt
        caught.append(signum)
        stop.set()
        again = "Ctrl-C again" if signum == signal.SIGINT else f"{signal.Signals(signum).name} again"
        click.echo(f"\nstopping after the frame in flight ({again} to abort)", err=True)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield caught
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _end_report(summary: dict[str, Any], out: str, dynamic_size: bool = True) -> str:
    """One-line report of a finished run (the net size and the fit that chose it; a fixed-size bundle's own)."""
    fr = summary["frames"]
    e2e = summary["latency_ms"].get("total", {})
    p50 = f", engine p50 {e2e['p50']:.1f} ms" if e2e else ""
    fps = f" ({summary['fps']:.2f} frames/s{p50})" if summary.get("fps") else ""
    skipped = f", {fr['skipped_complete']} already complete" if fr["skipped_complete"] else ""
    status = "" if summary["status"] == "complete" else f" [{summary['status']}]"
    engine = summary.get("engine") or {}
    net = engine.get("net_size")
    how = f"--fit {engine.get('fit')}" if dynamic_size else "the bundle's fixed size"
    size = f", net {net[1]}x{net[0]} ({how})" if net else ""
    return (f"wrote {fr['written']} frames{skipped} to {out} in {summary['wall_s']:.1f} s{fps}{size}, "
            f"provider {summary['provider'].get('static_net', '?')}{status}")


def _ground_config(base: GroundConfig, camera_height: float | None, on: bool | None) -> GroundConfig:
    """The engine's road-plane settings from --camera-height and --ground-scale/--no-ground-scale."""
    if camera_height is not None and on is False:
        raise DimdeError("--camera-height needs the road-plane fit; drop --no-ground-scale")
    enabled = True if camera_height is not None else base.enabled if on is None else on
    try:
        return dataclasses.replace(base, camera_height=camera_height, enabled=enabled)
    except DimdeError as exc:
        raise DimdeError(f"--camera-height: {exc}") from None


def _source_mask_config(base: SourceMaskConfig, trim: bool | None) -> SourceMaskConfig:
    """The source-size mask settings with --trim / --no-trim (None: the default's)."""
    return base if trim is None else dataclasses.replace(base, trim=dataclasses.replace(base.trim, enabled=trim))


def run_options(fn: Callable[..., Any]) -> Callable[..., Any]:
    """The engine and output options dimde-infer and dimde-batch share (see `settings_from`)."""
    opts = [
        click.option("--bundle", default=None, type=click.Path(), help="Model bundle folder (default: the shipped one)."),
        click.option("--iterations", type=int, default=None, help="IEBins steps T (0..8; default: the bundle's)."),
        click.option("--no-dsa", is_flag=True, help="Paste the dynamic depth without scale alignment."),
        click.option("--dsa-everywhere", is_flag=True,
                     help="Paste every aligned object's depth (the paper's rule), not only where the static "
                          "depth lies behind it (a hole; default: better on generator streets, README, \"DSA "
                          "only on holes\")."),
        click.option("--foot-horizon/--no-foot-horizon", default=None,
                     help="DSA's ground samples below each object moved back to its foot along the road plane "
                          "(objects come out less near; default: off, README \"DSA\")."),
        click.option("--no-dynamic", is_flag=True, help="Skip the dynamic-object net (static depth everywhere)."),
        click.option("--temporal/--no-temporal", default=None, help="Fuse each frame's depth with the last frames' depths carried along the "
                     "flow and ego-motion (steadier depth; default: on, 3 frames)."),
        click.option("--motion-depth/--no-motion-depth", default=None,
                     help="Motion masks from flow plus the static net's depth (finds objects moving along "
                          "epipolar lines, cars at the camera's speed, and more false objects on real footage; "
                          "default: off, flow alone; both drop objects flat on the road)."),
        click.option("--depth-gate/--no-depth-gate", default=None,
                     help="Road-bounded flow-only masks: on a frame whose static depth explains its flow on the "
                          "static scene (within the depth test's tolerance), mask with the depth-aware test instead "
                          "(generated streets; the real clips measured stay flow-only; frames.jsonl flags "
                          "'depth_aware'; default: on)."),
        click.option("--join-flow/--no-join-flow", default=None,
                     help="On a frame the depth gate hands to the depth-aware test, also keep the objects the "
                          "flow-only test finds between frames t and t - 2 (--mask-gap; twice the parallax: more "
                          "of the cars moving at the camera's speed; default: on)."),
        click.option("--contact/--no-contact", default=None,
                     help="Road bound at each object's foot: what the static depth shows standing on the road "
                          "is bounded by the road's parallax at its foot, from both sides (finds more cars on "
                          "generated streets; more false area on real clips whose depth is off; default: on)."),
        click.option("--nearer/--no-nearer", default=None,
                     help="Depth-aware masks: drop false objects on thin near posts. The net's depth often puts a "
                          "lamp post at the depth of the wall behind it; an object that looks static at a nearer "
                          "depth, with the road just below it that near too, is dropped (default: on)."),
        click.option("--road-bound/--no-road-bound", default=None,
                     help="Flow-only masks: below the horizon flow short of the road's parallax is a mover (cars "
                          "at the camera's speed, cars pulling away; the road plane from the static depth; "
                          "default: on)."),
        click.option("--mask-gap", type=click.IntRange(1, 3), default=None,
                     help="Road-bounded flow-only masks from frames t and t - N (1: the last two frames, half the "
                          "parallax, misses more cars moving with the camera; 2 and 3 not with --motion-depth or "
                          f"--no-road-bound, which use the last two frames).  [default: {EngineConfig().mask_gap}]"),
        click.option("--persist/--no-persist", default=None,
                     help="Declare a moving object only where the previous frame also saw motion, and carry "
                          "it through one missed frame (default: the engine's, on)."),
        click.option("--trim/--no-trim", default=None,
                     help="Cut each moving object's mask to the pixels its own colours explain, at the source size "
                          "(the static halo the flow leaves around a car: road, trees; also cuts parts of an "
                          "object coloured like its surroundings; default: on)."),
        click.option("--grow/--no-grow", default=None,
                     help="Grow each declared moving object over the static depth's pixels of its own depth, "
                          "off the road (default: on)."),
        click.option("--motion-scale", type=click.IntRange(1, 4), default=EngineConfig().motion_scale,
                     show_default=True, help="Motion masks at this multiple of the net size when the source is "
                                             "that large (1 = at the net size: faster, misses small and slow objects)."),
        click.option("--motion-fit", type=click.Choice(MOTION_FITS), default=EngineConfig().motion_fit, show_default=True,
                     help="Motion masks at the model's aspect (squash) or the frame's (aspect: square pixels; "
                          "finds more cars beside a 16:9 camera, masks more around them, slower flow)."),
        click.option("--provider", type=click.Choice(["auto", "cpu", "cuda", "tensorrt"]), default="auto",
                     show_default=True, help="onnxruntime execution provider."),
        click.option("--threads", type=click.IntRange(min=1), default=None, help="CPU threads per session (default: onnxruntime's)."),
        click.option("--save", default=None, help=f"Extra outputs, comma-separated: {','.join(SAVE_KINDS)}."),
        click.option("--side-by-side", is_flag=True, help="Colour outputs show the input beside the depth."),
        click.option("--intrinsics", default=None, help="fx,fy,cx,cy in source pixels, a JSON file ({fx, fy, cx, cy} or {K}, "
                     "optional width / height), or KITTI raw's calib_cam_to_cam.txt (P_rect_02)."),
        click.option("--fov", type=click.FloatRange(5.0, 170.0), default=None,
                     help=f"Without --intrinsics: the camera's horizontal field of view in degrees (square pixels, "
                          f"principal point at the centre).  [default: {DEFAULT_FOV_DEG:g}]"),
        click.option("--fit", type=click.Choice(FITS), default=EngineConfig().fit, show_default=True,
                     help="Net input for a frame whose camera differs from the model's: resize so the camera's "
                          "focal length in net pixels is the training camera's, square pixels, at most 4/3 of the "
                          "training rows, a camera of the model's shape at the model's size (focal: the net size "
                          "follows --intrinsics / --fov), keep the aspect at "
                          "the model's pixel count (aspect), or resize to the model's size (squash; README, "
                          "\"Aspect ratio\")."),
        click.option("--camera-height", type=float, default=None,
                     help="Metres from the road to the camera: fit the road plane in every frame and make the "
                          "depth metric (frames.jsonl / summary.json record the fits)."),
        click.option("--ground-scale/--no-ground-scale", default=None,
                     help="Steady the depth scale with the road plane (on with --camera-height; default: the "
                          "engine's)."),
        click.option("--max-frames", type=int, default=None, help="Stop after N frames."),
        click.option("--stride", type=int, default=1, show_default=True, help="Use every N-th source frame."),
        click.option("--resume", is_flag=True, help="Skip frames whose outputs are all complete."),
        click.option("--overwrite", is_flag=True, help="Replace an earlier run in --out."),
        click.option("--quiet", is_flag=True, help="No progress bar and no end report."),
        click.option("--start", "start_s", type=float, default=None, help="Begin at this time of the video, seconds."),
        click.option("--end", "end_s", type=float, default=None, help="Stop before this time of the video, seconds."),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


def settings_from(kw: dict[str, Any]) -> tuple[EngineConfig, InferOptions]:
    """EngineConfig and InferOptions from the `run_options` values (consumed from kw)."""
    source = SourceOptions(stride=kw.pop("stride"), max_frames=kw.pop("max_frames"), start_s=kw.pop("start_s"),
                           end_s=kw.pop("end_s"))
    intrinsics, fov = kw.pop("intrinsics"), kw.pop("fov")
    if intrinsics and fov is not None:
        raise DimdeError("--fov describes the camera when no --intrinsics are given: give one of them")
    if fov is not None and not math.isfinite(fov):
        raise DimdeError(f"--fov must be a horizontal field of view in 5..170 degrees, got {fov}")
    opts = InferOptions(save=parse_save(kw.pop("save")), side_by_side=kw.pop("side_by_side"), source=source,
                        resume=kw.pop("resume"), overwrite=kw.pop("overwrite"),
                        intrinsics=read_intrinsics(intrinsics) if intrinsics else None,
                        fov=DEFAULT_FOV_DEG if fov is None else fov)
    defaults = EngineConfig()
    temporal, motion_depth, persist = kw.pop("temporal"), kw.pop("motion_depth"), kw.pop("persist")
    road_bound, grow, contact, trim = kw.pop("road_bound"), kw.pop("grow"), kw.pop("contact"), kw.pop("trim")
    depth_gate, foot_horizon, nearer = kw.pop("depth_gate"), kw.pop("foot_horizon"), kw.pop("nearer")
    join_flow = kw.pop("join_flow")
    gate = defaults.depth_gate if depth_gate is None else dataclasses.replace(defaults.depth_gate, enabled=depth_gate)
    gate = gate if join_flow is None else dataclasses.replace(gate, join_flow=join_flow)
    motion_depth = defaults.motion_depth if motion_depth is None else motion_depth
    gb = defaults.motion.ground_bound
    gb = dataclasses.replace(gb, enabled=gb.enabled if road_bound is None else road_bound,
                             contact=gb.contact if contact is None else contact)
    motion = dataclasses.replace(defaults.motion, ground_bound=gb)
    if nearer is not None:
        motion = dataclasses.replace(motion, nearer=dataclasses.replace(motion.nearer, enabled=nearer))
    mask_gap = mask_gap_for(kw.pop("mask_gap"), bool(motion_depth), motion.ground_bound.enabled, defaults.mask_gap)
    cfg = EngineConfig(iterations=kw.pop("iterations"), use_dsa=not kw.pop("no_dsa"),
                       dsa_hole_tol=None if kw.pop("dsa_everywhere") else defaults.dsa_hole_tol,
                       use_dynamic=not kw.pop("no_dynamic"),
                       dsa=defaults.dsa if foot_horizon is None else
                       dataclasses.replace(defaults.dsa, foot_horizon=foot_horizon),
                       temporal=defaults.temporal if temporal is None else
                       dataclasses.replace(defaults.temporal, enabled=temporal),
                       motion_depth=motion_depth, motion=motion,
                       depth_gate=gate,
                       motion_scale=kw.pop("motion_scale"), motion_fit=kw.pop("motion_fit"), mask_gap=mask_gap, provider=kw.pop("provider"),
                       threads=kw.pop("threads"),
                       fit=kw.pop("fit"),
                       ground=_ground_config(defaults.ground, kw.pop("camera_height"), kw.pop("ground_scale")),
                       source_mask=_source_mask_config(defaults.source_mask, trim),
                       persist=defaults.persist if persist is None else
                       dataclasses.replace(defaults.persist, enabled=persist),
                       screen=with_grow(defaults.screen, grow))
    return cfg, opts


def _fit_note(summary: dict, dynamic_size: bool = True) -> str | None:
    """One line when the frames went into a net of another shape than the camera's (square-pixel aspect
    ratios, the intrinsics' fx / fy counted, more than 15% apart): with --fit squash, or where the fit could
    not keep the shape (a fixed-size bundle, or the net's 64-pixel shortest side)."""
    src, engine = summary.get("input") or {}, summary.get("engine") or {}
    h, w = src.get("height"), src.get("width")
    net = engine.get("net_size")
    K = (summary.get("intrinsics") or {}).get("K")
    if not (h and w and net):
        return None
    pixel = 1.0 if not K else (K[1][1] / K[0][0])          # a source pixel's width / height
    ratio = (w * pixel / h) / (net[1] / net[0])
    if abs(ratio - 1.0) <= 0.15:
        return None
    stretch = f"a {max(ratio, 1 / ratio):.2f}x stretch"
    if not dynamic_size:
        return (f"fit: the {w}x{h} frames are squashed into the bundle's fixed {net[1]}x{net[0]} net ({stretch}); "
                f"a bundle exported with --dynamic-size keeps square pixels (README, \"Aspect ratio\")")
    if engine.get("fit") == "squash":
        return (f"fit: the {w}x{h} frames are squashed into the {net[1]}x{net[0]} net ({stretch}); --fit focal "
                f"(the default) or --fit aspect keep square pixels (README, \"Aspect ratio\")")
    return (f"fit: the {w}x{h} frames go into a {net[1]}x{net[0]} net ({stretch}: the net's sides are at least "
            f"{MIN_NET_SIDE} pixels and multiples of 32)")


def _focal_note(summary: dict, engine: DepthEngine) -> str | None:
    """With --fit focal on a dynamic-size bundle, one line when the net sees the camera at under half or
    over 1.25x the training camera's focal length, naming the rule that set the size (`net_size.focal_limit`:
    a fish-eye past the row or pixel cap, a long lens at the side floor); nothing for a camera of the
    bundle's shape, which keeps the bundle's size whatever its lens, nor for the row cap's usual 0.6-0.9x."""
    src, cfg = summary.get("input") or {}, summary.get("engine") or {}
    K, net, h, w = (summary.get("intrinsics") or {}).get("K"), cfg.get("net_size"), src.get("height"), src.get("width")
    m = engine.bundle.manifest
    if cfg.get("fit") != "focal" or not (K and net and h and w and m.dynamic_size):
        return None
    rows = FOCAL_MAX_ROWS * engine.training_rows
    reason = focal_limit((h, w), (m.input_size.height, m.input_size.width), np.asarray(K, np.float64),
                         engine.training_focal, rows)
    r = K[1][1] * net[0] / h / engine.training_focal
    if reason in (None, "same shape") or 0.5 <= r <= 1.25:
        return None
    why = {"side floor": f"the net's sides at least {MIN_NET_SIDE} pixels",
           "row cap": f"at most {rows:.0f} rows, {FOCAL_MAX_ROWS:.3g}x the training images'",
           "pixel cap": f"at most {FOCAL_MAX_SHARE:g}x the bundle's pixels"}[reason]
    return f"fit: the net sees this camera at {r:.2f}x the training camera's focal length ({why})"


@click.command("dimde-infer", **COMMAND_SETTINGS)
@click.argument("input_path", metavar="INPUT", type=click.Path())
@click.option("--out", "out_dir", required=True, type=click.Path(), help="Output folder.")
@run_options
@debug_option
@handle_errors
def main(input_path: str, out_dir: str, debug: bool, **kw: Any) -> None:
    """Write a depth map (16-bit PNG, depth x 256) for every frame of INPUT (video, image folder or image).

    Many inputs (or a folder of videos): dimde-batch."""
    bundle, quiet, has_k = kw.pop("bundle"), kw["quiet"], bool(kw["intrinsics"])
    kw.pop("quiet")
    cfg, opts = settings_from(kw)
    tune_process_for_pipeline()
    source = open_source(input_path, opts.source)
    engine = DepthEngine(bundle, cfg)
    show = not quiet and sys.stderr.isatty()
    stop = threading.Event()
    with tqdm(total=source.frame_count(), unit="frame", disable=not show, dynamic_ncols=True,
              desc="depth", file=sys.stderr) as bar, stop_on_signals(stop) as caught:
        summary = run_video(source, out_dir, engine, opts, on_frame=bar.update, stop=stop)
    if not quiet:
        click.echo(_end_report(summary, out_dir, engine.bundle.manifest.dynamic_size), err=True)
        if (summary.get("ground") or {}).get("warning"):
            click.echo(f"road plane: {summary['ground']['warning']}", err=True)
        if not has_k:
            click.echo(f"intrinsics {assumed_intrinsics_text(opts.fov)}", err=True)
        for note in (_fit_note(summary, engine.bundle.manifest.dynamic_size),
                     _focal_note(summary, engine)):
            if note:
                click.echo(note, err=True)
    if summary["status"] == "interrupted":
        sys.exit(128 + caught[0] if caught else EXIT_INTERRUPTED)   # 130 after Ctrl-C, 143 after SIGTERM


if __name__ == "__main__":
    main()
