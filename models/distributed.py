"""Data-parallel training over N processes with torch.distributed (gloo on CPU, NCCL on CUDA).

Each rank takes its shard (every world-th item) of every global batch; after backward the gradients of
every parameter are averaged across ranks, all-reduced in flat buckets (what DistributedDataParallel does;
its module wrapper is not used because the four nets run conditionally per step: the pose net not in
the prior phase, the dynamic net only on batches with moving objects, which DDP's reducer cannot follow
without find_unused_parameters and per-step graph checks). Rank 0 alone writes the log and checkpoints.
Launch with `dimde-train --nproc N` (processes spawned here) or `torchrun --nproc-per-node N -m
dimde_cli.train ...` (read from RANK / WORLD_SIZE / MASTER_ADDR / MASTER_PORT).
"""
from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from dimde_infer.errors import DimdeError


@dataclass(frozen=True)
class DistInfo:
    """This process's rank and the number of processes (world size 1: not distributed)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Whether this rank writes the log and checkpoints."""
        return self.rank == 0


def from_env(device: str) -> DistInfo:
    """Join the process group that RANK / WORLD_SIZE describe (torchrun or `spawn`); DistInfo() alone."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank = int(os.environ.get("RANK", "0"))
    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        dist.init_process_group(backend, init_method="env://", rank=rank, world_size=world)
    if device.startswith("cuda"):
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", rank)))
    return DistInfo(rank, world)


BUCKET_BYTES = 32 * 2 ** 20   # gradients all-reduced together, per dtype and device, up to this size


def average_gradients(params: Iterable[torch.nn.Parameter], info: DistInfo) -> None:
    """Average every parameter's gradient over the ranks (a parameter unused here counts as zero).

    The gradients go through the all-reduce in flat buckets (one call per bucket of up to BUCKET_BYTES,
    as DDP's reducer does): one call per parameter tensor (300-odd here) made the gloo round trips, not
    the sums, the cost of a data-parallel step on CPU."""
    if info.world <= 1:
        return
    buckets: dict[tuple, list[list[torch.Tensor]]] = {}
    sizes: dict[tuple, int] = {}
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        key = (p.grad.dtype, p.grad.device)
        groups = buckets.setdefault(key, [[]])
        if sizes.get(key, 0) >= BUCKET_BYTES:
            groups.append([])
            sizes[key] = 0
        groups[-1].append(p.grad)
        sizes[key] = sizes.get(key, 0) + p.grad.numel() * p.grad.element_size()
    for groups in buckets.values():
        for grads in groups:
            flat = torch.cat([g.reshape(-1) for g in grads])      # logical (NCHW) order, any memory layout
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            flat.div_(info.world)
            offset = 0
            for g in grads:
                n = g.numel()
                g.copy_(flat[offset:offset + n].view(g.shape))     # by logical index: keeps g's layout
                offset += n


def average_terms(terms: dict[str, float], info: DistInfo) -> dict[str, float]:
    """Loss terms averaged over the ranks (for the log: the global batch's loss); keys of rank 0's dict."""
    if info.world <= 1:
        return terms
    keys = sorted(terms)
    t = torch.tensor([terms[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return {k: float(v) / info.world for k, v in zip(keys, t.tolist())}


class ShardedPlan:
    """A batch plan whose batches are this rank's share (every world-th key) of the global batches."""

    def __init__(self, plan: Any, info: DistInfo) -> None:
        if plan.b % info.world:
            raise DimdeError(f"batch size {plan.b} must be a multiple of --nproc {info.world}")
        self.plan, self.info = plan, info
        self.steps_per_epoch = plan.steps_per_epoch

    def is_prior(self, step: int) -> bool:
        """As the global plan."""
        return self.plan.is_prior(step)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for keys in self.plan:
            yield keys[self.info.rank::self.info.world]

    def __len__(self) -> int:
        return len(self.plan)


def _free_port() -> int:
    """A free TCP port on this machine for the process group's rendezvous."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _entry(rank: int, fn: Callable[..., Any], world: int, port: int, args: tuple) -> None:
    """A spawned rank: set the torch.distributed environment, run fn(*args), leave the group."""
    os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    try:
        fn(*args)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def spawn(fn: Callable[..., Any], world: int, *args: Any) -> None:
    """Run fn(*args) in `world` new processes that form one process group (rank 0 writes)."""
    mp.spawn(_entry, args=(fn, world, _free_port(), args), nprocs=world, join=True)
