"""`dimde-train`: self-supervised training on videos, frame folders, KITTI raw drives or GT sequences."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import click

from dimde_cli.common import COMMAND_SETTINGS, debug_option, handle_errors, parse_floats, parse_size
from dimde_infer.errors import DimdeError

if TYPE_CHECKING:  # torch-side types; imported lazily at run time
    from dimde_models.config import ModelConfig


def _read_config(path: str | None) -> dict:
    """The --config JSON file as a dict: {"model": {...}, "train": {...}} ({} without a file)."""
    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise DimdeError(f"{path}: cannot read config ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise DimdeError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(data, dict) or not set(data) <= {"model", "train"}:
        raise DimdeError(f"{path}: config must be a JSON object with keys 'model' and/or 'train'")
    return data


def _model_config(preset: str, changes: object, path: str | None) -> ModelConfig:
    """The preset's ModelConfig with the --config "model" entries over it; DimdeError on unknown keys."""
    from dimde_models.config import ModelConfig  # noqa: F811 (the run-time import)

    base = ModelConfig.preset(preset).to_dict()
    if not isinstance(changes, dict):
        raise DimdeError(f"{path}: 'model' must be a JSON object")
    unknown = sorted(set(changes) - set(base))
    if unknown:
        raise DimdeError(f"{path}: unknown model config key(s) {', '.join(unknown)}")
    return ModelConfig.from_dict({**base, **changes})


@click.command("dimde-train", **COMMAND_SETTINGS)
@click.option("--data", "data", multiple=True, type=click.Path(),
              help="Video file, frame folder, KITTI raw drive/date folder or dimde-synth sequence (repeatable).")
@click.option("--out", "out", type=click.Path(file_okay=False), help="Run folder (log.jsonl, ckpt_last.pt).")
@click.option("--config", "config", type=click.Path(dir_okay=False),
              help='JSON file {"model": {...ModelConfig}, "train": {...TrainConfig}} applied over the preset.')
@click.option("--preset", type=click.Choice(["cpu", "paper"]), default="cpu", show_default=True,
              help="Model and training preset.")
@click.option("--steps", type=int, default=None, help="Total optimiser steps (default: the preset's epochs).")
@click.option("--resume", is_flag=True, help="Continue the run in --out from ckpt_last.pt.")
@click.option("--init", "init", type=click.Path(dir_okay=False), default=None,
              help="Start a new run from this checkpoint's net weights (e.g. the shipped weights-only checkpoint).")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--amp", type=click.Choice(["auto", "bf16", "off"]), default=None,
              help="bf16 autocast of the nets (losses stay float32); auto (the config's default): on for "
                   "--device cuda, off on CPU, where bf16 convolutions are slower.")
@click.option("--nproc", type=int, default=1, show_default=True,
              help="Data-parallel processes on this machine (gloo on CPU, NCCL on CUDA); the batch is split "
                   "between them. Or launch with torchrun --nproc-per-node N -m dimde_cli.train.")
@click.option("--intrinsics", default=None,
              help="fx,fy,cx,cy in pixels of the source frames (videos and folders; default KITTI-like).")
@click.option("--size", default=None, help="Training size WxH, multiples of 32 (cpu preset 320x96).")
@click.option("--batch-size", type=int, default=None)
@click.option("--lr", type=float, default=None, help="Adam learning rate.")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="torch CPU threads (default: torch's choice; 1 is fastest on a busy machine).")
@click.option("--minutes", type=float, default=None,
              help="Stop after this many minutes of training (checkpoint saved; --resume continues).")
@click.option("--stream-synth", "stream_slots", type=click.IntRange(min=0), default=None,
              help="Train on N streamed generator items beside the --data ones: each time a batch draws one, "
                   "a fresh sequence is rendered, so none is seen twice (N >= --batch-size, at most 1,000,000; "
                   "a batch's generator share draws among rendered and streamed items in proportion; the "
                   "items count in an epoch, so give --steps). 0 = off. Config: train.stream.")
@click.option("--summary", is_flag=True, help="Print params/GFLOPs of the preset's nets at 640x192 and exit.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@debug_option
@handle_errors
def main(data: tuple[str, ...], out: str | None, config: str | None, preset: str, steps: int | None,
         resume: bool, init: str | None, device: str, amp: str | None, nproc: int, intrinsics: str | None, size: str | None, batch_size: int | None,
         lr: float | None, threads: int | None, minutes: float | None, stream_slots: int | None, summary: bool, quiet: bool, debug: bool) -> None:
    """Train the DI-MDE nets (static, dynamic, IEBins head, pose) without depth labels."""
    from dimde_models.trainer import TrainConfig, train

    overrides = _read_config(config)
    model_cfg = _model_config(preset, overrides.get("model", {}), config)
    if summary:
        from dimde_models.summary import format_summary, summarize
        click.echo(f"preset {preset} at 640x192 (batch 1):")
        click.echo(format_summary(summarize(model_cfg, height=192, width=640)))
        return
    if out is None:
        raise DimdeError("give --out RUN_DIR")
    train_cfg = TrainConfig.from_dict(overrides.get("train", {}), TrainConfig.preset(preset))
    changes: dict = {}
    if size is not None:
        changes["height"], changes["width"] = parse_size(size)
    if batch_size is not None:
        changes["batch_size"] = batch_size
    if lr is not None:
        changes["lr"] = lr
    if threads is not None:
        changes["num_threads"] = threads
    if minutes is not None:
        if not minutes > 0:
            raise DimdeError(f"--minutes must be > 0, got {minutes}")
        changes["max_minutes"] = minutes
    if amp is not None:
        changes["amp"] = amp
    train_cfg = train_cfg.replace(**changes) if changes else train_cfg
    if stream_slots is not None:
        train_cfg = train_cfg.streaming(stream_slots)
    if not data and not train_cfg.stream.slots:
        raise DimdeError("give at least one --data PATH (or --stream-synth N)")
    k = parse_floats(intrinsics, 4, "--intrinsics") if intrinsics else None
    result = train(list(data), out, model_cfg, train_cfg, steps=steps, resume=resume, device=device,
                   progress=not quiet, intrinsics=k, init=init, nproc=nproc)
    losses = ", ".join(f"{n} {result.losses[n]:.4f}" for n in ("total", "photo", "sup") if n in result.losses)
    if int(os.environ.get("RANK", "0")) != 0:
        return
    if not losses:
        click.echo(f"step {result.step}: no steps to run; checkpoint {result.checkpoint}")
        return
    click.echo(f"step {result.step}: {losses}; {result.frames_per_s:.1f} frames/s; "
               f"checkpoint {result.checkpoint}")


if __name__ == "__main__":
    main()
