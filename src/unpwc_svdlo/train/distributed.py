"""Process-group setup for ``torchrun`` (DistributedDataParallel) and the single-process case.

``torchrun`` sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; with
WORLD_SIZE > 1 the process group is initialised here: NCCL on CUDA, gloo on the CPU. Each
process trains on ``cuda:LOCAL_RANK`` (or the CPU).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from unpwc_svdlo.cpu_memory import retain_by_default
from unpwc_svdlo.loading import resolve_device as _resolve

__all__ = ["DistInfo", "resolve_device", "setup_distributed", "teardown_distributed"]


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owns_group: bool = False  # initialised here, so destroyed here

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def resolve_device(device: str | torch.device, local_rank: int = 0) -> torch.device:
    """:func:`unpwc_svdlo.loading.resolve_device`, with a bare "cuda" meaning
    ``cuda:LOCAL_RANK``."""
    dev = _resolve(device, what="train")
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", local_rank)
    return dev


def setup_distributed(device: str | torch.device = "auto") -> tuple[DistInfo, torch.device]:
    """Join the process group ``torchrun`` describes (if any) and pick this process's
    device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    info = DistInfo(rank=rank, world=world, local_rank=local)
    dev = resolve_device(device, local)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    else:
        retain_by_default()
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
        info.owns_group = True
    elif world > 1:
        info.rank, info.world = dist.get_rank(), dist.get_world_size()
    return info, dev


def teardown_distributed(info: DistInfo) -> None:
    if info.owns_group and dist.is_initialized():
        dist.destroy_process_group()
