"""Data-parallel training under `torchrun`: which process this is, and the few collectives the
trainer needs.

The trainer averages gradients itself (one flat all-reduce per bucket after `backward`) rather
than wrapping the model in DistributedDataParallel: the training loss is `model.loss(...)`, not
`forward`, which DDP's hooks would not see, and an explicit average leaves every rank with the
same gradient, hence the same AdamW step and the same EMA weights, with no extra machinery.
Nothing here runs unless torchrun's variables (RANK, WORLD_SIZE, LOCAL_RANK) say so.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch
import torch.distributed as dist
from sgdapp.policy.errors import PolicyError

BUCKET_ELEMENTS = 1 << 23
"""Gradients are averaged in flat buckets of up to this many values (32 MiB of float32): one
collective per bucket instead of one per tensor, without a second copy of a 255M model."""


@dataclass(frozen=True)
class World:
    """This process's place in a data-parallel job."""

    rank: int
    size: int
    local_rank: int = 0
    local_size: int = 1

    @property
    def is_main(self) -> bool:
        """Rank 0 alone writes checkpoints and prints progress."""
        return self.rank == 0


def world_from_env(env: dict[str, str] | None = None) -> World | None:
    """The job torchrun describes in the environment; None for a plain (or one-process) run, so
    that path stays exactly the single-process trainer."""
    env = dict(os.environ) if env is None else env
    size = int(env.get("WORLD_SIZE", "1"))
    if size <= 1:
        return None
    rank = int(env["RANK"])
    local_rank = int(env.get("LOCAL_RANK", "0"))
    local_size = int(env.get("LOCAL_WORLD_SIZE", str(size)))
    return World(rank, size, local_rank, local_size)


def rank_device(device: torch.device, world: World | None) -> torch.device:
    """One GPU per process on a node: rank r of the node takes `cuda:LOCAL_RANK`."""
    if world is None or device.type != "cuda":
        return device
    return torch.device("cuda", world.local_rank)


def start(world: World, device: torch.device) -> None:
    """Join the process group: NCCL between GPUs, gloo between CPU processes."""
    if dist.is_initialized():
        return
    if device.type == "cuda":
        if world.local_rank >= torch.cuda.device_count():
            raise PolicyError(
                f"rank {world.rank} is local process {world.local_rank} but this node has "
                f"{torch.cuda.device_count()} GPU(s): start at most one process per GPU (--nproc-per-node)"
            )
        torch.cuda.set_device(rank_device(device, world))
        dist.init_process_group("nccl", rank=world.rank, world_size=world.size)
    else:
        dist.init_process_group("gloo", rank=world.rank, world_size=world.size)


def stop() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


def _buckets(tensors: Sequence[torch.Tensor]) -> Iterable[list[torch.Tensor]]:
    bucket: list[torch.Tensor] = []
    size = 0
    for t in tensors:
        if bucket and size + t.numel() > BUCKET_ELEMENTS:
            yield bucket
            bucket, size = [], 0
        bucket.append(t)
        size += t.numel()
    if bucket:
        yield bucket


def average_(tensors: Sequence[torch.Tensor], world: World) -> None:
    """Replace each tensor, in place, by its mean over the ranks (all ranks pass the same list)."""
    for bucket in _buckets(tensors):
        flat = torch.cat([t.reshape(-1) for t in bucket])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat /= world.size
        offset = 0
        for t in bucket:
            n = t.numel()
            t.copy_(flat[offset : offset + n].view_as(t))
            offset += n


def broadcast_(tensors: Iterable[torch.Tensor]) -> None:
    """Rank 0's values everywhere: the ranks start from one set of weights even where
    initialisation is not bit-reproducible across devices."""
    with torch.no_grad():  # an in-place copy into the weights, not part of any graph
        for t in tensors:
            dist.broadcast(t, src=0)


def gather_bytes(state: torch.Tensor, world: World) -> list[torch.Tensor]:
    """Every rank's copy of a same-sized uint8 tensor (a generator's state), in rank order; on
    NCCL the exchange goes through the GPU, and the result comes back to the CPU."""
    device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else state.device
    mine = state.to(device)
    parts = [torch.empty_like(mine) for _ in range(world.size)]
    dist.all_gather(parts, mine)
    return [p.cpu() for p in parts]
