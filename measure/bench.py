"""Latency benchmark of the real per-frame pipeline, graph costs, projections, optional PyTorch ratios.

What is timed: one thread runs, per frame, decode (next frame of a video file: a generator video
written to a temp folder, or --input) -> `DepthEngine.run` (its own per-stage clock: preprocess,
flow, mask, static, dynamic, iebins_1..T, dsa, upsample, temporal) -> write (16-bit PNG encode +
atomic write to a temp folder). Warm-up frames run first and are not recorded. `dimde-infer`
overlaps decode and write with the engine in threads, so its throughput can be higher than the
serial end-to-end figure here: `pipeline` measures that throughput by running `dimde-infer`'s own
pipeline (decode, prepare, nets, finish and writer threads) on the same video into a temp folder. Percentiles are exact (NumPy, linear interpolation) over the timed
frames; a stage that does not run on a frame (e.g. `dynamic` when no object moves) is summarised
over the frames where it ran (`runs` says how many).

JSON schema (`--json FILE`, "dimde-bench/1"; ms = milliseconds, all keys always present):
  format, bundle {name, path, manifest_sha256, dynamic_size, input_size}
  machine {cpu, cores, load_avg_1m (other work on the machine when the run started), python, platform,
           numpy, onnxruntime, opencv}
  provider, providers (per graph), size {height, width} (net input, pixels), source_size,
  iterations, frames, warmup, input ("generator:<scenario>:seed" or the video path)
  stages.<name>.{p50_ms, p90_ms, p99_ms, mean_ms, runs}
  end_to_end.{p50_ms, p90_ms, p99_ms, mean_ms, fps}          (fps = timed frames / their total time)
  pipeline {frames, wall_s, fps, save, write_ms, note}       (the threaded dimde-infer pipeline, decode to
                                                               written depth PNG and the --save outputs,
                                                               on the same video; write_ms: writer p50/90/99)
  peak_rss_mb                                                 (process peak resident set, MB)
  graphs.<name>.{gflops, gmacs, mbytes, weight_mbytes, params_m, input_shapes, by_op_gflops, uncounted_ops}
      or graphs = {"note": "FLOPs need `pip install onnx`"}
  per_frame {gflops, params_m}                                (static + dynamic + T x iebins_step)
  calibration {cpu_peak_gflops, cpu_bandwidth_gbs, note,
               graphs.<name>.{measured_ms, compute_ms_at_peak, roofline_ms, efficiency}}
  projections.<target>.<fp32|fp16>.{ms, net_ms, fps, projection: true, per_graph, cpu_stages, inputs, paper}
  paper {gflops, params_m, ms.<target>}
  pytorch {ms.<fp32|bf16>.<graph>, ratio.<fp32|bf16>.<graph> (PyTorch ms / ORT ms), ort_ms.<graph>, note}
      or pytorch = {"skipped": "<why>"}
  sweep {param, runs: [{value, size, iterations, stages, end_to_end, per_frame}]} or null
"""
from __future__ import annotations

import json
import os
import platform
import resource
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from dimde_infer.atomic import atomic_write_text
from dimde_infer.bundle import Bundle, load_bundle
from dimde_infer.engine import DepthEngine, EngineConfig
from dimde_infer.imaging import parse_size
from dimde_infer.errors import DimdeError
from .flops import ONNX_MISSING, GraphCost, bundle_input_shapes, count_graph, onnx_available
from dimde_infer.iebins import initial_bins
from .metrics import json_safe
from .projection import (PAPER, TARGETS, Efficiency, calibrate_cpu, measure_bandwidth, measure_cpu_peak,
                         project_all)
from dimde_infer.sources import open_source
from dimde_infer.writers import write_depth_png

FORMAT = "dimde-bench/1"
NET_STAGES = ("static", "dynamic")  # plus iebins_<t>
STAGE_ORDER = ("decode", "preprocess", "flow", "mask", "static", "dynamic") + tuple(
    f"iebins_{t}" for t in range(1, 9)) + ("dsa", "upsample", "temporal", "write")
SWEEP_PARAMS = ("iterations", "size")

# A torch-side runner (built outside the runtime, e.g. by dimde_cli.bench from a checkpoint):
# runner(graph_name, feeds, precision) -> a closure that runs that net once, or None if unsupported.
TorchRunner = Callable[[str, dict[str, np.ndarray], str], Callable[[], Any] | None]


@dataclass(frozen=True)
class BenchConfig:
    """What to benchmark: the engine's settings (EngineConfig: T, provider, threads, motion), frames,
    warm-up, net size (H, W pixels; None: the bundle's), source, targets."""

    engine: EngineConfig = field(default_factory=EngineConfig)
    frames: int = 30
    warmup: int = 5
    size: tuple[int, int] | None = None
    input_video: str | None = None
    scenario: str = "mixed"
    seed: int = 10_000
    targets: tuple[str, ...] = ("rtx2080ti", "jetson-tx2")
    efficiency: Efficiency = field(default_factory=Efficiency)
    calibrate: bool = True
    progress: bool = False
    save: tuple[str, ...] = ()   # extra outputs of the timed pipeline run (dimde-infer --save kinds)


def percentiles(samples: list[float]) -> dict[str, float]:
    """p50 / p90 / p99 / mean of millisecond samples (exact, linear interpolation)."""
    a = np.asarray(samples, dtype=np.float64)
    return {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(a.mean())}


def machine_info() -> dict[str, Any]:
    """CPU model, cores and library versions of this machine."""
    import onnxruntime as ort

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"cpu": cpu, "cores": os.cpu_count(), "load_avg_1m": load, "python": platform.python_version(),
            "platform": platform.platform(), "numpy": np.__version__, "onnxruntime": ort.__version__,
            "opencv": cv2.__version__}


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bf16 arithmetic (avx512_bf16 or amx_bf16 flags in /proc/cpuinfo)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " avx512_bf16" in text or " amx_bf16" in text


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MB (ru_maxrss: KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1e6 if sys.platform == "darwin" else rss * 1024 / 1e6


def parse_sweep(text: str) -> tuple[str, list[Any]]:
    """`iterations=1,3,5,8` -> ("iterations", [1, 3, 5, 8]); `size=320x96,640x192` -> ("size", [(96, 320), ...])."""
    if "=" not in text:
        raise DimdeError(f"bad sweep {text!r}: expected iterations=1,3,5 or size=320x96,640x192")
    key, vals = text.split("=", 1)
    key = key.strip()
    if key not in SWEEP_PARAMS:
        raise DimdeError(f"bad sweep parameter {key!r}: expected one of {', '.join(SWEEP_PARAMS)}")
    items = [v.strip() for v in vals.split(",") if v.strip()]
    if not items:
        raise DimdeError(f"bad sweep {text!r}: no values")
    if key == "iterations":
        try:
            return key, [int(v) for v in items]
        except ValueError:
            raise DimdeError(f"bad sweep {text!r}: iterations must be integers") from None
    return key, [parse_size(v) for v in items]


def _engine(bundle: Bundle, cfg: BenchConfig, size: tuple[int, int]) -> DepthEngine:
    """An engine for the bundle at net size (H, W); a size other than the bundle's needs a dynamic-size bundle."""
    m = bundle.manifest
    own = (m.input_size.height, m.input_size.width)
    if size != own and not m.dynamic_size:
        raise DimdeError(f"size {size[1]}x{size[0]} needs a bundle exported with --dynamic-size "
                         f"(this one is fixed at {own[1]}x{own[0]})")
    if size[0] % 32 or size[1] % 32:
        raise DimdeError(f"size {size[1]}x{size[0]}: width and height must be multiples of 32")
    return DepthEngine(bundle, replace(cfg.engine, net_size=None if size == own else size))


def _generator_video(folder: Path, size: tuple[int, int], frames: int, scenario: str, seed: int) -> Path:
    """Write a generator sequence of `frames` frames at (H, W) into folder; return its video path."""
    from dimde_synth import SynthConfig, write_sequence

    write_sequence(SynthConfig(height=size[0], width=size[1], frames=frames, seed=seed, scenario=scenario), folder)
    video = folder / "video.mp4"
    if not video.is_file():
        raise DimdeError(f"generator wrote no video at {video}")
    return video


def _frame_stream(video: Path) -> Iterator[np.ndarray]:
    """Frames of a video as BGR uint8 [H, W, 3], looping from the start when it ends."""
    while True:
        got = False
        for frame in open_source(video):
            got = True
            yield frame.image
        if not got:
            raise DimdeError(f"{video}: no frames")


def time_frames(engine: DepthEngine, video: Path, frames: int, warmup: int, out_dir: Path,
                progress: bool = False) -> tuple[dict[str, list[float]], list[float], np.ndarray | None]:
    """Run decode -> engine -> write serially: (per-stage ms samples, end-to-end ms per frame, a source frame)."""
    engine.warmup()
    stages: dict[str, list[float]] = {}
    e2e: list[float] = []
    stream = _frame_stream(video)
    sample = None
    bar = _progress(frames + warmup, "bench", progress)
    for i in range(warmup + frames):
        t0 = time.perf_counter()
        image = next(stream)
        t1 = time.perf_counter()
        res = engine.run(image)
        t2 = time.perf_counter()
        write_depth_png(out_dir / f"{i:06d}.png", res.depth)
        t3 = time.perf_counter()
        bar.update(1)
        if i < warmup:
            continue
        sample = image if sample is None else sample
        per = {"decode": 1e3 * (t1 - t0), **{k: v for k, v in res.timings_ms.items() if k != "total"},
               "write": 1e3 * (t3 - t2)}
        for k, v in per.items():
            stages.setdefault(k, []).append(float(v))
        e2e.append(1e3 * (t3 - t0))
    bar.close()
    return stages, e2e, sample


def time_pipeline(engine: DepthEngine, video: Path, frames: int, out_dir: Path,
                  save: tuple[str, ...] = ()) -> dict[str, Any]:
    """Throughput of the threaded dimde-infer pipeline (decode -> prepare -> nets -> 16-bit PNG and the
    `save` outputs) on the first `frames` frames of video: {frames, wall_s, fps, save, write_ms, note};
    write_ms: the writer's per-frame percentiles (ms)."""
    from dimde_infer.pipeline import InferOptions, run_video
    from dimde_infer.sources import SourceOptions

    source = open_source(video, SourceOptions(max_frames=frames))
    summary = run_video(source, out_dir, engine, InferOptions(overwrite=True, save=save))
    if summary["status"] != "complete":
        raise DimdeError(f"pipeline run on {video} ended {summary['status']}: {summary['error']}")
    write = (summary.get("latency_ms") or {}).get("write") or {}
    return {"frames": summary["frames"]["written"], "wall_s": summary["wall_s"], "fps": summary["fps"],
            "save": list(save), "write_ms": {k: write[k] for k in ("p50", "p90", "p99") if k in write},
            "note": "dimde-infer's threaded pipeline (decode, prepare, nets, finish, writer) after one warm-up "
                    "pass; fps = frames written / wall time"}


def _saved(pipeline: dict[str, Any]) -> str:
    """', and --save a,b' for a pipeline run that wrote extra outputs, else ''."""
    save = pipeline.get("save") or []
    return f", and --save {','.join(save)}" if save else ""


def _progress(total: int, desc: str, enabled: bool) -> Any:
    """A tqdm bar on stderr (a no-op object when disabled)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, leave=False, file=sys.stderr)


def stage_table(samples: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """stages.<name> = percentiles + runs, in pipeline order."""
    names = [s for s in STAGE_ORDER if s in samples] + sorted(s for s in samples if s not in STAGE_ORDER)
    return {n: {**percentiles(samples[n]), "runs": len(samples[n])} for n in names}


def graph_costs(bundle: Bundle, size: tuple[int, int]) -> dict[str, GraphCost] | None:
    """FLOPs / bytes / params of the three graphs at net size (H, W); None when onnx is not installed."""
    if not onnx_available():
        return None
    ieb = bundle.manifest.iebins
    shapes = bundle_input_shapes(size[0], size[1], ieb.stride, ieb.n_bins, ieb.context_channels,
                                 ieb.hidden_channels)
    return {n: count_graph(bundle.graph_path(n), shapes[n], n) for n in shapes}


def per_frame_cost(costs: dict[str, GraphCost], iterations: int) -> dict[str, float]:
    """GFLOPs of one frame (static + dynamic + T x iebins_step, dynamic counted on every frame) and params (M)."""
    flops = costs["static_net"].flops + costs["dynamic_net"].flops + iterations * costs["iebins_step"].flops
    params = sum(c.params for c in costs.values())
    return {"gflops": flops / 1e9, "params_m": params / 1e6}


def cpu_stage_means(samples: dict[str, list[float]], n_frames: int) -> dict[str, float]:
    """Mean ms per frame (0 on frames where it did not run) of every non-net stage, for projections."""
    return {k: float(sum(v)) / n_frames for k, v in samples.items()
            if k not in NET_STAGES and not k.startswith("iebins_")}


def measured_graph_ms(samples: dict[str, list[float]]) -> dict[str, float]:
    """Median measured ms per graph call: static, dynamic, and the median over all iebins_<t> steps."""
    out = {}
    if "static" in samples:
        out["static_net"] = float(np.median(samples["static"]))
    if "dynamic" in samples:
        out["dynamic_net"] = float(np.median(samples["dynamic"]))
    steps = [v for k, vs in samples.items() if k.startswith("iebins_") for v in vs]
    if steps:
        out["iebins_step"] = float(np.median(steps))
    return out


def graph_feeds(engine: DepthEngine, frame_bgr: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Realistic inputs of each graph from one frame: image, a box mask + zero flow, static features, bins."""
    g = engine.geometry
    small = cv2.resize(frame_bgr, (g.width, g.height), interpolation=cv2.INTER_AREA)
    x = engine.preprocess(small)
    _disp, _depth, depth_lr, context, hidden = engine.sessions["static_net"].run(None, {"image": x})
    mask = np.zeros((1, 1, g.height, g.width), np.float32)
    mask[..., g.height // 3:2 * g.height // 3, g.width // 3:g.width // 2] = 1.0
    motion = np.concatenate([np.zeros((1, 2, g.height, g.width), np.float32), mask], axis=1)
    centres, _ = initial_bins(depth_lr, engine.ieb_cfg)
    return {"static_net": {"image": x},
            "dynamic_net": {"image": np.ascontiguousarray(x * mask), "motion": motion},
            "iebins_step": {"context": context, "hidden": hidden, "centres": centres}}


def time_call(fn: Callable[[], Any], repeats: int, warmup: int = 2) -> float:
    """Median ms of fn() over `repeats` calls after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


def compare_pytorch(engine: DepthEngine, frame_bgr: np.ndarray, runner: TorchRunner, repeats: int = 5) -> dict:
    """PyTorch fp32 eager (and bf16 autocast if the CPU has bf16) vs ORT on the same inputs: ms and ratios."""
    feeds = graph_feeds(engine, frame_bgr)
    ort_ms = {n: time_call(lambda n=n: engine.sessions[n].run(None, f), repeats) for n, f in feeds.items()}
    precisions = ["fp32"] + (["bf16"] if cpu_supports_bf16() else [])
    ms: dict[str, dict[str, float]] = {}
    ratio: dict[str, dict[str, float]] = {}
    for p in precisions:
        for n, f in feeds.items():
            fn = runner(n, f, p)
            if fn is None:
                continue
            ms.setdefault(p, {})[n] = time_call(fn, repeats)
            ratio.setdefault(p, {})[n] = ms[p][n] / ort_ms[n]
    note = "same inputs, batch 1, median of %d calls; ratio = PyTorch ms / ORT ms" % repeats
    if getattr(runner, "note", ""):
        note += "; " + runner.note  # type: ignore[attr-defined]
    if "bf16" not in precisions:
        note += "; bf16 skipped: this CPU has no avx512_bf16 / amx_bf16"
    return {"ms": ms, "ratio": ratio, "ort_ms": ort_ms, "note": note}


def _one_run(bundle: Bundle, cfg: BenchConfig, size: tuple[int, int], video: Path,
             work: Path) -> tuple[DepthEngine, dict[str, list[float]], list[float], np.ndarray | None]:
    """Build an engine and time it on the video: (engine, stage samples, end-to-end samples, a frame)."""
    engine = _engine(bundle, cfg, size)
    out = work / f"depth_{size[1]}x{size[0]}_T{engine.iterations}"
    out.mkdir(parents=True, exist_ok=True)
    stages, e2e, frame = time_frames(engine, video, cfg.frames, cfg.warmup, out, cfg.progress)
    return engine, stages, e2e, frame


def _end_to_end(e2e: list[float]) -> dict[str, float]:
    """end_to_end percentiles and fps (frames / total time)."""
    return {**percentiles(e2e), "fps": 1e3 * len(e2e) / float(sum(e2e))}


def run_bench(bundle_path: str | os.PathLike | None, cfg: BenchConfig, sweep: tuple[str, list[Any]] | None = None,
              torch_runner: TorchRunner | None = None, pytorch_skip: str | None = None) -> dict[str, Any]:
    """Benchmark a bundle; returns the JSON-ready dict of the module docstring's schema."""
    if cfg.frames < 1 or cfg.warmup < 0:
        raise DimdeError(f"frames must be >= 1 and warmup >= 0 (got {cfg.frames}, {cfg.warmup})")
    for t in cfg.targets:
        if t not in TARGETS:
            raise DimdeError(f"unknown target {t!r}: expected one of {', '.join(TARGETS)} or all")
    machine = machine_info()  # before any work of ours, so the load average is other work
    bundle = load_bundle(bundle_path)
    m = bundle.manifest
    size = cfg.size or (m.input_size.height, m.input_size.width)
    with tempfile.TemporaryDirectory(prefix="dimde-bench-") as tmp:
        work = Path(tmp)
        if cfg.input_video:
            video = Path(cfg.input_video)
            open_source(video)  # InputError now, before any timing, if it cannot be read
            src_name = str(video)
        else:
            video = _generator_video(work / "gen", size, min(cfg.frames + cfg.warmup, 60), cfg.scenario, cfg.seed)
            src_name = f"generator:{cfg.scenario}:{cfg.seed}"
        engine, samples, e2e, frame = _one_run(bundle, cfg, size, video, work)
        engine.reset()
        pipeline = time_pipeline(engine, video, cfg.frames + cfg.warmup, work / "pipeline", cfg.save)
        costs = graph_costs(bundle, size)
        result: dict[str, Any] = {
            "format": FORMAT,
            "bundle": {"name": bundle.name, "path": str(bundle.path), "manifest_sha256": bundle.manifest_sha256,
                       "dynamic_size": m.dynamic_size,
                       "input_size": {"height": m.input_size.height, "width": m.input_size.width}},
            "machine": machine,
            "provider": cfg.engine.provider,
            "providers": dict(engine.providers),
            "size": {"height": size[0], "width": size[1]},
            "source_size": list(frame.shape[:2]) if frame is not None else None,
            "iterations": engine.iterations, "frames": cfg.frames, "warmup": cfg.warmup, "input": src_name,
            "stages": stage_table(samples),
            "end_to_end": _end_to_end(e2e),
            "pipeline": pipeline,
            "peak_rss_mb": peak_rss_mb(),
            "paper": PAPER,
        }
        if costs is None:
            result["graphs"] = {"note": ONNX_MISSING}
            result["per_frame"] = {"note": ONNX_MISSING}
            result["calibration"] = {"note": ONNX_MISSING}
            result["projections"] = {"note": ONNX_MISSING}
        else:
            result["graphs"] = {n: c.to_json() for n, c in costs.items()}
            result["per_frame"] = per_frame_cost(costs, engine.iterations)
            result["calibration"] = (calibrate_cpu(costs, measured_graph_ms(samples), measure_cpu_peak(),
                                                   measure_bandwidth()) if cfg.calibrate else {"note": "skipped"})
            result["projections"] = project_all(costs, engine.iterations, cpu_stage_means(samples, cfg.frames),
                                                list(cfg.targets), cfg.efficiency,
                                                engine.cfg.motion_depth or engine.cfg.motion.ground_bound.enabled)
        if torch_runner is not None and frame is not None:
            result["pytorch"] = compare_pytorch(engine, frame, torch_runner)
        else:
            result["pytorch"] = {"skipped": pytorch_skip or "no --checkpoint given: PyTorch comparison needs "
                                                            "the checkpoint the bundle was exported from"}
        result["sweep"] = _sweep(bundle, cfg, sweep, size, video, work) if sweep else None
    return result


def _sweep(bundle: Bundle, cfg: BenchConfig, sweep: tuple[str, list[Any]], size: tuple[int, int],
           video: Path, work: Path) -> dict[str, Any]:
    """Re-run the timing per sweep value (no re-export): iterations on the same bundle, sizes on a dynamic one."""
    key, values = sweep
    runs = []
    for v in values:
        run_cfg = replace(cfg, engine=replace(cfg.engine, iterations=v)) if key == "iterations" else cfg
        run_size = v if key == "size" else size
        if key == "size" and v != size and not cfg.input_video:
            vid = _generator_video(work / f"gen_{v[1]}x{v[0]}", v, min(cfg.frames + cfg.warmup, 60),
                                   cfg.scenario, cfg.seed)
        else:
            vid = video
        engine, samples, e2e, _ = _one_run(bundle, run_cfg, run_size, vid, work)
        costs = graph_costs(bundle, run_size)
        runs.append({"value": f"{v[1]}x{v[0]}" if key == "size" else v,
                     "size": {"height": run_size[0], "width": run_size[1]}, "iterations": engine.iterations,
                     "stages": stage_table(samples), "end_to_end": _end_to_end(e2e),
                     "per_frame": per_frame_cost(costs, engine.iterations) if costs else {"note": ONNX_MISSING}})
    return {"param": key, "runs": runs}


def write_json(result: dict[str, Any], path: str | os.PathLike) -> None:
    """Write the result as indented JSON, whole or not at all."""
    atomic_write_text(path, json.dumps(json_safe(result), indent=2, allow_nan=False) + "\n")


def _f(v: Any, nd: int = 2) -> str:
    """Number cell for a table ('-' for None)."""
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(result: dict[str, Any]) -> str:
    """README-ready markdown: machine line, stage table, graph table, projection table, PyTorch, sweep."""
    mach = result["machine"]
    size = result["size"]
    load = "" if mach.get("load_avg_1m") is None else f", 1-min load average {mach['load_avg_1m']:.1f} at start"
    lines = [f"Measured on {mach['cpu']} ({mach['cores']} cores{load}), onnxruntime {mach['onnxruntime']}, "
             f"provider {', '.join(sorted(set(result['providers'].values())))}; net {size['width']}x{size['height']}, "
             f"T = {result['iterations']}, {result['frames']} frames after {result['warmup']} warm-up, "
             f"input {result['input']}; peak RSS {result['peak_rss_mb']:.0f} MB.", "",
             "| stage | p50 ms | p90 ms | p99 ms | runs |", "|---|---:|---:|---:|---:|"]
    for name, s in result["stages"].items():
        lines.append(f"| {name} | {_f(s['p50_ms'])} | {_f(s['p90_ms'])} | {_f(s['p99_ms'])} | {s['runs']} |")
    e = result["end_to_end"]
    lines.append(f"| **end to end** | **{_f(e['p50_ms'])}** | **{_f(e['p90_ms'])}** | **{_f(e['p99_ms'])}** | "
                 f"{_f(e['fps'], 1)} fps |")
    pl = result.get("pipeline")
    if pl:
        lines += ["", f"Threaded pipeline (dimde-infer: decode, prepare, nets, finish, writer threads; decode to written "
                      f"16-bit PNG{_saved(pl)}): **{_f(pl['fps'], 1)} frames/s** ({pl['frames']} frames in "
                      f"{_f(pl['wall_s'])} s)."]
    graphs = result["graphs"]
    lines += [""]
    if "note" in graphs:
        lines.append(f"Graph costs: {graphs['note']}.")
    else:
        lines += ["| graph | GFLOPs | MB moved | params (M) |", "|---|---:|---:|---:|"]
        for n, g in graphs.items():
            lines.append(f"| {n} | {_f(g['gflops'], 3)} | {_f(g['mbytes'], 1)} | {_f(g['params_m'], 3)} |")
        pf = result["per_frame"]
        lines.append(f"| per frame (static + dynamic + {result['iterations']} x iebins_step) | "
                     f"{_f(pf['gflops'], 3)} | | {_f(pf['params_m'], 3)} |")
        lines += ["", f"PROJECTIONS (roofline, not measurements): max(FLOPs / (peak x efficiency), bytes / "
                      f"bandwidth) per graph + this machine's non-net stages x the target's assumed CPU slowdown.",
                  "", "| target | precision | nets ms | CPU stages ms | projected latency ms/frame | "
                      "projected pipelined ms/frame (slowest thread) | paper ms | "
                      "paper model (124.7 GFLOPs) at this efficiency, compute only, ms |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]
        for t, per in result["projections"].items():
            for p, pr in per.items():
                pl = pr.get("pipelined") or {}
                slow = max(pl["threads_ms"], key=pl["threads_ms"].get) if pl.get("threads_ms") else None
                lines.append(f"| {t} | {p} | {_f(pr['net_ms'])} | {_f(pr['cpu_stages'].get('ms'))} | "
                             f"{_f(pr['ms'])} | {_f(pl.get('ms'))}{f' ({slow})' if slow else ''} | "
                             f"{pr['paper']['ms']} | "
                             f"{_f(pr['paper']['paper_model_ms_at_this_efficiency'], 1)} |")
        lines += ["", "Latency = nets + every CPU stage in sequence; pipelined = the frame interval of "
                      "dimde-infer's five threads (decode; prepare = preprocess + flow; nets + IEBins + DSA (+ mask "
                      "where it needs the static depth); finish = upsample; write), i.e. the slowest thread, on a "
                      "target with >= 5 CPU cores."]
        first = next(iter(next(iter(result["projections"].values())).values()))
        lines += ["", f"Efficiency {first['inputs']['efficiency']:.2f}: {first['inputs']['efficiency_source']}."]
        for t in result["projections"]:
            lines.append(f"- {t}: {TARGETS[t].cpu_note}.")
        cal = result["calibration"]
        if "graphs" in cal:
            effs = ", ".join(f"{n} {100 * g['efficiency']:.1f}%" for n, g in cal["graphs"].items())
            lines.append(f"- cross-check on this CPU (peak {cal['cpu_peak_gflops']:.0f} GFLOP/s by NumPy matmul): "
                         f"onnxruntime reaches {effs} of it (FLOPs / (peak x measured ms)).")
    pt = result["pytorch"]
    lines += [""]
    if "skipped" in pt:
        lines.append(f"PyTorch comparison skipped: {pt['skipped']}.")
    else:
        lines += ["| graph | ORT ms | " + " | ".join(f"PyTorch {p} ms (x ORT)" for p in pt["ms"]) + " |",
                  "|---|---:|" + "---:|" * len(pt["ms"])]
        for n, o in pt["ort_ms"].items():
            cells = [f"{_f(pt['ms'][p].get(n))} ({_f(pt['ratio'][p].get(n))}x)" for p in pt["ms"]]
            lines.append(f"| {n} | {_f(o)} | " + " | ".join(cells) + " |")
        lines.append(f"({pt['note']})")
    if result.get("sweep"):
        sw = result["sweep"]
        lines += ["", f"| {sw['param']} | end-to-end p50 ms | p90 ms | fps | GFLOPs/frame |", "|---|---:|---:|---:|---:|"]
        for r in sw["runs"]:
            e = r["end_to_end"]
            lines.append(f"| {r['value']} | {_f(e['p50_ms'])} | {_f(e['p90_ms'])} | {_f(e['fps'], 1)} | "
                         f"{_f(r['per_frame'].get('gflops'), 3)} |")
    return "\n".join(lines) + "\n"


def text_summary(result: dict[str, Any]) -> str:
    """Short plain-text summary for the terminal (the markdown tables are the long form)."""
    e = result["end_to_end"]
    out = [f"{result['bundle']['name']}: {result['size']['width']}x{result['size']['height']}, "
           f"T={result['iterations']}, {result['frames']} frames on {result['machine']['cpu']}",
           f"end to end: p50 {e['p50_ms']:.2f} ms, p90 {e['p90_ms']:.2f} ms, p99 {e['p99_ms']:.2f} ms, "
           f"{e['fps']:.1f} fps serial; peak RSS {result['peak_rss_mb']:.0f} MB"]
    pl = result.get("pipeline")
    if pl:
        out.append(f"threaded pipeline (decode to written PNG{_saved(pl)}): {pl['fps']:.1f} frames/s "
                   f"({pl['frames']} frames in {pl['wall_s']:.2f} s; writer p50 "
                   f"{(pl.get('write_ms') or {}).get('p50', float('nan')):.1f} ms)")
    out += [f"  {n:<10} p50 {s['p50_ms']:8.2f} ms  p90 {s['p90_ms']:8.2f} ms  ({s['runs']} runs)"
            for n, s in result["stages"].items()]
    if "note" not in result["per_frame"]:
        out.append(f"per frame: {result['per_frame']['gflops']:.3f} GFLOPs, {result['per_frame']['params_m']:.3f} M params")
        for t, per in result["projections"].items():
            out.append("PROJECTED " + t + ": " + ", ".join(
                f"{p} {_f(pr['ms'])} ms latency / {_f((pr.get('pipelined') or {}).get('ms'))} ms pipelined"
                for p, pr in per.items())
                       + f" (paper {TARGETS[t].paper_ms} ms)")
    else:
        out.append(result["per_frame"]["note"])
    return "\n".join(out) + "\n"
