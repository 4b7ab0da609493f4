"""The content of a run's summary.json: input, bundle, settings, frames, speed, road plane, depth-flow fit.

`run_summary` reads the pipeline's bookkeeping (`pipeline._RunState`: frames written and skipped,
latency statistics, the road-plane and depth-flow records) at the end of a run.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from . import writers
from .engine import DepthEngine, EngineConfig
from .ground import run_summary as ground_run_summary
from .sources import FrameSource, StreamBrokenError


def depth_flow_summary(errors: list[float], depth_aware: int, written: int, cfg: EngineConfig) -> dict[str, Any]:
    """How well the static depth explained the flow over the frames written this run: the median relative
    parallax error (unitless; the depth gate's measure) of the frames it was measured on, and how many
    frames were masked by the depth-aware test (every frame with --motion-depth)."""
    if cfg.motion_depth:
        rule = "--motion-depth: every frame gets depth-aware masks"
    elif not cfg.depth_gate.enabled:
        rule = "the depth gate is off (--no-depth-gate): flow-only masks on every frame"
    elif not cfg.motion.ground_bound.enabled:
        rule = "without the road bound the masks are made before the static net: no frame is gated"
    else:
        rule = (f"a frame gets depth-aware masks where {cfg.motion.depth_tol_gain:g} x error <= "
                f"{cfg.motion.depth_tol_max:g} and error <= {cfg.depth_gate.skill:g} x a constant depth's")
    return {"median_error": round(float(np.median(errors)), 6) if errors else None, "frames_measured": len(errors),
            "depth_aware_frames": written if cfg.motion_depth else depth_aware,
            "note": "relative error of the depth-predicted parallax along the epipolar lines on the static "
                    f"scene (0 = the depth explains the flow); {rule}"}


def run_summary(source: FrameSource, engine: DepthEngine, state: Any, run: dict[str, Any],
                status: str, error: BaseException | None, wall: float) -> dict[str, Any]:
    """The run's summary.json content from the pipeline's state (`pipeline._RunState`), the run record
    (run.json's content), the final status and error, and the run's wall time (s)."""
    fps = None
    if state.written and state.last_written_at is not None:
        fps = round(state.written / max(wall, 1e-9), 3)
    bad_index = error.index if isinstance(error, StreamBrokenError) else None
    return {
        "format": "dimde-summary/1", "status": status,
        "error": None if error is None else " ".join(str(error).split()),
        "input": {"path": run["input"], "kind": source.kind, "width": int(source.size[1]),
                  "height": int(source.size[0]), "fps": source.fps, "frames_expected": source.frame_count()},
        "bundle": run["bundle"], "provider": engine.providers,
        "engine": {**run["engine"], "threads": engine.cfg.threads},
        "intrinsics": run["intrinsics"],
        "options": {"save": list(state.opts.save), "stride": state.opts.source.stride,
                    "max_frames": state.opts.source.max_frames, "start_s": state.opts.source.start_s,
                    "end_s": state.opts.source.end_s, "resume": state.opts.resume,
                    "side_by_side": state.opts.side_by_side},
        "frames": {"written": state.written, "skipped_complete": state.skipped,
                   "complete_total": state.written + state.skipped, "flagged_nonfinite": state.flagged,
                   "bad_index": bad_index, "with_ego_vehicle": state.ego_vehicle},
        "wall_s": round(wall, 3), "fps": fps,
        "timing_note": "fps = frames written / wall time of the threaded decode, prepare, graphs, finish and "
                       "write loop after one warm-up pass; latency_ms per engine stage ('total' = prepare + "
                       "graphs + finish busy time, queue waits excluded), 'decode' = reading the frame, "
                       "'write' = writing its files, 'end_to_end' = decode + the start of prepare to the "
                       "frame's files written (waits between the threads after prepare included, the decode "
                       "queue excluded)",
        "latency_ms": state.stats.summary(),
        "colour_range": None if state.colour is None else state.colour.to_dict(),
        "ground": ground_run_summary(engine.cfg.ground, state.ground),
        "depth_flow": depth_flow_summary(state.depth_flow, state.depth_aware, state.written, engine.cfg),
        "preview": None if state.preview_codec is None else {
            "codec": state.preview_codec, "format": writers.CODEC_NAMES.get(state.preview_codec, state.preview_codec),
            "note": ("H.264" if state.preview_codec == "avc1" else
                     "this OpenCV build has no H.264 encoder; MPEG-4 Part 2 fallback (plays in VLC, mpv, ffplay; "
                     "re-encode with ffmpeg -i preview.mp4 -c:v libx264 for browsers)")},
    }
