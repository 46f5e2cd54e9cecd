"""Data-parallel set-up from ``torchrun``'s environment (one process per GPU, or several on a CPU).

``torchrun`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` (and ``MASTER_ADDR`` / ``MASTER_PORT``)
for every process; the same command works on one node or many (``torchrun --nnodes N
--nproc-per-node G --rdzv-backend c10d --rdzv-endpoint HOST:PORT -m quadtk_cli train ...``).

**One GPU per process, chosen before CUDA starts.** Taichi's CUDA backend runs on the first GPU
its process can see and has no device argument, so each rank must *see* only its own GPU:
:func:`select_device` narrows ``CUDA_VISIBLE_DEVICES`` to the ``LOCAL_RANK``-th visible GPU
before torch or Taichi touch CUDA; inside the process that GPU is then ``cuda:0`` for both.
It refuses to run once CUDA is initialised (the narrowing would come too late).

Process groups use NCCL on GPUs and gloo on CPUs; ranks hold the same parameters (DDP broadcasts
rank 0's at the start and averages gradients), rank 0 alone writes checkpoints and logs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from ..core.device import resolve_device


@dataclass(frozen=True)
class Dist:
    """This process's place: ``rank`` of ``world_size``, ``local_rank`` on its node, and its device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _env_int(env, key: str, default: int) -> int:
    try:
        return int(env.get(key, default))
    except ValueError:
        raise ValueError(f"environment variable {key} must be an integer, got {env.get(key)!r}") from None


def select_device(device: str, env=None) -> str:
    """Resolve ``auto`` / ``cpu`` / ``cuda`` for this process; for CUDA under torchrun, narrow
    ``CUDA_VISIBLE_DEVICES`` in ``env`` (default ``os.environ``) to this rank's GPU.

    Returns ``"cpu"`` or ``"cuda"`` (the process's own GPU is then ``cuda:0``); raises
    ``ValueError`` for ``cuda`` without a GPU (:func:`quadtk.core.device.resolve_device`).
    """
    env = os.environ if env is None else env
    world = _env_int(env, "WORLD_SIZE", 1)
    local = _env_int(env, "LOCAL_RANK", 0)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu or cuda, got {device!r}")
    if device == "cuda" and world > 1 and env.get("QUADTK_GPU_SELECTED") != "1":
        if torch.cuda.is_initialized():
            raise RuntimeError("CUDA was initialised before the rank set-up; each rank must choose its GPU first")
        visible = env.get("CUDA_VISIBLE_DEVICES")
        ids = [v.strip() for v in visible.split(",") if v.strip()] if visible else None
        if ids is None:
            ids = [str(i) for i in range(max(1, torch.cuda.device_count()))]
        if local >= len(ids):
            raise ValueError(f"LOCAL_RANK {local} but only {len(ids)} GPU(s) are visible ({','.join(ids)})")
        env["CUDA_VISIBLE_DEVICES"] = ids[local]
        env["QUADTK_GPU_SELECTED"] = "1"
    return resolve_device(device)  # after the narrowing: the check must not start CUDA before it


def setup(device: str = "auto") -> Dist:
    """Choose the device (:func:`select_device`) and, under torchrun, join the process group."""
    device = select_device(device)
    world = _env_int(os.environ, "WORLD_SIZE", 1)
    rank = _env_int(os.environ, "RANK", 0)
    local = _env_int(os.environ, "LOCAL_RANK", 0)
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    return Dist(rank=rank, world_size=world, local_rank=local, device=device)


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
