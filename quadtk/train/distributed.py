"""Data-parallel set-up from ``torchrun``'s environment (one process per GPU, or several on a CPU).

``torchrun`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` (and ``MASTER_ADDR`` / ``MASTER_PORT``)
for every process (read by :func:`quadtk.parallel.ranks`); the same command works on one node or
many (``torchrun --nnodes N --nproc-per-node G --rdzv-backend c10d --rdzv-endpoint HOST:PORT -m
quadtk_cli train ...``).

**One GPU per process, chosen before CUDA starts**: :func:`select_device`
(:func:`quadtk.parallel.select_device`) narrows ``CUDA_VISIBLE_DEVICES`` to the rank's GPU and
only then resolves ``auto``; inside the process that GPU is ``cuda:0`` for torch and Taichi.

Process groups use NCCL on GPUs and gloo on CPUs; ranks hold the same parameters (DDP broadcasts
rank 0's at the start and averages gradients), rank 0 alone writes checkpoints and logs. While
rank 0 prepares the data (generating the synthetic dataset can take many minutes) the others
wait in :func:`wait_for_main`, a barrier of a gloo group with a timeout of
:data:`DATA_WAIT`, so the NCCL group keeps its default timeout for the training collectives.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import timedelta

import torch

from ..parallel import ranks, select_device

__all__ = ["DATA_WAIT", "Dist", "all_reduce_sum", "parameter_checksum", "ranks_agree", "select_device", "setup",
           "teardown", "wait_for_main"]

#: How long the other ranks wait for rank 0 to prepare the data.
DATA_WAIT = timedelta(hours=2)


@dataclass(frozen=True)
class Dist:
    """This process's place: ``rank`` of ``world_size``, ``local_rank`` on its node, and its device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"
    wait_group: object = field(default=None, compare=False, repr=False)  # gloo group of wait_for_main

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup(device: str = "auto") -> Dist:
    """Choose the device (:func:`select_device`) and, under torchrun, join the process group."""
    device = select_device(device)
    r = ranks()
    group = None
    if r.world_size > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
        group = dist.new_group(backend="gloo", timeout=DATA_WAIT)
    return Dist(rank=r.rank, world_size=r.world_size, local_rank=r.local_rank, device=device, wait_group=group)


def wait_for_main(d: Dist) -> None:
    """Every rank waits here until all have arrived — the others for rank 0 to prepare the data —
    for up to :data:`DATA_WAIT` (nothing in one process)."""
    if d.enabled:
        import torch.distributed as dist

        dist.barrier(group=d.wait_group)


def teardown(d: Dist) -> None:
    if d.enabled:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def all_reduce_sum(t: torch.Tensor, d: Dist) -> torch.Tensor:
    """Sum of ``t`` over the ranks (``t`` itself in one process)."""
    if not d.enabled:
        return t
    import torch.distributed as dist

    t = t.clone()
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def parameter_checksum(model: torch.nn.Module) -> float:
    """A float64 sum over every parameter (equal on every rank when their parameters are)."""
    with torch.no_grad():
        return float(sum(p.double().sum() + (p.double() ** 2).sum() for p in model.parameters()))


def ranks_agree(value: float, d: Dist) -> bool:
    """Whether every rank holds the same ``value`` (True in one process)."""
    if not d.enabled:
        return True
    import torch.distributed as dist

    t = torch.tensor([value], dtype=torch.float64, device="cuda" if d.device == "cuda" else "cpu")
    out = [torch.zeros_like(t) for _ in range(d.world_size)]
    dist.all_gather(out, t)
    return all(float(o) == value for o in out)
