"""Multi-process training under torchrun: DistributedDataParallel, gloo on CPU, nccl on GPU.

`torchrun --nproc_per_node N -m neuroloc_ros.cli train ...` sets RANK, WORLD_SIZE and LOCAL_RANK;
without them training runs in one process. Gradients are averaged by DDP; the buffers that each
rank updates from its own batch (the Hebbian storage and the BatchNorm running statistics) are
averaged across ranks after every optimiser step, so they stay identical everywhere and reflect
every rank's data (DDP's rank-0 buffer broadcast is turned off for that reason).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model import NeuroLocNet


@dataclass(frozen=True)
class DistContext:
    """The place of this process in the run; world_size 1 when not launched by torchrun."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """Rank 0 validates, writes checkpoints and shows progress."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """Whether a process group is in use."""
        return self.world_size > 1


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """'auto' -> cuda:LOCAL_RANK when a GPU is present, else cpu; other names as given."""
    if name == "auto":
        name = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    elif name == "cuda":
        name = f"cuda:{local_rank}"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise NeuroLocError(f"train config: device {name!r} is not a torch device") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise NeuroLocError(f"train config: device {name!r} asked for, but no CUDA GPU is available")
    return device


def setup(device: str) -> DistContext:
    """Join the torchrun process group if there is one and pick this rank's device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    resolved = resolve_device(device, local_rank)
    if world > 1 and not dist.is_initialized():
        if resolved.type == "cuda":
            torch.cuda.set_device(resolved)
        dist.init_process_group("nccl" if resolved.type == "cuda" else "gloo")
    return DistContext(rank, world, local_rank, resolved)


def teardown(ctx: DistContext) -> None:
    """Leave the process group."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def wrap(module: nn.Module, ctx: DistContext) -> nn.Module:
    """DDP around `module` when distributed (buffers not broadcast: see average_buffers)."""
    if not ctx.distributed:
        return module
    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids, broadcast_buffers=False)


def average_buffers(model: NeuroLocNet, ctx: DistContext) -> None:
    """Average the floating-point buffers (Hebbian storage, BatchNorm statistics) across ranks.

    Call after each optimiser step; the storage is a new tensor after every training forward,
    so the buffers are fetched anew each time.
    """
    if not ctx.distributed:
        return
    for buffer in model.buffers():
        if buffer.is_floating_point():
            dist.all_reduce(buffer)
            buffer.div_(ctx.world_size)


def barrier(ctx: DistContext) -> None:
    """Wait for every rank."""
    if ctx.distributed:
        dist.barrier()
