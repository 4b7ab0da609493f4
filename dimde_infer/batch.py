"""Many videos: one dimde-infer run per input, spread over worker processes or a Ray cluster.

Each input (a video, a frame folder, or a folder of videos, expanded) gets `OUT/<name>/` with exactly the
dimde-infer layout, written by the worker with the same atomic writes. The engine is stateful (a video's
frames run in order), so one worker takes a whole video at a time: a Ray actor (or a pool process) builds
its DepthEngine once and reuses it, reset between videos. A video that fails is reported and the others
go on; with `resume` each video resumes through dimde-infer's own checks (a video not started yet starts,
a complete one writes nothing and is reported "skipped (complete)"). Ray is imported only for the
Ray backends (`pip install '.[cluster]'`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from .errors import DimdeError, InputError
from .sources import IMAGE_EXTENSIONS, natural_key

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".gif")


@dataclass(frozen=True)
class BatchJob:
    """One input and the folder its run writes (`out_dir/name`)."""

    input: str
    name: str
    out_dir: str


def _is_frame_folder(path: Path) -> bool:
    """A folder that holds images (a frame sequence) rather than videos."""
    return any(p.suffix.lower() in IMAGE_EXTENSIONS for p in path.iterdir() if p.is_file())


def expand_inputs(paths: Iterable[str | Path]) -> list[Path]:
    """Videos and frame folders from the given paths (a folder of videos gives each video; InputError if none)."""
    out: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise InputError(f"{p}: no such file or folder")
        if p.is_file() or _is_frame_folder(p):
            out.append(p)
            continue
        videos = sorted((q for q in p.iterdir() if q.is_file() and q.suffix.lower() in VIDEO_EXTENSIONS),
                        key=lambda q: natural_key(q.name))
        if not videos:
            raise InputError(f"{p}: holds no images and no videos ({', '.join(VIDEO_EXTENSIONS)})")
        out.extend(videos)
    return out


def job_names(inputs: list[Path]) -> list[str]:
    """Output folder names: the input's stem, or stem-<8 hex of its resolved path> where stems collide
    (stable: the same input always gets the same name)."""
    stems = [p.stem if p.is_file() else p.name for p in inputs]
    counts: dict[str, int] = {}
    for s in stems:
        counts[s] = counts.get(s, 0) + 1
    return [s if counts[s] == 1 else f"{s}-{hashlib.sha256(str(p.resolve()).encode()).hexdigest()[:8]}"
            for s, p in zip(stems, inputs)]


def plan_jobs(paths: Iterable[str | Path], out_dir: str | Path) -> list[BatchJob]:
    """The batch's jobs: every expanded input with its unique folder under out_dir."""
    inputs = expand_inputs(paths)
    return [BatchJob(str(p), n, str(Path(out_dir) / n)) for p, n in zip(inputs, job_names(inputs))]


class VideoWorker:
    """Runs whole videos in order with one engine (built on first use, reset per video)."""

    def __init__(self, bundle: str | None, engine_cfg: Any, opts: Any) -> None:
        self.bundle, self.engine_cfg, self.opts = bundle, engine_cfg, opts
        self._engine: Any = None

    def run(self, job: BatchJob) -> dict[str, Any]:
        """One video into job.out_dir; a row for the summary table (failures reported, not raised)."""
        from .engine import DepthEngine
        from .pipeline import run_video
        from .sources import open_source

        row: dict[str, Any] = {"name": job.name, "input": job.input, "out": job.out_dir, "pid": os.getpid()}
        try:
            if self._engine is None:
                self._engine = DepthEngine(self.bundle, self.engine_cfg)
            source = open_source(job.input, self.opts.source)
            opts = self.opts
            if opts.resume and not (Path(job.out_dir) / "run.json").is_file():
                opts = dataclasses.replace(opts, resume=False)   # never started: a fresh run
            summary = run_video(source, job.out_dir, self._engine, opts)
            f = summary["frames"]
            status = summary["status"]
            if status == "complete" and opts.resume and f["written"] == 0:
                status = "skipped (complete)"      # every frame was there, made with these settings
            row.update(status=status, frames=f["written"], fps=summary["fps"])
        except (DimdeError, OSError) as exc:
            row.update(status="failed", frames=0, fps=None, error=" ".join(str(exc).split()))
        return row


class _TunedWorker(VideoWorker):
    """A VideoWorker in a process of its own (a Ray actor), tuned as dimde-infer's process."""

    def __init__(self, bundle: str | None, engine_cfg: Any, opts: Any) -> None:
        from .pipeline import tune_process_for_pipeline
        tune_process_for_pipeline()
        super().__init__(bundle, engine_cfg, opts)


def _run_in_process(bundle: str | None, engine_cfg: Any, opts: Any, job: BatchJob) -> dict[str, Any]:
    """Pool-process entry point: a worker (and its engine) for this one video, in a process that exists
    for it (so tuned as dimde-infer's)."""
    from .pipeline import tune_process_for_pipeline
    tune_process_for_pipeline()
    return VideoWorker(bundle, engine_cfg, opts).run(job)


def _run_pool(jobs: list[BatchJob], bundle: str | None, engine_cfg: Any, opts: Any, workers: int,
              on_done: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
    """--ray none: a local process pool, one video per process at a time."""
    import multiprocessing

    rows = []
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_run_in_process, bundle, engine_cfg, opts, j) for j in jobs]
        for fut in as_completed(futures):
            rows.append(fut.result())
            on_done(rows[-1])
    return rows


def _run_ray(jobs: list[BatchJob], bundle: str | None, engine_cfg: Any, opts: Any, workers: int, address: str,
             num_gpus: float, on_done: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
    """Ray: an ActorPool of `workers` VideoWorker actors (num_gpus each); one video per actor at a time."""
    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise DimdeError("--ray needs Ray: pip install '.[cluster]' (or use --ray none)") from None
    started = not ray.is_initialized()
    if started:
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
        if address == "local":
            kw["num_cpus"] = max(workers, 1)
        else:
            kw["address"] = None if address == "auto" and not os.environ.get("RAY_ADDRESS") else address
        ray.init(**kw)
    try:
        actor_cls = ray.remote(num_cpus=1, num_gpus=num_gpus)(_TunedWorker)
        pool = ActorPool([actor_cls.remote(bundle, engine_cfg, opts) for _ in range(workers)])
        rows = []
        for row in pool.map_unordered(lambda a, j: a.run.remote(j), jobs):
            rows.append(row)
            on_done(row)
        return rows
    finally:
        if started:
            ray.shutdown()


def run_batch(jobs: list[BatchJob], bundle: str | None, engine_cfg: Any, opts: Any, backend: str = "none",
              workers: int = 2, num_gpus: float = 0.0, on_done: Callable[[dict[str, Any]], None] | None = None
              ) -> list[dict[str, Any]]:
    """Run every job (with opts.resume, each resumes: complete ones write nothing); rows in job order. backend: "none" (process
    pool), "local" (a Ray cluster started here), "auto" (RAY_ADDRESS or a running cluster) or a Ray address."""
    if workers < 1:
        raise DimdeError(f"--workers must be >= 1, got {workers}")
    done = on_done or (lambda _row: None)
    # with opts.resume every folder goes through dimde-infer's own resume: it refuses a folder made with
    # other settings or from another input, redoes missing or damaged frames, and writes nothing when
    # every frame is there (the video is then reported "skipped (complete)")
    rows: list[dict[str, Any]] = []
    if jobs:
        if backend == "none":
            rows = _run_pool(jobs, bundle, engine_cfg, opts, min(workers, len(jobs)), done)
        else:
            rows = _run_ray(jobs, bundle, engine_cfg, opts, min(workers, len(jobs)), backend, num_gpus, done)
    order = {j.name: i for i, j in enumerate(jobs)}
    return sorted(rows, key=lambda r: order[r["name"]])


def summary_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table: one row per video (frames, frames/s, status, error)."""
    lines = ["| video | frames | frames/s | status |", "|---|---:|---:|---|"]
    for r in rows:
        fps = f"{r['fps']:.2f}" if r.get("fps") else "-"
        status = r["status"] + (f": {r['error']}" if r.get("error") else "")
        lines.append(f"| {r['name']} | {r.get('frames', '-')} | {fps} | {status} |")
    return "\n".join(lines) + "\n"
