"""Self-supervised trainer: static + dynamic depth nets, IEBins head and pose net on monocular video.

One step: the static net on I_t gives multi-scale disparity and the IEBins inputs; the pose net gives
T_{t->t-1} and T_{t->t+1}; the dynamic net sees M_dyn * I_t and the motion channels; IEBins runs
T_train refinement steps; `dimde_models.losses.total_loss` combines every term. Checkpoints follow
docs/ARCHITECTURE.md ("Checkpoint") and are written atomically; a run resumes exactly (model,
optimiser, step, RNG) and Ctrl-C saves a checkpoint first.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import signal
import threading
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from dimde_infer import camera
from dimde_infer.atomic import atomic_path, atomic_write_text
from dimde_infer.errors import DimdeError
from dimde_infer.motion import MotionConfig

from . import build_models, distributed
from .checkpoint import (CHECKPOINT_FORMAT, numpy_rng_state, read_checkpoint, recipe_difference, set_numpy_rng_state,
                         write_slim)
from .config import ModelConfig
from .data import AspectConfig, AugmentConfig, Clip, DataConfig, TripletDataset, open_clips
from .plan import BatchPlan
from .precision import NetRunner, net_runner, uses_bf16
from .stream import STEP_SPAN, StreamConfig, check_run
from .iebins_head import run_iebins
from .layers import disp_to_depth, pose_to_matrix
from .losses import LossConfig, Views, supervised_terms, total_loss
from .pose_net import split_pose

CHECKPOINT_NAME = "ckpt_last.pt"
LOG_NAME = "log.jsonl"
AMP_MODES = ("auto", "bf16", "off")
NORM_MEAN, NORM_STD = 0.45, 0.225  # docs/ARCHITECTURE.md: (x / 255 - mean) / std


@dataclass(frozen=True)
class TrainConfig:
    """Training schedule and data settings; sizes in pixels (both multiples of 32)."""

    height: int = 96
    width: int = 320
    batch_size: int = 6
    lr: float = 3e-4                  # paper 1e-4; higher on CPU-sized runs to make progress
    weight_decay: float = 0.0
    epochs: int = 20                  # used when steps is not given
    lr_decay_epochs: int | None = None  # paper: x lr_decay_factor every 20 epochs
    lr_decay_factor: float = 0.1
    seed: int = 42
    iebins_steps: int = 2             # T_train
    train_dynamic: bool = True
    ckpt_every: int = 500             # steps
    snapshot_every: int = 0           # steps between weights-only snap_STEP.pt copies kept for weight
                                      # averaging (python -m dimde_models.checkpoint --average); 0 = none
    log_every: int = 10               # steps
    num_workers: int = 0
    num_threads: int | None = None    # torch CPU threads (None: torch's default; 1 on a busy machine)
    grad_clip: float | None = 10.0
    # the learned prior (issue: supervised depth from the generator's exact ground truth, then mixed):
    prior_steps: int = 0              # first steps: supervised terms only, on items with GT depth (no pose net)
    supervised_weight: float = 0.0    # weight of the supervised terms after prior_steps (0: self-supervised only)
    real_fraction: float = 0.0        # share of each later batch drawn from clips without GT (0: uniform)
    iebins_photo_stages: int = 0      # photometric loss on the last k IEBins stages only (0: every stage)
    max_minutes: float | None = None  # stop (checkpoint saved) after this much wall time, whatever the steps
    # pose net input at this share of the training size: 0.5 costs a quarter of 1.0 and, with
    # loss.photo_scales = 1, makes the mixed step 1.5x faster at no loss of accuracy (120-step A/B from
    # the shipped weights, same batches: tune seeds 0.090 -> 0.088, KITTI 0.390 -> 0.394, DGP 0.392 -> 0.341)
    pose_scale: float = 0.5
    # bf16 autocast of the static, dynamic and pose nets' forward passes (the IEBins head, the bins, the
    # warps and the losses stay float32): "auto" is on for CUDA and off on CPU (this CPU runs bf16
    # convolutions 4x slower than fp32), "bf16" / "off" force it; a run records the one it used
    amp: str = "auto"
    channels_last: bool = True        # NHWC nets and inputs: oneDNN's fast path on CPU (static net fwd+bwd ~25% faster)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    stream: StreamConfig = field(default_factory=StreamConfig)   # generator items rendered while training
    aspects: AspectConfig = field(default_factory=AspectConfig)  # a share of the steps at other aspect ratios

    def __post_init__(self) -> None:
        """Check sizes and rates; DimdeError with a one-line message on a bad value."""
        if self.height <= 0 or self.width <= 0 or self.height % 32 or self.width % 32:
            raise DimdeError(f"training size must be positive multiples of 32, got {self.width}x{self.height}")
        if self.batch_size < 1:
            raise DimdeError(f"batch size must be >= 1, got {self.batch_size}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise DimdeError(f"learning rate must be positive, got {self.lr}")
        if self.iebins_steps < 0:
            raise DimdeError(f"iebins_steps must be >= 0, got {self.iebins_steps}")
        if self.ckpt_every < 1 or self.log_every < 1 or self.snapshot_every < 0:
            raise DimdeError("ckpt_every and log_every must be >= 1, snapshot_every >= 0")
        if self.num_threads is not None and self.num_threads < 1:
            raise DimdeError(f"num_threads must be >= 1, got {self.num_threads}")
        if self.prior_steps < 0 or self.supervised_weight < 0 or self.iebins_photo_stages < 0:
            raise DimdeError("prior_steps, supervised_weight and iebins_photo_stages must be >= 0")
        if self.loss.photo_scales < 1:
            raise DimdeError(f"loss.photo_scales must be >= 1 (1 = full resolution only), got {self.loss.photo_scales}")
        if not 0.1 <= self.pose_scale <= 1.0:
            raise DimdeError(f"pose_scale must be in [0.1, 1], got {self.pose_scale}")
        if not 0.0 <= self.real_fraction <= 1.0:
            raise DimdeError(f"real_fraction must be in [0, 1], got {self.real_fraction}")
        if self.amp not in AMP_MODES:
            raise DimdeError(f"amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}")

    @classmethod
    def preset(cls, name: str) -> "TrainConfig":
        """"cpu" (small, fast, the default) or "paper" (Paper Sec. 4.1: batch 16, lr 1e-4 x0.1/20 epochs,
        wd 1e-6, 50 epochs, seed 42, 640x192)."""
        if name == "cpu":
            return cls()
        if name == "paper":
            return cls(height=192, width=640, batch_size=16, lr=1e-4, weight_decay=1e-6, epochs=50,
                       lr_decay_epochs=20, lr_decay_factor=0.1, seed=42, iebins_steps=3, ckpt_every=2000,
                       log_every=50, num_workers=2, pose_scale=1.0,
                       loss=LossConfig(photo_scales=4, ssim_grey=False, scale_keeps_shape=False))
        raise DimdeError(f"unknown training preset {name!r} (choose from cpu, paper)")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (nested configs as dicts, tuples as lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base: "TrainConfig | None" = None) -> "TrainConfig":
        """Config from a dict (e.g. a --config file or a checkpoint), over `base`; unknown keys are an error."""
        return _from_dict(cls, data, base or cls())

    def streaming(self, slots: int) -> "TrainConfig":
        """A copy with `slots` streamed generator items (models.stream; 0: none)."""
        return self.replace(stream=dataclasses.replace(self.stream, slots=slots))

    def replace(self, **changes: Any) -> "TrainConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def _from_dict(cls: type, data: Mapping[str, Any], base: Any) -> Any:
    """Rebuild a (nested) frozen dataclass from a dict over `base`; DimdeError on unknown keys."""
    if not isinstance(data, Mapping):
        raise DimdeError(f"{cls.__name__}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise DimdeError(f"{cls.__name__}: unknown key(s) {', '.join(unknown)}")
    changes = {}
    for name, value in data.items():
        current = getattr(base, name)
        if dataclasses.is_dataclass(current):
            changes[name] = _from_dict(type(current), value, current)
        elif isinstance(current, tuple):
            if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
                raise DimdeError(f"{cls.__name__}.{name}: expected a list, got {value!r}")
            changes[name] = tuple(value)
        else:
            changes[name] = value
    try:
        return dataclasses.replace(base, **changes)
    except TypeError as exc:
        raise DimdeError(f"{cls.__name__}: {exc}") from None


@dataclass
class TrainResult:
    """What a run did: final step, checkpoint path, last logged losses, throughput (frames/s)."""

    step: int
    checkpoint: Path
    losses: dict[str, float]
    frames_per_s: float
    elapsed_s: float


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA) and NumPy's legacy global generator."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2 ** 32))


def normalise(rgb: torch.Tensor) -> torch.Tensor:
    """RGB [B, 3, H, W] in [0, 1] -> net input (x - mean) / std."""
    return (rgb - NORM_MEAN) / NORM_STD


def predict_poses(pose_net: Callable[[torch.Tensor], torch.Tensor], target_n: torch.Tensor,
                  sources_n: Sequence[torch.Tensor], scale: float = 1.0) -> list[torch.Tensor]:
    """T [B, 4, 4] mapping target-camera points into each source camera (pose net on (target, source)).

    All pairs go through the pose net as one batch [S * B, 6, H, W], area-resized by `scale` first (the
    pose is a handful of numbers: the pose net at half size costs a quarter and sees the same motion).
    """
    pairs = torch.cat([torch.cat([target_n, src], 1) for src in sources_n], 0)
    if scale != 1.0:
        h, w = pairs.shape[-2:]
        pairs = F.interpolate(pairs, size=(max(32, round(h * scale)), max(32, round(w * scale))), mode="area")
    axisangle, translation = split_pose(pose_net(pairs))
    return list(pose_to_matrix(axisangle, translation).chunk(len(sources_n), 0))


def _dynamic_depth(nets: Mapping[str, nn.Module], target_n: torch.Tensor, batch: Mapping[str, torch.Tensor],
                   fill: torch.Tensor, run: NetRunner) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The dynamic net on the items that have a moving object only (depth, disp [B, 1, H, W]; the other
    items get `fill`, detached, where M_dyn is 0 anyway), or None when no item has one."""
    has = batch["mask"].flatten(1).amax(1) > 0
    if not bool(has.any()):
        return None
    idx = has.nonzero().flatten()
    # Paper Sec. 3.1.1: D_dyn = Theta_dyn(M_dyn * I_r), motion cues as extra channels
    dyn = run(nets["dynamic_net"], target_n[idx] * batch["mask"][idx], batch["motion"][idx])
    if len(idx) == len(has):
        return dyn["depth"], dyn["disp"][0]
    depth = fill.detach().clone().index_copy(0, idx, dyn["depth"])
    disp = torch.zeros_like(fill).index_copy(0, idx, dyn["disp"][0])
    return depth, disp


def make_optimizer(nets: Mapping[str, nn.Module], cfg: TrainConfig) -> torch.optim.Adam:
    """Fused Adam (Paper Sec. 4.1; one pass over all tensors: 27 -> 9 ms a CPU mixed step) over the nets'
    parameters, the dynamic net's only when cfg.train_dynamic."""
    params = [p for n, net in nets.items() if n != "dynamic_net" or cfg.train_dynamic for p in net.parameters()]
    return torch.optim.Adam(params, lr=cfg.lr, betas=(0.9, 0.999), weight_decay=cfg.weight_decay, fused=True)


def _layout(x: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """A net input [B, C, H, W] in the memory layout the nets use (channels_last or contiguous)."""
    return x.contiguous(memory_format=torch.channels_last) if cfg.channels_last else x


def to_layout(nets: Mapping[str, nn.Module], cfg: TrainConfig) -> None:
    """Put every net's weights in the training memory layout (in place)."""
    if cfg.channels_last:
        for net in nets.values():
            net.to(memory_format=torch.channels_last)


def _no_timer(_part: str) -> contextlib.AbstractContextManager:
    """The default `forward_losses` timer: times nothing."""
    return contextlib.nullcontext()


def forward_losses(nets: Mapping[str, nn.Module], batch: Mapping[str, torch.Tensor], model_cfg: ModelConfig,
                   train_cfg: TrainConfig, prior: bool = False,
                   timer: Callable[[str], contextlib.AbstractContextManager] = _no_timer) -> dict[str, torch.Tensor]:
    """One forward pass of all nets on a batch and every loss term (see losses.total_loss).

    prior: the supervised prior alone (static, IEBins and dynamic nets against the GT depth; no pose net,
    no photometric terms). Otherwise the self-supervised terms plus, with train_cfg.supervised_weight, the
    supervised ones on the items that have GT depth. timer(part) wraps each part ("static", "dynamic",
    "iebins", "pose", "losses") for dimde-bench --train.
    """
    run = net_runner(train_cfg, batch["target_aug"].device.type)
    with timer("static"):
        target_n = _layout(normalise(batch["target_aug"]), train_cfg)
        static = run(nets["static_net"], target_n)
        _, _, h, w = target_n.shape
        # Paper "Multi-Scale Depth Prediction": every scale upsampled to full resolution before the loss
        depths = [disp_to_depth(F.interpolate(d, size=(h, w), mode="bilinear", align_corners=False),
                                model_cfg.d_min, model_cfg.d_max) for d in static["disp"]]
    dyn_depth = dyn_disp = None
    if train_cfg.train_dynamic:
        with timer("dynamic"):
            found = _dynamic_depth(nets, target_n, batch, depths[0], run)
        if found is not None:
            dyn_depth, dyn_disp = found
    stages: list[torch.Tensor] = []
    if train_cfg.iebins_steps > 0:
        with timer("iebins"):
            ie = run_iebins(nets["iebins_head"], static["context"], static["hidden0"], static["depth_lr"],
                            static["depth"], train_cfg.iebins_steps, model_cfg)
            # docs/ARCHITECTURE.md IEBins rule 3: D_final(t) = depth * upsample(D_t / depth_lr), per stage
            stages = [static["depth"] * F.interpolate(d / static["depth_lr"], size=(h, w), mode="bilinear",
                                                      align_corners=False) for d in ie["depths"]]
    sup_weight = 1.0 if prior else train_cfg.supervised_weight
    if prior:
        with timer("losses"):
            terms = supervised_terms(depths, stages, dyn_depth, batch["depth_gt"], batch["mask"], train_cfg.loss)
            terms["total"] = terms["sup"]
    else:
        with timer("pose"):
            poses = predict_poses(functools.partial(run, nets["pose_net"]), target_n,
                                  [_layout(normalise(batch["prev_aug"]), train_cfg),
                                   _layout(normalise(batch["next_aug"]), train_cfg)], train_cfg.pose_scale)
        with timer("losses"):
            views = Views(target=batch["target"], sources=[batch["prev"], batch["next"]], poses=poses,
                          k=batch["K"], k_inv=batch["K_inv"], mask=batch["mask"], labels=batch["labels"])
            photo_stages = stages[-train_cfg.iebins_photo_stages:] if train_cfg.iebins_photo_stages else stages
            terms = total_loss(views, depths, static["disp"], dyn_depth, dyn_disp, photo_stages, train_cfg.loss)
            terms["t_norm"] = torch.linalg.vector_norm(poses[0].detach()[:, :3, 3], dim=1).mean()
            if sup_weight > 0:
                sup = supervised_terms(depths, stages, dyn_depth, batch["depth_gt"], batch["mask"], train_cfg.loss)
                terms.update(sup)
                terms["total"] = terms["total"] + sup_weight * sup["sup"]
    # monitor, not a loss: the model's depth scale (median metres)
    terms["depth_p50"] = static["depth"].detach().median()
    return terms


def build_dataset(data_paths: Sequence[str | Path], train_cfg: TrainConfig, flow_scale: float = 10.0,
                  intrinsics: tuple[float, ...] | None = None) -> TripletDataset:
    """Triplet dataset over every clip of every data path, at the training size (flow_scale in pixels)."""
    if not data_paths and not train_cfg.stream.slots:
        raise DimdeError("no --data path given (and no streamed generator: --stream-synth)")
    size = (train_cfg.height, train_cfg.width)
    sizes = [size, *train_cfg.aspects.active_sizes]
    sized: dict[tuple[int, int], list[Clip]] = {hw: [] for hw in sizes}
    for path in data_paths:
        for hw in sized:
            sized[hw].extend(open_clips(path, hw, intrinsics))
    cfg = DataConfig(height=size[0], width=size[1], augment=train_cfg.augment, motion=train_cfg.motion,
                     flow_scale=flow_scale, stream=train_cfg.stream, aspects=train_cfg.aspects)
    return TripletDataset(sized[size], cfg, seed=train_cfg.seed, sized=sized)


def describe_data(data_paths: Sequence[str | Path], dataset: Any) -> list[dict[str, Any]]:
    """What a run trained on, for the checkpoint and the bundle manifest: per --data path its clips and
    frames, and a generator sequence's scenario, seed, size and frame count (from its meta.json)."""
    out: list[dict[str, Any]] = []
    for p in data_paths:
        entry: dict[str, Any] = {"path": str(p)}
        meta = Path(p) / "meta.json"
        if meta.is_file():
            try:
                m = json.loads(meta.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                m = {}
            cfg = m if isinstance(m, dict) else {}
            entry["generator"] = {k: cfg.get(k) for k in ("scenario", "seed", "frames", "height", "width")
                                  if k in cfg}
        out.append(entry)
    out.append({"clips": len(dataset.clips), "frames": int(sum(len(c) for c in dataset.clips)),
                "triplets": len(dataset.items)})
    stream = dataset.cfg.stream
    if stream.slots:
        out.append({"stream": dataclasses.asdict(stream), "seeds": f"{stream.seed0} + run seed x {STEP_SPAN} + "
                    f"step x {stream.slots} + slot (models/stream.py)", "licence": "generated (project's own)"})
    return out


def learning_rate(step: int, steps_per_epoch: int, cfg: TrainConfig) -> float:
    """Paper Sec. 4.1 step schedule: lr x decay_factor every lr_decay_epochs epochs (constant if None)."""
    if not cfg.lr_decay_epochs:
        return cfg.lr
    return cfg.lr * cfg.lr_decay_factor ** ((step // steps_per_epoch) // cfg.lr_decay_epochs)


def save_checkpoint(path: Path, nets: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer, step: int,
                    model_cfg: ModelConfig, train_cfg: TrainConfig, k_norm: list[list[float]],
                    data: list[dict[str, Any]] | None = None, world_size: int = 1) -> None:
    """Write the checkpoint dict (docs/ARCHITECTURE.md "Checkpoint") atomically."""
    state = {"format": CHECKPOINT_FORMAT, "config": model_cfg.to_dict(), "train_config": train_cfg.to_dict(),
             "step": int(step), "optimizer": optimizer.state_dict(), "intrinsics_norm": k_norm,
             "rng": {"torch": torch.get_rng_state(), "numpy": numpy_rng_state()}, "data": data,
             "world_size": int(world_size)}
    if torch.cuda.is_available():
        state["rng"]["cuda"] = torch.cuda.get_rng_state_all()
    for name, net in nets.items():
        state[name] = net.state_dict()
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: str | Path, device: str = "cpu") -> dict[str, Any]:
    """Read a checkpoint dict (dimde_models.checkpoint: weights-only, no code runs) and check its format."""
    ckpt = read_checkpoint(path, device)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise DimdeError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    return ckpt


def nets_from_checkpoint(ckpt: Mapping[str, Any], device: str = "cpu") -> tuple[dict[str, nn.Module], ModelConfig]:
    """Rebuild the four nets from a checkpoint dict and load their weights (eval mode)."""
    cfg = ModelConfig.from_dict(ckpt["config"])
    nets = build_models(cfg)
    for name, net in nets.items():
        net.load_state_dict(ckpt[name])
        net.to(device).eval()
    return nets, cfg


@torch.no_grad()
def predict_depth(nets: Mapping[str, nn.Module], model_cfg: ModelConfig, rgb: torch.Tensor,
                  iterations: int = 0) -> torch.Tensor:
    """Depth [B, 1, H, W] (metres, model scale) of RGB [B, 3, H, W] in [0, 1]: static net, then T IEBins steps."""
    static = nets["static_net"](normalise(rgb))
    if iterations <= 0:
        return static["depth"]
    ie = run_iebins(nets["iebins_head"], static["context"], static["hidden0"], static["depth_lr"],
                    static["depth"], iterations, model_cfg)
    return ie["depth"]


# training settings that have a dimde-train option of their own (named in a refused resume's message)
SETTING_OPTIONS = {"stream.slots": "--stream-synth", "amp": "--amp", "lr": "--lr", "batch_size": "--batch-size",
                   "height": "--size", "width": "--size"}


def _option_hint(diff: str) -> str:
    """' or OPTION VALUE' for a recipe difference 'key: saved (checkpoint) vs ...' whose key has an option."""
    key, _, rest = diff.partition(": ")
    option = SETTING_OPTIONS.get(key)
    if option is None or option == "--size":
        return f" or {option}" if option else ""
    return f" or {option} {rest.split(' (checkpoint)')[0]}"


def _restore(ckpt: Mapping[str, Any], nets: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer,
             model_cfg: ModelConfig, train_cfg: TrainConfig) -> int:
    """Load weights, optimiser (with its saved flags: a checkpoint from before fused Adam resumes unfused)
    and RNG from a checkpoint into a run; returns its step. One trained with other settings is refused."""
    if ModelConfig.from_dict(ckpt["config"]) != model_cfg:
        raise DimdeError("checkpoint's model config differs from this run's; resume with the same settings")
    diff = recipe_difference(ckpt.get("train_config") or {}, train_cfg.to_dict())
    if diff is not None:
        raise DimdeError(f"--resume: the checkpoint was trained with other settings ({diff}); "
                         f"pass the run's --config{_option_hint(diff)}")
    for name, net in nets.items():
        net.load_state_dict(ckpt[name])
    optimizer.load_state_dict(ckpt["optimizer"])
    rng = ckpt.get("rng", {})
    if "torch" in rng:
        torch.set_rng_state(rng["torch"].cpu())
    if "numpy" in rng:
        set_numpy_rng_state(rng["numpy"])
    if "cuda" in rng and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    return int(ckpt["step"])


def _init_weights(ckpt: Mapping[str, Any], nets: Mapping[str, nn.Module], model_cfg: ModelConfig, where: str) -> None:
    """Load a checkpoint's net weights into a new run's nets (the model configs must agree but for the size)."""
    theirs = ModelConfig.from_dict(ckpt["config"]).replace(height=model_cfg.height, width=model_cfg.width)
    if theirs != model_cfg:
        raise DimdeError(f"{where}: --init checkpoint's model config differs from this run's preset/config")
    for name, net in nets.items():
        if name not in ckpt:
            raise DimdeError(f"{where}: --init checkpoint has no {name} weights")
        net.load_state_dict(ckpt[name])


def _trim_log(log_path: Path, step: int) -> None:
    """Drop log lines after `step` (a resumed run rewrites them), atomically."""
    if not log_path.is_file():
        return
    keep = []
    for line in log_path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue  # a line cut by a crash
    atomic_write_text(log_path, "".join(k + "\n" for k in keep))


def _to_device(batch: Mapping[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """Move every tensor of a batch to device."""
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@contextlib.contextmanager
def _stop_signals() -> Iterator[None]:
    """Turn SIGTERM and SIGINT into KeyboardInterrupt, so a background run (where the shell ignores
    SIGINT) can be stopped with `kill` and still save its checkpoint; restores the old handlers."""
    def _raise(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        for sig in old:
            signal.signal(sig, _raise)
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _progress(total: int, start: int, enabled: bool) -> Any:
    """tqdm bar over optimiser steps (None when disabled)."""
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=start, unit="step", dynamic_ncols=True)


def train(data_paths: Sequence[str | Path], out_dir: str | Path, model_cfg: ModelConfig | None = None,
          train_cfg: TrainConfig | None = None, steps: int | None = None, resume: bool = False,
          device: str = "cpu", progress: bool = True,
          intrinsics: tuple[float, ...] | None = None, init: str | Path | None = None, nproc: int = 1) -> TrainResult:
    """Train on the clips of data_paths, writing log.jsonl and ckpt_last.pt into out_dir.

    steps: total optimiser steps of the run (a resumed run continues up to it); None = epochs of the
    config. The net size is the training size (model_cfg.height/width are set from train_cfg).
    init: a checkpoint whose net weights a new run starts from (same model config; optimiser and step fresh).
    nproc > 1: data-parallel over that many spawned processes (dimde_models.distributed); under torchrun
    (WORLD_SIZE set) this process is one rank.
    """
    train_cfg = train_cfg or TrainConfig()
    if nproc < 1:
        raise DimdeError(f"--nproc must be >= 1, got {nproc}")
    check_run(train_cfg.stream, train_cfg.batch_size, steps)   # before any process or folder is made
    if nproc > 1 and int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        if train_cfg.batch_size % nproc:
            raise DimdeError(f"batch size {train_cfg.batch_size} must be a multiple of --nproc {nproc}")
        t0 = time.perf_counter()
        distributed.spawn(train, nproc, data_paths, out_dir, model_cfg, train_cfg, steps, resume, device, progress,
                          intrinsics, init, 1)
        return _result_from_run(Path(out_dir), time.perf_counter() - t0)
    threads = torch.get_num_threads()
    if train_cfg.num_threads:
        torch.set_num_threads(train_cfg.num_threads)
    try:
        return _train(data_paths, Path(out_dir), model_cfg, train_cfg, steps, resume, device, progress, intrinsics,
                      init)
    finally:
        torch.set_num_threads(threads)


def _result_from_run(out: Path, elapsed: float) -> TrainResult:
    """The TrainResult of a finished (multi-process) run, from its checkpoint and last log line."""
    ckpt = load_checkpoint(out / CHECKPOINT_NAME)
    last: dict[str, float] = {}
    if (out / LOG_NAME).is_file():
        lines = [ln for ln in (out / LOG_NAME).read_text().splitlines() if ln.strip()]
        last = {k: v for k, v in json.loads(lines[-1]).items() if isinstance(v, float)} if lines else {}
    return TrainResult(step=int(ckpt["step"]), checkpoint=out / CHECKPOINT_NAME, losses=last,
                       frames_per_s=float(last.get("frames_per_s", 0.0)), elapsed_s=elapsed)


def _train(data_paths: Sequence[str | Path], out: Path, model_cfg: ModelConfig | None, train_cfg: TrainConfig,
           steps: int | None, resume: bool, device: str, progress: bool,
           intrinsics: tuple[float, ...] | None, init: str | Path | None = None) -> TrainResult:
    """The body of `train` (thread count already set; one rank of a multi-process run)."""
    info = distributed.from_env(device)
    # the precision the run uses, recorded as such (a resume on another device type is checked against it)
    train_cfg = train_cfg.replace(amp="bf16" if uses_bf16(train_cfg, torch.device(device).type) else "off")
    model_cfg = (model_cfg or ModelConfig()).replace(height=train_cfg.height, width=train_cfg.width)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise DimdeError("--device cuda requested but CUDA is not available")
    ckpt_path, log_path = out / CHECKPOINT_NAME, out / LOG_NAME
    if init is not None and resume:
        raise DimdeError("--init starts a new run; --resume continues one: give only one")
    if ckpt_path.exists() and not resume:
        raise DimdeError(f"{out} already holds {CHECKPOINT_NAME}: pass --resume or choose another --out")
    if resume and not ckpt_path.exists():
        raise DimdeError(f"--resume: no {CHECKPOINT_NAME} in {out}")
    seed_everything(train_cfg.seed)
    dataset = build_dataset(data_paths, train_cfg, model_cfg.flow_scale, intrinsics)
    dev = torch.device(device)
    nets = {k: v.to(dev) for k, v in build_models(model_cfg).items()}
    optimizer = make_optimizer(nets, train_cfg)
    start = 0
    to_layout(nets, train_cfg)
    if init is not None:
        _init_weights(load_checkpoint(init, device), nets, model_cfg, str(init))
    if resume:
        start = _restore(load_checkpoint(ckpt_path, device), nets, optimizer, model_cfg, train_cfg)
        if info.main:
            _trim_log(log_path, start)
    plan_probe = BatchPlan(len(dataset), train_cfg.batch_size, train_cfg.seed, 0, 0)
    total = steps if steps is not None else train_cfg.epochs * plan_probe.steps_per_epoch
    if total < 0:
        raise DimdeError(f"--steps must be >= 0, got {total}")
    check_run(train_cfg.stream, 0, total)   # the epochs' length, known now: before the run folder is made
    if info.main:
        out.mkdir(parents=True, exist_ok=True)
    k_norm = camera.normalised(dataset.reference_k(), train_cfg.height, train_cfg.width)
    run = _Run(nets, optimizer, model_cfg, train_cfg, ckpt_path, log_path, k_norm, dev,
               describe_data(data_paths, dataset), info)
    plan: Any = BatchPlan(len(dataset), train_cfg.batch_size, train_cfg.seed, start, max(start, total),
                          dataset.gt_items, train_cfg.prior_steps, train_cfg.real_fraction, len(dataset.items))
    if info.world > 1:
        plan = distributed.ShardedPlan(plan, info)
        progress = progress and info.main
    # own generator: creating the loader must not draw from the global RNG restored on resume
    loader = DataLoader(dataset, batch_sampler=plan, num_workers=train_cfg.num_workers,
                        generator=torch.Generator().manual_seed(train_cfg.seed + start))
    return run.loop(loader, plan, start, max(start, total), progress)


class _Run:
    """The mutable state of one training run (nets, optimiser, log and checkpoint paths)."""

    def __init__(self, nets: dict[str, nn.Module], optimizer: torch.optim.Optimizer, model_cfg: ModelConfig,
                 train_cfg: TrainConfig, ckpt_path: Path, log_path: Path, k_norm: list[list[float]],
                 device: torch.device, data: list[dict[str, Any]] | None = None,
                 info: distributed.DistInfo = distributed.DistInfo()) -> None:
        self.nets, self.optimizer, self.model_cfg, self.train_cfg = nets, optimizer, model_cfg, train_cfg
        self.ckpt_path, self.log_path, self.k_norm, self.device = ckpt_path, log_path, k_norm, device
        self.data, self.info = data, info

    def save(self, step: int) -> None:
        """Checkpoint at `step` completed optimiser steps (rank 0 only)."""
        if self.info.main:
            save_checkpoint(self.ckpt_path, self.nets, self.optimizer, step, self.model_cfg, self.train_cfg,
                            self.k_norm, self.data, self.info.world)

    def snapshot(self, step: int) -> None:
        """A weights-only float16 copy of the nets at `step` beside the checkpoint (rank 0 only)."""
        if self.info.main:
            if step % self.train_cfg.ckpt_every:
                self.save(step)
            write_slim(self.ckpt_path, self.ckpt_path.with_name(f"snap_{step:06d}.pt"))

    def step(self, batch: Mapping[str, torch.Tensor], lr: float, prior: bool = False) -> dict[str, float]:
        """One optimiser step (prior: the supervised prior alone); returns the loss terms as floats."""
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        for net in self.nets.values():
            net.train()
        terms = forward_losses(self.nets, _to_device(batch, self.device), self.model_cfg, self.train_cfg, prior)
        if not torch.isfinite(terms["total"]):
            raise DimdeError("training diverged (non-finite loss); lower --lr")
        self.optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        params = [p for grp in self.optimizer.param_groups for p in grp["params"]]
        distributed.average_gradients(params, self.info)
        if self.train_cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(params, self.train_cfg.grad_clip)
        self.optimizer.step()
        return distributed.average_terms({k: float(v.detach()) for k, v in terms.items()}, self.info)

    def loop(self, loader: DataLoader, plan: BatchPlan, start: int, stop: int, progress: bool) -> TrainResult:
        """Run steps start..stop, logging and checkpointing; Ctrl-C or SIGTERM saves, then re-raises."""
        with _stop_signals():
            return self._loop(loader, plan, start, stop, progress)

    def _loop(self, loader: DataLoader, plan: BatchPlan, start: int, stop: int, progress: bool) -> TrainResult:
        """The training loop proper (see `loop`)."""
        bar = _progress(stop, start, progress)
        t0 = time.perf_counter()
        last: dict[str, float] = {}
        fps, step = 0.0, start
        frames = 0
        try:
            with (self.log_path.open("a") if self.info.main else contextlib.nullcontext()) as log:
                tick = time.perf_counter()
                for batch in loader:
                    lr = learning_rate(step, plan.steps_per_epoch, self.train_cfg)
                    last = self.step(batch, lr, plan.is_prior(step))
                    step += 1
                    now = time.perf_counter()
                    n = int(batch["target"].shape[0]) * self.info.world
                    frames += n
                    fps = n / max(now - tick, 1e-9) if fps == 0 else 0.9 * fps + 0.1 * n / max(now - tick, 1e-9)
                    tick = now
                    if log is not None and (step % self.train_cfg.log_every == 0 or step == stop):
                        entry = {"step": step, **{k: round(v, 6) for k, v in last.items()}, "lr": lr,
                                 "frames_per_s": round(fps, 3), "elapsed_s": round(now - t0, 3),
                                 "world_size": self.info.world}
                        log.write(json.dumps(entry) + "\n")
                        log.flush()
                    if step % self.train_cfg.ckpt_every == 0:
                        self.save(step)
                    if self.train_cfg.snapshot_every and step % self.train_cfg.snapshot_every == 0:
                        self.snapshot(step)
                    if self.train_cfg.max_minutes is not None and now - t0 > 60.0 * self.train_cfg.max_minutes:
                        break                      # the time budget: saved below like a finished run
                    if bar is not None:
                        bar.update(1)
                        shown = {"loss": last["total"], **{k: last[k] for k in ("photo", "sup") if k in last}}
                        bar.set_postfix(**{k: f"{v:.4f}" for k, v in shown.items()}, fps=f"{fps:.1f}")
        except KeyboardInterrupt:
            self.save(step)
            if bar is not None:
                bar.close()
            sys.stderr.write(f"interrupted at step {step}: checkpoint saved to {self.ckpt_path}; "
                             f"continue with --resume\n")
            raise
        if bar is not None:
            bar.close()
        self.save(step)
        elapsed = time.perf_counter() - t0
        avg = frames / elapsed if elapsed > 0 and frames else 0.0
        return TrainResult(step=step, checkpoint=self.ckpt_path, losses=last, frames_per_s=avg, elapsed_s=elapsed)
