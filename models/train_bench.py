"""Training throughput (`dimde-bench --train`): a few real optimiser steps of a recipe phase, timed per part.

Data: generator sequences rendered into a temporary folder at twice the training size (as the default
recipe renders them), with randomised cameras. Reported: samples per second over the timed steps (data
included), milliseconds per part (data, static, dynamic, IEBins, pose, losses, backward, optimiser), the
training FLOPs of one step (torch's FlopCounterMode, forward + backward, with a convolution's backward
counted as its two forward-sized convolutions: `flop_counter`) and their rate as a share of
this CPU's fp32 matrix-multiply peak, measured in the same run with the same thread count. With `nproc` > 1
the steps run data-parallel as `dimde-train --nproc` runs them (each rank a share of every batch, gradients
averaged by all-reduce, gloo): samples/s counts the global batch, the FLOPs and the matmul peak are summed
over the ranks (each rank measures its own peak at the same time), the per-part times are rank 0's.
"""
from __future__ import annotations

import contextlib
import json
import os
import platform
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import torch
from torch.utils.data import DataLoader
from torch.utils.flop_counter import FlopCounterMode, conv_flop_count

from dimde_infer.errors import DimdeError
from dimde_synth import SynthConfig, random_camera, write_sequence

from . import build_models
from .config import ModelConfig
from .distributed import DistInfo, ShardedPlan, average_gradients, from_env, spawn
from .stream import check_run
from .plan import BatchPlan
from .trainer import TrainConfig, build_dataset, forward_losses, make_optimizer, seed_everything, to_layout

PHASES = ("prior", "mixed", "self")
PARTS = ("data", "static", "dynamic", "iebins", "pose", "losses", "backward", "optimiser")


@dataclass(frozen=True)
class TrainBenchConfig:
    """What to time: a recipe phase ("prior": supervised only; "mixed": self-supervised + supervised;
    "self": self-supervised only) of `train` (size, batch, threads, IEBins T) for `steps` after `warmup`."""

    train: TrainConfig = field(default_factory=lambda: TrainConfig(batch_size=8, iebins_steps=5,
                                                                   iebins_photo_stages=1))
    model: ModelConfig = field(default_factory=ModelConfig)
    phase: str = "prior"
    steps: int = 8
    warmup: int = 2
    sequences: int = 3
    seed: int = 30_000
    nproc: int = 1              # data-parallel processes (as dimde-train --nproc)

    def __post_init__(self) -> None:
        """One-line errors for values that cannot run."""
        if self.phase not in PHASES:
            raise DimdeError(f"unknown phase {self.phase!r} (choose from {', '.join(PHASES)})")
        if self.steps < 1:
            raise DimdeError(f"--steps must be >= 1, got {self.steps}")
        if self.warmup < 0 or self.sequences < 1:
            raise DimdeError(f"--warmup must be >= 0 (got {self.warmup}) and sequences >= 1 (got {self.sequences})")
        if not 1 <= self.nproc <= 64 or self.train.batch_size % self.nproc:
            raise DimdeError(f"--nproc must be in 1..64 and divide the batch size ({self.train.batch_size}), "
                             f"got {self.nproc}")


class PartTimer:
    """Wall-clock milliseconds per named part, summed over the steps it is active in."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {p: 0.0 for p in PARTS}
        self.active = True

    @contextlib.contextmanager
    def __call__(self, part: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.active:
                self.ms[part] = self.ms.get(part, 0.0) + 1e3 * (time.perf_counter() - t0)


def matmul_peak_flops(threads: int, size: int = 1024, seconds: float = 1.0) -> float:
    """fp32 FLOP/s of a square matrix multiply (size x size) on this CPU with torch at `threads` threads."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(3):
        a @ b
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        n += 1
    return 2.0 * size ** 3 * n / (time.perf_counter() - t0)


def _render(folder: Path, cfg: TrainBenchConfig) -> list[Path]:
    """Generator sequences (12 frames, 2x the training size, random cameras) for the benchmark's data."""
    out = []
    for i in range(cfg.sequences):
        seed = cfg.seed + i
        sc = SynthConfig(height=2 * cfg.train.height, width=2 * cfg.train.width, frames=12, seed=seed,
                         scenario=("mixed", "vehicle", "targets5")[i % 3], **random_camera(seed))
        path = folder / f"seq{i}"
        write_sequence(sc, path)
        out.append(path)
    return out


def run_train_bench(cfg: TrainBenchConfig) -> dict[str, Any]:
    """Time cfg.steps optimiser steps (after cfg.warmup) and return the `train` section of the bench JSON."""
    tc = cfg.train
    check_run(tc.stream, tc.batch_size, cfg.warmup + cfg.steps)
    threads = tc.num_threads or (torch.get_num_threads() if cfg.nproc == 1
                                 else max(1, (os.cpu_count() or 1) // cfg.nproc))
    with tempfile.TemporaryDirectory(prefix="dimde_train_bench_") as tmp:
        paths = _render(Path(tmp), cfg)
        if cfg.nproc == 1:
            return _with_threads(threads, lambda: _run(cfg, paths, threads))
        result = Path(tmp) / "result.json"
        spawn(_rank, cfg.nproc, cfg, paths, threads, str(result))
        return json.loads(result.read_text())


def _with_threads(threads: int, fn: Any) -> dict[str, Any]:
    """fn() with torch at `threads` intra-op threads (restored after)."""
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return fn()
    finally:
        torch.set_num_threads(old)


def _rank(cfg: TrainBenchConfig, paths: list[Path], threads: int, result: str) -> None:
    """One data-parallel rank of the benchmark (spawned); rank 0 writes the result JSON to `result`."""
    info = from_env("cpu")
    res = _with_threads(threads, lambda: _run(cfg, paths, threads, info))
    if info.main:
        Path(result).write_text(json.dumps(res))


def _run(cfg: TrainBenchConfig, paths: list[Path], threads: int, info: DistInfo = DistInfo()) -> dict[str, Any]:
    """The timed loop of `run_train_bench` over generator sequences at paths (this rank's share of it)."""
    tc = cfg.train
    seed_everything(tc.seed)
    model_cfg = cfg.model.replace(height=tc.height, width=tc.width)
    dataset = build_dataset(paths, tc, model_cfg.flow_scale)
    nets = build_models(model_cfg)
    to_layout(nets, tc)
    optimizer = make_optimizer(nets, tc)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    prior = cfg.phase == "prior"
    run_cfg = tc.replace(supervised_weight=0.0 if cfg.phase == "self" else max(tc.supervised_weight, 0.5))
    total = cfg.warmup + cfg.steps
    plan = BatchPlan(len(dataset), tc.batch_size, tc.seed, 0, total, dataset.gt_items,
                     total if prior else 0, 0.0, len(dataset.items))
    loader = DataLoader(dataset, batch_sampler=plan if info.world == 1 else ShardedPlan(plan, info),
                        num_workers=tc.num_workers,
                        generator=torch.Generator().manual_seed(tc.seed))
    timer = PartTimer()
    flops = 0.0
    t_start = 0.0
    for net in nets.values():
        net.train()
    it = iter(loader)
    for step in range(total):
        timer.active = step >= cfg.warmup
        if step == cfg.warmup:
            t_start = time.perf_counter()
        with timer("data"):
            batch = next(it)
        counter = flop_counter() if step == 0 else contextlib.nullcontext()
        with counter:
            terms = forward_losses(nets, batch, model_cfg, run_cfg, prior, timer)
            with timer("backward"):
                optimizer.zero_grad(set_to_none=True)
                terms["total"].backward()
                average_gradients(params, info)
        with timer("optimiser"):
            optimizer.step()
        if step == 0:
            flops = float(counter.get_total_flops())  # type: ignore[union-attr]
    elapsed = time.perf_counter() - t_start
    samples = cfg.steps * tc.batch_size
    peak = matmul_peak_flops(threads)
    if info.world > 1:                 # every rank's share of the work and of the machine
        both = torch.tensor([flops, peak], dtype=torch.float64)
        torch.distributed.all_reduce(both)
        flops, peak = float(both[0]), float(both[1])
    achieved = flops * cfg.steps / elapsed
    return {"phase": cfg.phase, "height": tc.height, "width": tc.width, "batch": tc.batch_size,
            "steps": cfg.steps, "warmup": cfg.warmup, "threads": threads, "nproc": info.world,
            "num_workers": tc.num_workers,
            "iebins_steps": tc.iebins_steps, "encoder": model_cfg.encoder, "stream_slots": tc.stream.slots,
            "streamed_share": _streamed_share(plan, len(dataset.items)),
            "samples_per_s": samples / elapsed, "step_ms": 1e3 * elapsed / cfg.steps,
            "ms_per_step": {p: timer.ms.get(p, 0.0) / cfg.steps for p in PARTS},
            "flops_per_step": flops, "achieved_flops_per_s": achieved, "matmul_peak_flops_per_s": peak,
            "peak_share": achieved / peak,
            "machine": {"processor": platform.processor() or platform.machine(), "torch": torch.__version__},
            "note": ("peak_share = training FLOPs per step (forward + backward, torch FlopCounterMode on step 0, a "
                     "convolution's backward counted as two forward-sized convolutions) "
                     "x steps / time, over a 1024^2 fp32 matmul's FLOP/s on the same threads")}


def conv_backward_flops(grad_out_shape: Any, x_shape: Any, w_shape: Any, _bias: Any, _stride: Any, _padding: Any,
                        _dilation: Any, transposed: bool, _output_padding: Any, _groups: Any, output_mask: Any,
                        out_shape: Any = None, **_kwargs: Any) -> int:
    """FLOPs of a convolution's backward from its shapes: the input gradient and the weight gradient each
    cost what the forward convolution does. torch's own formula counts a grouped convolution's weight
    gradient as if it were dense (a depthwise 3x3 over 64 channels: 64x its FLOPs), which made the
    MobileNet encoders' and the SSIM box filter's backward 9x the forward and the step look compute-bound."""
    forward = conv_flop_count(list(x_shape), list(w_shape), list(grad_out_shape), transposed)
    return forward * (int(bool(output_mask[0])) + int(bool(output_mask[1])))


def flop_counter() -> FlopCounterMode:
    """torch's FLOP counter (matmuls and convolutions, forward and backward) with `conv_backward_flops`."""
    return FlopCounterMode(display=False, custom_mapping={torch.ops.aten.convolution_backward: conv_backward_flops})


def _streamed_share(plan: BatchPlan, first_stream: int) -> float:
    """Share of the items the plan's batches draw that are streamed (index >= first_stream)."""
    keys = [k for batch in plan for k in batch]
    return sum(k[0] >= first_stream for k in keys) / max(1, len(keys))


def text_summary(res: dict[str, Any]) -> str:
    """Human-readable lines for the terminal."""
    parts = ", ".join(f"{p} {v:.0f}" for p, v in res["ms_per_step"].items() if v > 0)
    stream = f", {100 * res['streamed_share']:.0f}% streamed" if res.get("stream_slots") else ""
    return (f"train ({res['phase']}, {res['width']}x{res['height']}, batch {res['batch']}, T {res['iebins_steps']}, "
            f"{res.get('nproc', 1)} x {res['threads']} threads, {res['num_workers']} workers{stream}): {res['samples_per_s']:.2f} samples/s, {res['step_ms']:.0f} ms/step\n"
            f"  ms per step: {parts}\n"
            f"  {res['flops_per_step'] / 1e9:.1f} GFLOP/step, {res['achieved_flops_per_s'] / 1e9:.1f} GFLOP/s = "
            f"{100 * res['peak_share']:.1f}% of the fp32 matmul peak ({res['matmul_peak_flops_per_s'] / 1e9:.0f} GFLOP/s)\n")
