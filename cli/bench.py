"""`dimde-bench`: latency per stage and end to end, graph FLOPs, projections to other devices.

Thin wrapper over `dimde_measure.bench`. The optional PyTorch comparison (`--checkpoint`) is the only
part that imports torch, and only when that flag is given and torch is installed.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Any, Callable

import click
import numpy as np

from dimde_cli.common import COMMAND_SETTINGS, check_output_file, debug_option, handle_errors
from dimde_cli.common import parse_save, parse_size
from dimde_measure.bench import BenchConfig, TorchRunner, markdown, parse_sweep, run_bench, text_summary, write_json
from dimde_infer.engine import EngineConfig
from dimde_infer.bundle import GRAPH_IO, load_bundle, sha256_file
from dimde_infer.errors import DimdeError
from dimde_infer.pipeline import SAVE_KINDS, tune_process_for_pipeline
from dimde_measure.projection import TARGETS, Efficiency


def _check_origin(checkpoint: Path, bundle: str | None, cfg: Any) -> None:
    """DimdeError unless the bundle was exported from this checkpoint (manifest sha256, else the net config)."""
    from dimde_models import ModelConfig

    training = load_bundle(bundle).manifest.training
    recorded = (training.get("checkpoint") or {}).get("sha256")
    if recorded:
        if sha256_file(checkpoint) != recorded:
            raise DimdeError(f"{checkpoint}: not the checkpoint this bundle was exported from (sha256 differs "
                             f"from the manifest's training.checkpoint)")
        return
    trained = training.get("config")
    if isinstance(trained, dict) and ModelConfig.from_dict(trained) != cfg:
        raise DimdeError(f"{checkpoint}: its net config differs from the bundle's training config")


def _torch_runner(checkpoint: Path, bundle: str | None, threads: int | None) -> TorchRunner:
    """Rebuild the nets of a checkpoint in PyTorch; runner(graph, feeds, precision) -> closure (fp32 / bf16 autocast)."""
    # onnxruntime runs without spin-waiting (dimde_infer.bundle); give OpenMP in torch the same policy, or a
    # busy machine makes its spinning threads, not its kernels, the measurement. Read when torch loads.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    from dimde_models import ExportAdapter, ModelConfig, build_models

    from dimde_models.trainer import load_checkpoint

    ckpt = load_checkpoint(checkpoint)
    cfg = ModelConfig.from_dict(ckpt["config"])
    _check_origin(checkpoint, bundle, cfg)
    nets = build_models(cfg)
    for name in ("static_net", "dynamic_net", "iebins_head"):
        nets[name].load_state_dict(ckpt[name])
        nets[name].eval()
    if threads:
        torch.set_num_threads(threads)
    mods = {"static_net": ExportAdapter(nets["static_net"]), "dynamic_net": ExportAdapter(nets["dynamic_net"]),
            "iebins_step": ExportAdapter(nets["iebins_head"])}

    def runner(name: str, feeds: dict[str, np.ndarray], precision: str) -> Callable[[], Any] | None:
        inputs = [torch.from_numpy(np.ascontiguousarray(feeds[k])) for k in GRAPH_IO[name][0]]
        mod = mods[name]

        def run() -> Any:
            with torch.inference_mode():
                if precision == "bf16":
                    with torch.autocast("cpu", dtype=torch.bfloat16):
                        return mod(*inputs)
                return mod(*inputs)
        return run if precision in ("fp32", "bf16") else None

    runner.note = (f"PyTorch {torch.__version__}, {torch.get_num_threads()} threads, "  # type: ignore[attr-defined]
                   f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    return runner

def _train_bench(preset: str, phase: str, size: str | None, batch: int, steps: int, warmup: int, workers: int,
                 threads: int | None, iterations: int | None, json_path: str | None, stream_slots: int,
                 nproc: int = 1) -> None:
    """dimde-bench --train: time the trainer (dimde_models.train_bench) and print / write the result."""
    if importlib.util.find_spec("torch") is None:
        raise DimdeError("--train needs torch: pip install '.[train]'")
    from dimde_models.config import ModelConfig
    from dimde_models.train_bench import TrainBenchConfig, run_train_bench, text_summary
    from dimde_models.trainer import TrainConfig

    changes: dict[str, Any] = {"batch_size": batch, "num_workers": workers, "num_threads": threads,
                               "iebins_steps": 5 if iterations is None else iterations, "iebins_photo_stages": 1}
    if size:
        changes["height"], changes["width"] = parse_size(size)
    base = TrainConfig.preset(preset)
    if preset == "cpu" and not size:
        changes["height"], changes["width"] = base.height, base.width
    cfg = TrainBenchConfig(train=base.replace(**changes).streaming(stream_slots), model=ModelConfig.preset(preset), phase=phase,
                           steps=steps, warmup=min(warmup, 2), nproc=nproc)
    res = run_train_bench(cfg)
    click.echo(text_summary(res), nl=False)
    if json_path:
        from dimde_infer.atomic import atomic_write_text
        import json
        atomic_write_text(json_path, json.dumps({"format": "dimde-bench-train/1", "train": res}, indent=2) + "\n")


@click.command("dimde-bench", **COMMAND_SETTINGS)
@click.option("--bundle", "bundle", default=None, help="Model bundle folder (default: the bundle shipped with the package).")
@click.option("--provider", type=click.Choice(["auto", "cpu", "cuda", "tensorrt"]), default="auto", show_default=True,
              help="onnxruntime execution provider (auto: TensorRT, then CUDA, then CPU, whichever is installed).")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="CPU threads per session (default: onnxruntime's).")
@click.option("--size", default=None, help="Net input size WxH (default: the bundle's; others need a --dynamic-size bundle).")
@click.option("--frames", type=int, default=30, show_default=True, help="Timed frames.")
@click.option("--warmup", type=int, default=5, show_default=True, help="Untimed warm-up frames.")
@click.option("--iterations", type=int, default=None, help="IEBins steps T (default: the bundle's).")
@click.option("--input", "input_video", default=None, help="Video to decode (default: a generator video in a temp folder).")
@click.option("--save", default=None,
              help=f"Extra outputs of the timed pipeline run, as dimde-infer --save ({','.join(SAVE_KINDS)}), "
                   f"written to a temp folder: e.g. --input clip.mp4 --save color,video times the whole pipeline.")
@click.option("--scenario", default="mixed", show_default=True, help="Generator scenario for the default video.")
@click.option("--seed", type=int, default=10_000, show_default=True, help="Generator seed for the default video.")
@click.option("--target", type=click.Choice(sorted(TARGETS) + ["all"]), default="all", show_default=True,
              help="Device to project latency to.")
@click.option("--efficiency", type=float, default=None,
              help="Fraction of the target's peak reached (default 0.20, the FastDepth figure on a TX2).")
@click.option("--json", "json_path", default=None, metavar="FILE",
              help="Write the results to FILE (schema: dimde_measure.bench; with --train: dimde-bench-train/1).")
@click.option("--markdown", "as_markdown", is_flag=True, help="Print README-ready markdown tables.")
@click.option("--sweep", default=None, help="iterations=1,3,5,8 or size=320x96,640x192,1024x320.")
@click.option("--checkpoint", default=None, type=click.Path(dir_okay=False),
              help="Checkpoint the bundle was exported from: time the same nets in PyTorch (needs torch).")
@click.option("--no-pytorch", is_flag=True, help="Skip the PyTorch comparison.")
@click.option("--train", "train_mode", is_flag=True,
              help="Time training instead (needs torch): a few real optimiser steps of a recipe phase, per part.")
@click.option("--preset", type=click.Choice(["cpu", "paper"]), default="cpu", show_default=True,
              help="--train: model and training preset.")
@click.option("--phase", type=click.Choice(["prior", "mixed", "self"]), default="prior", show_default=True,
              help="--train: supervised prior, self-supervised + supervised, or self-supervised only.")
@click.option("--batch", type=int, default=8, show_default=True, help="--train: batch size.")
@click.option("--steps", type=int, default=8, show_default=True, help="--train: timed optimiser steps.")
@click.option("--workers", type=int, default=0, show_default=True, help="--train: data loader worker processes.")
@click.option("--stream-synth", "stream_slots", type=click.IntRange(min=0), default=0, show_default=True,
              help="--train: N streamed generator items (N >= --batch) beside the benchmark's 3 rendered "
                   "sequences (30 items), rendered while training as dimde-train --stream-synth does.")
@click.option("--nproc", type=click.IntRange(min=1, max=64), default=1, show_default=True,
              help="--train: data-parallel processes, as dimde-train --nproc (N divides --batch; each "
                   "--threads threads, default the cores / N); samples/s counts the whole batch.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bar on stderr.")
@debug_option
@handle_errors
def main(bundle: str | None, provider: str, threads: int | None, size: str | None, frames: int, warmup: int,
         iterations: int | None, input_video: str | None, save: str | None, scenario: str, seed: int, target: str,
         efficiency: float | None, json_path: str | None, as_markdown: bool, sweep: str | None,
         checkpoint: str | None, no_pytorch: bool, train_mode: bool, preset: str, phase: str, batch: int,
         steps: int, workers: int, stream_slots: int, nproc: int, progress: bool, debug: bool) -> None:
    """Benchmark a model bundle on this machine and project its latency to other devices (or, with
    --train, the trainer's throughput)."""
    check_output_file(json_path, "--json")
    for given, name in ((stream_slots, "--stream-synth"), (nproc > 1, "--nproc")):
        if given and not train_mode:
            raise DimdeError(f"{name} goes with --train")
    if save and train_mode:
        raise DimdeError("--save times the video pipeline; it does not combine with --train")
    saved = parse_save(save)
    if train_mode:
        _train_bench(preset, phase, size, batch, steps, warmup, workers, threads, iterations, json_path,
                     stream_slots, nproc)
        return
    if efficiency is not None and not 0 < efficiency <= 1:
        raise DimdeError(f"efficiency must be in (0, 1] (got {efficiency})")
    tune_process_for_pipeline()              # it times dimde-infer's threaded pipeline
    eff = Efficiency() if efficiency is None else Efficiency(compute=efficiency, source="given with --efficiency")
    cfg = BenchConfig(engine=EngineConfig(iterations=iterations, provider=provider, threads=threads),
                      frames=frames, warmup=warmup, size=parse_size(size) if size else None,
                      input_video=input_video, scenario=scenario, seed=seed,
                      targets=tuple(sorted(TARGETS)) if target == "all" else (target,),
                      efficiency=eff, progress=progress, save=saved)
    runner, skip = None, None
    if no_pytorch:
        skip = "--no-pytorch"
    elif checkpoint is None:
        skip = "no --checkpoint given: the PyTorch comparison needs the checkpoint the bundle was exported from"
    elif importlib.util.find_spec("torch") is None:
        skip = "torch is not installed (pip install '.[train]')"
    else:
        runner = _torch_runner(Path(checkpoint), bundle, threads)
    result = run_bench(bundle, cfg, parse_sweep(sweep) if sweep else None, runner, skip)
    if json_path:
        write_json(result, json_path)
    click.echo(markdown(result) if as_markdown else text_summary(result), nl=False)


if __name__ == "__main__":
    main()
