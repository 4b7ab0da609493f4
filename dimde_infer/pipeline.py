"""Video -> depth files: decode, prepare, graphs (the engine), finish and writer threads joined by
bounded queues (`_pipeline`).

Memory stays flat however long the video: at most `queue_size` decoded frames, half as many prepared
and net-size frames and `queue_size` results wait between the threads, latency statistics are
fixed-size histograms, and per-frame records go straight to `frames.jsonl` (the summary keeps a float
per frame for the road-plane and depth-flow figures).

Output contract (docs/ARCHITECTURE.md, "Run folder"): `depth/NNNNNN.png` always (NNNNNN = source frame index), optional
`npy/`, `color/`, `mask/`, `ply/`, `preview.mp4`; `frames.jsonl` (a line per frame, appended only once
all of that frame's files are renamed into place, so a line means "complete"); `run.json` (what the
run is, written at start: lets `--resume` check it continues the same job); `summary.json` at the end.
Every file is written whole or not at all; `frames.jsonl` grows by whole lines, and a resume drops a
torn last line.
"""
from __future__ import annotations

import json
import queue
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from threadpoolctl import threadpool_limits

from . import writers
from .atomic import atomic_write_text
from .clock import LatencyStats
from . import camera
from .camera import parse_intrinsics  # noqa: F401 (public here since the first release)
from .engine import DepthEngine
from .finish import FrameResult, NetFrame, finish
from .run_summary import run_summary
from .errors import DimdeError
from .runfolder import (PER_FRAME_DIRS, RunLock, check_out_dir, fingerprint, foreign_files, frame_path, new_run_id,
                        remove_outputs, same_input, setting_difference, write_marker)
from .sources import Frame, FrameSource, SourceOptions, StreamBrokenError, first_frame, open_source

SAVE_KINDS = ("npy", "color", "video", "mask", "overlay", "ply")
RUN_FORMAT = "dimde-run/1"
# seconds a thread may hold the GIL before the interpreter asks it to hand over (CPython's default 0.005).
# The five threads mostly run NumPy / OpenCV / onnxruntime calls that release the GIL, between short
# Python stretches; at the default the forced hand-overs cost the 720p clip 7% of its frame rate on 2
# cores (four alternate runs of dimde-infer --save color,video: 9.60-10.04 frames/s at 0.02 against
# 8.58-9.47 at 0.005; 0.05 and 0.2 were slower again)
GIL_SWITCH_S = 0.02


# threads of NumPy's BLAS in a video process (process-wide for the pthreads OpenBLAS NumPy's wheels
# carry; threadpoolctl limits the BLAS libraries loaded when it is called). Its calls there are tiny (the
# road plane's RANSAC scores [2000, 3] x [3, 150], a few 3x3 solves) and two OpenBLAS threads keep
# spinning after each one, taking a core from the five pipeline threads: the 720p clip with --save
# color,video at 9.0-12.8 frames/s with NumPy's default of one BLAS thread per core, 11.0-15.5 with one
# (four alternating pairs of runs)
BLAS_THREADS = 1


def tune_process_for_pipeline() -> None:
    """Set this process's GIL switch interval to GIL_SWITCH_S and its BLAS pools to BLAS_THREADS:
    process-wide, so only for a process that exists to run videos (dimde-infer, dimde-batch and its pool
    workers, dimde-bench), never on import."""
    sys.setswitchinterval(GIL_SWITCH_S)
    threadpool_limits(limits=BLAS_THREADS, user_api="blas")


@dataclass(frozen=True)
class InferOptions:
    """What to write, which frames to read (`source`) and the camera: the user's intrinsics, or square
    pixels at `fov` degrees of horizontal field of view."""

    save: tuple[str, ...] = ()
    side_by_side: bool = False
    intrinsics: camera.UserIntrinsics | None = None
    fov: float = camera.DEFAULT_FOV_DEG   # degrees, horizontal: the assumed camera when intrinsics is None
    source: SourceOptions = field(default_factory=SourceOptions)   # stride, max frames, start / end seconds
    resume: bool = False
    overwrite: bool = False
    queue_size: int = 4
    ply_step: int = 1
    video_fps: float | None = None


# ------------------------------------------------------------------------------- output folder

def prepare_output_dir(out_dir: Path) -> None:
    """Create the output folder; DimdeError (one line) if it is a file or not writable."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DimdeError(f"--out {out_dir} is a file, not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / f".dimde-write-test-{threading.get_ident()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise DimdeError(f"--out {out_dir} is not writable ({exc.strerror or type(exc).__name__})") from None


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Whole JSON lines of frames.jsonl (a torn or unparsable line is dropped)."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("index"), int):
            records.append(rec)
    return records


def _sort_jsonl(path: Path) -> None:
    """Rewrite frames.jsonl in frame order, one line per frame (after a resume mixed old and new lines)."""
    records = {r["index"]: r for r in _read_jsonl(path)}
    atomic_write_text(path, "".join(json.dumps(records[k]) + "\n" for k in sorted(records)))


# ----------------------------------------------------------------------------------- run state

@dataclass
class _RunState:
    """Bookkeeping shared by the threads of one run."""

    out_dir: Path
    opts: InferOptions
    stats: LatencyStats = field(default_factory=LatencyStats)
    written: int = 0
    skipped: int = 0
    flagged: int = 0
    ego_vehicle: int = 0                 # frames written with the ego vehicle's bonnet left out of the masks
    colour: writers.ColourRange | None = None
    writer_error: BaseException | None = None
    finish_error: BaseException | None = None   # the finish thread's: frames finished before it are written
    last_written_at: float | None = None
    ground: list = field(default_factory=list)   # per written frame: the engine's road-plane record
    depth_flow: list = field(default_factory=list)   # per written frame measured: FrameResult.depth_flow
    depth_aware: int = 0                 # frames written whose masks the depth gate gave the depth-aware test
    preview_codec: str | None = None
    resumed: dict = field(default_factory=dict)  # --resume: the complete frames' frames.jsonl records by index


_END = object()


@dataclass(frozen=True)
class _Failure:
    """Decoder error passed through the queue (raised once every good frame is written)."""

    error: BaseException


def _put(q: "queue.Queue[Any]", item: Any, stop: threading.Event) -> bool:
    """Put into a bounded queue, giving up when `stop` is set; True if the item went in."""
    while not stop.is_set():
        try:
            q.put(item, timeout=0.05)
            return True
        except queue.Full:
            continue
    return False


def _decode_worker(source: FrameSource, q: "queue.Queue[Any]", stop: threading.Event) -> None:
    """Decode thread: (frame, decode ms) into q, then _END or a _Failure."""
    try:
        frames = iter(source)
        while True:
            t0 = time.perf_counter()
            frame = next(frames, None)
            if frame is None:
                break
            if not _put(q, (frame, 1e3 * (time.perf_counter() - t0)), stop):
                return
        _put(q, _END, stop)
    except BaseException as exc:  # noqa: BLE001 - handed to the main thread, raised there
        _put(q, _Failure(exc), stop)


# -------------------------------------------------------------------------------------- writer

class _Writer:
    """Writes every output of a frame, then its frames.jsonl line; runs in its own thread."""

    def __init__(self, state: _RunState, K: np.ndarray, fps: float | None,
                 on_frame: Callable[[int], None] | None) -> None:
        self.state = state
        self.K = K
        self.fps = fps
        self.on_frame = on_frame
        self.video: writers.PreviewVideoWriter | None = None
        self.pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dimde-png")
        self.jsonl = open(state.out_dir / "frames.jsonl", "a", encoding="utf-8")

    def _colour_range(self, depth: np.ndarray) -> writers.ColourRange:
        """The video's fixed colour range: from the first frame written, kept in run.json."""
        st = self.state
        if st.colour is None:
            st.colour = writers.colour_range_from(depth)
            run = json.loads((st.out_dir / "run.json").read_text(encoding="utf-8"))
            run["colour_range"] = st.colour.to_dict()
            atomic_write_text(st.out_dir / "run.json", json.dumps(run, indent=2) + "\n")
        return st.colour

    def _colour_image(self, frame: Frame, depth: np.ndarray) -> np.ndarray:
        """Colourised depth (optionally beside the input frame), BGR uint8."""
        img = writers.colourise(depth, self._colour_range(depth))
        return writers.side_by_side(frame.image, img) if self.state.opts.side_by_side else img

    def _video_frame(self, image: np.ndarray) -> None:
        """Append to the preview MP4, opening it on the first frame."""
        if self.video is None:
            self.video = writers.PreviewVideoWriter(self.state.out_dir / "preview.mp4", self.fps or 10.0,
                                                    (image.shape[1], image.shape[0]))
            self.state.preview_codec = self.video.codec
        self.video.write(image)

    def write(self, frame: Frame, result: FrameResult | None, t_started: float, decode_ms: float) -> None:
        """Write a processed frame's files and record; for a resumed (skipped) frame only its preview."""
        st, save, out = self.state, self.state.opts.save, self.state.out_dir
        if result is None:
            if "video" in save:
                depth = writers.read_depth_png(frame_path(out, "depth", frame.index))
                if depth is not None:
                    self._video_frame(self._colour_image(frame, depth))
            if self.on_frame is not None:
                self.on_frame(1)
            return
        t0 = time.perf_counter()
        # the two PNG encodes (the writer's cost at 720p) run side by side: OpenCV releases the GIL
        depth_png = self.pool.submit(writers.encode_depth_png, result.depth)
        colour_png = None
        if "color" in save or "video" in save:
            colour = self._colour_image(frame, result.depth)
            if "color" in save:
                colour_png = self.pool.submit(writers.encode_colour_png, colour)
            if "video" in save:
                self._video_frame(colour)
        writers.write_bytes(frame_path(out, "depth", frame.index), depth_png.result())
        if colour_png is not None:
            writers.write_bytes(frame_path(out, "color", frame.index), colour_png.result())
        if "npy" in save:
            writers.write_depth_npy(frame_path(out, "npy", frame.index), result.depth)
        if "mask" in save:
            writers.write_mask_png(frame_path(out, "mask", frame.index), result.labels)
        if "overlay" in save:
            writers.write_colour_png(frame_path(out, "overlay", frame.index), writers.overlay(frame.image, result.labels))
        if "ply" in save:
            writers.write_ply(frame_path(out, "ply", frame.index), result.depth, frame.image, result.K,
                              st.opts.ply_step)
        now = time.perf_counter()
        self._record(frame, result, {"decode": decode_ms, "write": 1e3 * (now - t0),
                                     "end_to_end": decode_ms + 1e3 * (now - t_started)})

    def _record(self, frame: Frame, result: FrameResult, extra_ms: dict[str, float]) -> None:
        """Append the frame's frames.jsonl line and its latencies (engine stages + decode, write, end_to_end)."""
        st = self.state
        ms = {k: round(v, 3) for k, v in {**result.timings_ms, **extra_ms}.items()}
        sigma = result.mean_sigma()
        rec = {"index": frame.index, "time_s": None if frame.time_s is None else round(frame.time_s, 6),
               "source": frame.name,
               "objects": [{**o.to_dict(), "mask_value": writers.mask_value(o.label)} for o in result.objects],
               "beta": [o.beta for o in result.objects],
               "mean_sigma": None if sigma is None else round(sigma, 6),
               "scale": round(result.scale, 6), "iterations": result.iterations,
               "ms": ms, "flags": list(result.flags)}
        if result.ground is not None:
            rec["ground"] = dict(result.ground)
            st.ground.append(result.ground)
        if result.temporal is not None:
            rec["temporal"] = dict(result.temporal)
        if result.depth_flow is not None:
            rec["depth_flow_error"] = round(result.depth_flow, 6)
            st.depth_flow.append(result.depth_flow)
        st.depth_aware += "depth_aware" in result.flags
        self.jsonl.write(json.dumps(rec) + "\n")
        self.jsonl.flush()
        for stage, v in ms.items():
            st.stats.add(stage, v)
        st.written += 1
        st.flagged += bool(result.flags and any(f.startswith("nonfinite") for f in result.flags))
        st.ego_vehicle += "ego_vehicle" in result.flags
        st.last_written_at = time.perf_counter()
        if self.on_frame is not None:
            self.on_frame(1)

    def close(self, keep_video: bool) -> None:
        """Close frames.jsonl and finish (or drop) the preview video."""
        self.pool.shutdown(wait=True)
        self.jsonl.close()
        if self.video is None:
            return
        if keep_video:
            self.video.close()
        else:
            self.video.abort()


def _finish_worker(engine: DepthEngine, q_net: "queue.Queue[Any]", q_out: "queue.Queue[Any]", state: _RunState,
                   stop: threading.Event) -> None:
    """Finish thread: bring each frame's net-size result to the source size (`finish.finish`) and hand it
    to the writer, until _END (passed on). On an error it stops the run (the summary says it) and hands
    nothing more on; the writer still writes the frames finished before it."""
    while True:
        item = q_net.get()
        if item is _END:
            q_out.put(_END)
            return
        frame, nets, t_started, decode_ms = item
        if state.writer_error is not None or state.finish_error is not None:
            continue  # keep draining so the engine thread never blocks
        try:
            result = None if nets is None else finish(nets, engine.cfg.source_mask)
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            state.finish_error = exc
            stop.set()
            continue
        q_out.put((frame, result, t_started, decode_ms))


def _writer_worker(writer: _Writer, q: "queue.Queue[Any]", stop: threading.Event) -> None:
    """Writer thread: drain q until _END; on an error remember it and ask everyone to stop."""
    while True:
        item = q.get()
        if item is _END:
            return
        if writer.state.writer_error is not None:
            continue  # keep draining so the engine thread never blocks
        try:
            writer.write(*item)
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            writer.state.writer_error = exc
            stop.set()


# ---------------------------------------------------------------------------------------- run

def _complete_frames(out_dir: Path, save: tuple[str, ...]) -> tuple[set[int], list[dict[str, Any]]]:
    """Frames whose outputs all exist and that have a frames.jsonl line: (indices, their records)."""
    kinds = ["depth"] + [k for k in save if k in PER_FRAME_DIRS]
    done, keep = set(), []
    for rec in _read_jsonl(out_dir / "frames.jsonl"):
        idx = rec["index"]
        if idx in done:
            continue
        if all(frame_path(out_dir, k, idx).is_file() and frame_path(out_dir, k, idx).stat().st_size > 0
               for k in kinds):
            done.add(idx)
            keep.append(rec)
    return done, keep


def _run_record(source: FrameSource, engine: DepthEngine, opts: InferOptions, K: np.ndarray,
                k_source: str) -> dict[str, Any]:
    """What this run is (input, bundle, settings): the content of run.json, as it reads back (tuples as
    lists), so that --resume compares like with like."""
    cfg = engine.cfg
    return json.loads(json.dumps({"format": RUN_FORMAT, "run_id": new_run_id(), "input": str(Path(source.path).resolve()),
            "input_kind": source.kind, "input_fingerprint": fingerprint(source.path),
            "source_size": {"height": int(source.size[0]), "width": int(source.size[1])},
            "bundle": {"name": engine.bundle.name, "path": str(engine.bundle.path),
                       "manifest_sha256": engine.bundle.manifest_sha256},
            "engine": {"iterations": engine.iterations, "use_dsa": cfg.use_dsa,
                       "screen": asdict(cfg.screen), "persist": asdict(cfg.persist), "bonnet": asdict(cfg.bonnet), "source_mask": asdict(cfg.source_mask),
                       "use_dynamic": cfg.use_dynamic, "temporal": asdict(cfg.temporal), "ground": asdict(cfg.ground),
                       "motion_depth": cfg.motion_depth, "motion_scale": cfg.motion_scale, "motion_fit": cfg.motion_fit,
                       "motion": asdict(cfg.motion),
                       "mask_gap": cfg.mask_gap, "gap_flow": cfg.gap_flow, "depth_gate": asdict(cfg.depth_gate),
                       "dsa": asdict(cfg.dsa), "dsa_between_steps": cfg.dsa_between_steps,
                       "dsa_hole_tol": cfg.dsa_hole_tol, "deblock": cfg.deblock,
                       "dynamic_crop": cfg.dynamic_crop, "dynamic_margin": cfg.dynamic_margin, "fit": cfg.fit,
                       "net_size": list(_net_hw(engine, tuple(source.size), K))},
            "intrinsics": {"K": K.tolist(), "source": k_source},
            "stride": opts.source.stride, "first_frame": first_frame(source),
            "save": list(opts.save), "side_by_side": opts.side_by_side,
            "colour_range": None}))


def _start_run(out_dir: Path, run: dict[str, Any], opts: InferOptions,
               ) -> tuple[dict[int, dict[str, Any]], writers.ColourRange | None]:
    """Check/prepare the (locked) folder for a fresh or resumed run; returns (complete frames' frames.jsonl
    records by index, colour range).

    The folder must be new, empty, or a dimde-infer run's own (run.json); nothing else in it is touched."""
    keep: list[dict[str, Any]] = []
    colour = None
    marker = out_dir / "run.json"
    owned = marker.is_file()
    foreign = foreign_files(out_dir, owned)
    if foreign:
        what = "a dimde-infer run's outputs" if owned else "dimde-infer outputs (no run.json)"
        raise DimdeError(f"--out {out_dir} holds {len(foreign)} file(s) besides {what}, e.g. {foreign[0].name}; "
                         f"choose a new or empty folder (nothing was changed)")
    if opts.resume and not owned:
        raise DimdeError(f"--resume: {out_dir} has no run.json (not a dimde-infer run folder); "
                         f"use another --out or --overwrite")
    if opts.resume:
        try:
            old = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            raise DimdeError(f"--resume: {marker} is unreadable; rerun with --overwrite") from None
        if not isinstance(old, dict):
            raise DimdeError(f"--resume: {marker} is not a dimde-infer run record; rerun with --overwrite")
        for key in ("input", "bundle", "engine", "intrinsics", "stride", "first_frame", "side_by_side"):
            if old.get(key) != run[key]:
                raise DimdeError(f"--resume: {out_dir} was made with a different {key} "
                                 f"({setting_difference(old.get(key), run[key])}); use another --out or --overwrite")
        if "input_fingerprint" in old and not same_input(old["input_fingerprint"], run["input_fingerprint"]):
            raise DimdeError(f"--resume: the input {run['input']} is not the same file or folder as when this run started "
                             f"(its size or content changed); use another --out or --overwrite")
        run["run_id"] = old.get("run_id", run["run_id"])
        if old.get("colour_range"):
            try:
                colour = writers.ColourRange(**old["colour_range"])
            except (TypeError, ValueError):
                raise DimdeError(f"--resume: {marker} holds a malformed colour range; rerun with --overwrite") from None
            run["colour_range"] = old["colour_range"]
        remove_outputs(out_dir, everything=False)
        _, keep = _complete_frames(out_dir, opts.save)
        atomic_write_text(out_dir / "frames.jsonl", "".join(json.dumps(r) + "\n" for r in keep))
    elif owned:
        if not opts.overwrite:
            raise DimdeError(f"--out {out_dir} already holds a dimde-infer run; pass --resume to "
                             f"continue it or --overwrite to replace it")
        remove_outputs(out_dir, everything=True)
    (out_dir / "summary.json").unlink(missing_ok=True)
    write_marker(out_dir, run)
    if not opts.resume:
        atomic_write_text(out_dir / "frames.jsonl", "")
    return {r["index"]: r for r in keep}, colour


def _net_hw(engine: DepthEngine, src_hw: tuple[int, int], K: np.ndarray) -> tuple[int, int]:
    """(height, width) of the net input the engine uses for a source of src_hw pixels with intrinsics K."""
    g = engine.geometry_for(src_hw, K)
    return g.height, g.width


def assumed_intrinsics_text(fov: float) -> str:
    """How K is made when none is given (stderr and summary.json)."""
    return (f"assumed: square pixels, horizontal field of view {fov:g} degrees, principal point at the image "
            f"centre (set --intrinsics fx,fy,cx,cy or --fov DEGREES)")


def resolve_intrinsics(engine: DepthEngine, source: FrameSource, opts: InferOptions) -> tuple[np.ndarray, str]:
    """K (source pixels) and where it came from: the user's values, else square pixels at opts.fov."""
    h, w = source.size
    if opts.intrinsics is not None:
        k, where = camera.for_image(opts.intrinsics, (h, w))
        k = camera.check(k, "--intrinsics")
        return camera.check_for_frame(k, (h, w), "--intrinsics"), where
    return camera.from_fov(h, w, opts.fov), assumed_intrinsics_text(opts.fov)


def run_video(source: str | Path | FrameSource, out_dir: str | Path, engine: DepthEngine,
              opts: InferOptions | None = None, on_frame: Callable[[int], None] | None = None,
              stop: threading.Event | None = None) -> dict[str, Any]:
    """Depth for every frame of `source` into out_dir; returns the summary (also in summary.json).

    `stop` (set it, e.g. from a SIGINT handler) ends the run after the frame in flight; the summary's
    status is then "interrupted". A stream that breaks mid-way writes every good frame, then raises
    StreamBrokenError (summary status "broken"); other input/writer errors raise DimdeError likewise.
    """
    opts = opts or InferOptions()
    bad = [s for s in opts.save if s not in SAVE_KINDS]
    if bad:
        raise DimdeError(f"unknown --save kind(s) {', '.join(bad)} (choose from {', '.join(SAVE_KINDS)})")
    if opts.resume and opts.overwrite:
        raise DimdeError("--resume and --overwrite exclude each other")
    if isinstance(source, (str, Path)):
        source = open_source(source, opts.source)
    out_dir = Path(out_dir)
    K, k_source = resolve_intrinsics(engine, source, opts)
    run = _run_record(source, engine, opts, K, k_source)
    check_out_dir(out_dir, source.path)
    engine.reset()
    engine.warmup(tuple(source.size), K)     # smoke-tests the bundle before any output exists
    prepare_output_dir(out_dir)
    lock = RunLock(out_dir)
    lock.acquire()
    try:
        return _run_locked(source, out_dir, engine, opts, run, K, on_frame, stop)
    except OSError as exc:
        raise DimdeError(f"cannot write to {out_dir}: {exc.strerror or exc} (frames written so far are kept)") from None
    finally:
        lock.release()


def _run_locked(source: FrameSource, out_dir: Path, engine: DepthEngine, opts: InferOptions, run: dict[str, Any],
                K: np.ndarray, on_frame: Callable[[int], None] | None, stop: threading.Event | None) -> dict[str, Any]:
    """The body of `run_video` once the folder is checked and locked."""
    resumed, colour = _start_run(out_dir, run, opts)
    done = set(resumed)
    state = _RunState(out_dir=out_dir, opts=opts, colour=colour, resumed=resumed)
    stop = stop or threading.Event()
    engine.reset()
    t_start = time.perf_counter()
    status, error = _pipeline(source, engine, state, K, done, on_frame, stop)
    wall = time.perf_counter() - t_start
    if opts.resume:
        _sort_jsonl(out_dir / "frames.jsonl")
    summary = run_summary(source, engine, state, run, status, error, wall)
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    if error is not None:
        if isinstance(error, DimdeError):
            raise error
        if isinstance(error, OSError):
            raise DimdeError(f"cannot write to {out_dir}: {error}") from error
        raise error
    return summary


def _pipeline(source: FrameSource, engine: DepthEngine, state: _RunState, K: np.ndarray,
              done: set[int], on_frame: Callable[[int], None] | None,
              stop: threading.Event) -> tuple[str, BaseException | None]:
    """Run decode -> prepare -> graphs -> finish -> writer until the end, a stop request or an error:
    (status, error).

    Five threads: decode, prepare (resize, normalise, flow and ego-motion; the masks too without the road
    bound, else the mask test waits for the static depth in the main thread: `DepthEngine.prepare`), the main thread
    (graphs, IEBins, DSA at the net size: `DepthEngine.infer_nets`), finish (the source-size mask and
    composite: `finish.finish`) and the writer, so on two cores the OpenCV work of frame n + 1, the
    source size of frame n - 1 and the writing of frame n - 2 overlap the nets of frame n.
    """
    q_in: "queue.Queue[Any]" = queue.Queue(maxsize=state.opts.queue_size)
    q_mid: "queue.Queue[Any]" = queue.Queue(maxsize=max(1, state.opts.queue_size // 2))
    q_net: "queue.Queue[Any]" = queue.Queue(maxsize=max(1, state.opts.queue_size // 2))
    q_out: "queue.Queue[Any]" = queue.Queue(maxsize=state.opts.queue_size)
    decode_stop = threading.Event()
    writer = _Writer(state, K, state.opts.video_fps or source.fps, on_frame)
    failures: list[BaseException] = []
    decoder = threading.Thread(target=_decode_worker, args=(source, q_in, decode_stop), daemon=True,
                               name="dimde-decode")
    replay = _replay_frames(done, engine.history_frames, state.opts.source.stride)
    preparing = threading.Thread(target=_prepare_worker,
                                 args=(q_in, engine, K, done - replay, q_mid, decode_stop, failures), daemon=True,
                                 name="dimde-prepare")
    finishing = threading.Thread(target=_finish_worker, args=(engine, q_net, q_out, state, stop), daemon=True,
                                 name="dimde-finish")
    writing = threading.Thread(target=_writer_worker, args=(writer, q_out, stop), daemon=True,
                               name="dimde-write")
    decoder.start()
    preparing.start()
    finishing.start()
    writing.start()
    status = "complete"
    engine_error: BaseException | None = None
    try:
        status = _engine_loop(q_mid, engine, q_net, state, stop, replay)
    except KeyboardInterrupt:
        status = "interrupted"
    except Exception as exc:  # noqa: BLE001 - finish the files, write the summary, then re-raise
        engine_error = exc
    finally:
        decode_stop.set()
        q_net.put(_END)
        finishing.join()
        writing.join()
        preparing.join(timeout=5.0)
        decoder.join(timeout=5.0)
    error: BaseException | None = (engine_error or state.finish_error or state.writer_error
                                   or (failures[0] if failures else None))
    if error is not None:
        status = "broken" if isinstance(error, StreamBrokenError) else "error"
    writer.close(keep_video=status in ("complete", "interrupted", "broken"))
    return status, error


def _get(q: "queue.Queue[Any]", stop: threading.Event) -> Any:
    """Next item of q, or _END once `stop` is set."""
    while not stop.is_set():
        try:
            return q.get(timeout=0.05)
        except queue.Empty:
            continue
    return _END


def _decoded(q: "queue.Queue[Any]", failures: list[BaseException],
             stop: threading.Event) -> Iterator[tuple[Frame, float]]:
    """Frames from the decode queue until _END or stop; a _Failure is stored in `failures` and ends the stream."""
    while True:
        item = _get(q, stop)
        if item is _END:
            return
        if isinstance(item, _Failure):
            failures.append(item.error)
            return
        yield item


def _replay_frames(done: set[int], history: int, stride: int) -> set[int]:
    """Complete frames to run again, unwritten, on --resume: the `history` frames before each frame
    still to do, so the engine's state across frames (mask persistence) is what the first run had."""
    return {i for i in done if history and any(i + k * stride not in done for k in range(1, history + 1))}


def _prepare_worker(q_in: "queue.Queue[Any]", engine: DepthEngine, K: np.ndarray, done: set[int],
                    q_mid: "queue.Queue[Any]", stop: threading.Event, failures: list[BaseException]) -> None:
    """Prepare thread: peek one frame (frame 0 pairs with frame 1), `engine.prepare` each frame not
    already done, hand (frame, prepared or None, start time, decode ms) on; then _END or a _Failure."""
    try:
        it = _decoded(q_in, failures, stop)
        current = next(it, None)
        ahead = next(it, None) if current is not None else None
        prev_image: np.ndarray | None = None
        need_prev = True
        while current is not None:
            frame, decode_ms = current
            t_started = time.perf_counter()
            prepared = None
            if frame.index in done:
                need_prev = True
            else:
                ref = prev_image if prev_image is not None else (ahead[0].image if ahead is not None else None)
                prepared = engine.prepare(frame.image, prev_bgr=ref if need_prev else None, K=K)
                need_prev = False
            if not _put(q_mid, (frame, prepared, t_started, decode_ms), stop):
                return
            prev_image = frame.image
            current, ahead = ahead, (next(it, None) if ahead is not None else None)
        _put(q_mid, _END, stop)
    except BaseException as exc:  # noqa: BLE001 - handed to the main thread, raised there
        _put(q_mid, _Failure(exc), stop)


def _clip_record(resumed: dict[int, dict[str, Any]], index: int, stride: int) -> dict[str, Any] | None:
    """The latest complete frame's record before `index` that holds the road-plane state (a frame whose
    net gave NaN has none and did not move the scale), walking back over the complete frames."""
    i = index - stride
    while i in resumed:
        if isinstance((resumed[i].get("ground") or {}).get("state"), dict):
            return resumed[i]
        i -= stride
    return None


def _engine_loop(q_mid: "queue.Queue[Any]", engine: DepthEngine, q_net: "queue.Queue[Any]", state: _RunState,
                 stop: threading.Event, replay: set[int]) -> str:
    """Main-thread loop: run the graphs on each prepared frame, hand the net-size results on to the finish
    thread (a replayed complete frame only updates the engine's state and goes on as skipped)."""
    while True:
        item = _get(q_mid, stop)
        if item is _END:
            break
        if isinstance(item, _Failure):
            raise item.error
        frame, prepared, t_started, decode_ms = item
        if prepared is None:
            state.skipped += 1
            _put(q_net, (frame, None, t_started, decode_ms), threading.Event())
            continue
        if frame.index not in state.resumed and frame.index - state.opts.source.stride in state.resumed:
            previous = _clip_record(state.resumed, frame.index, state.opts.source.stride)
            if previous is not None:         # the first frame after complete ones: the scale it had
                engine.restore_clip(previous)
        nets: NetFrame | None = engine.infer_nets(prepared)
        if frame.index in replay:           # its engine state is what counts; its files exist
            state.skipped += 1
            nets = None
        _put(q_net, (frame, nets, t_started, decode_ms), threading.Event())
    failed = state.writer_error is not None or state.finish_error is not None
    return "interrupted" if stop.is_set() and not failed else "complete"
