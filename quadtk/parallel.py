"""This process's place under ``torchrun``: its rank, its share of a dataset and its device.

``torchrun`` sets ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` for every process; :func:`ranks`
is the one place that reads them. Dataset fitting (``quadtk fit FOLDER --shard i/n``) and
training share the work by rank: process ``i`` of ``n`` takes items ``i, i + n, i + 2n, ...``
(:func:`parse_shard`).

**One GPU per process, chosen before CUDA starts** (:func:`select_device`). Taichi's CUDA backend
runs on the first GPU its process can see and has no device argument, so each rank must *see*
only its own GPU: under torchrun (``WORLD_SIZE > 1``) ``CUDA_VISIBLE_DEVICES`` is narrowed to the
``LOCAL_RANK``-th visible GPU before anything starts CUDA — ``auto`` included, whose check for a
GPU (``torch.cuda.is_available()``) starts the CUDA driver and so comes after the narrowing;
the GPUs are counted beforehand through NVML (``torch.cuda.device_count()``), which leaves the
driver alone. Inside the process that GPU is then ``cuda:0`` for torch and Taichi.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

@dataclass(frozen=True)
class Ranks:
    """``rank`` of ``world_size`` processes, ``local_rank`` on its node (0 of 1 outside torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0


def ranks(env=None) -> Ranks:
    """torchrun's ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` from ``env`` (default ``os.environ``);
    a variable that is not set takes its value outside torchrun. Raises ``ValueError`` (one
    line) for a value that is not an integer."""
    env = os.environ if env is None else env
    values = []
    for key, default in (("RANK", 0), ("WORLD_SIZE", 1), ("LOCAL_RANK", 0)):
        text = env.get(key)
        try:
            values.append(default if text is None else int(text))
        except ValueError:
            raise ValueError(f"environment variable {key} must be an integer, got {text!r}") from None
    return Ranks(*values)


def parse_shard(text: str | None = None) -> tuple[int, int]:
    """``"i/n"`` → ``(i, n)`` with ``0 <= i < n``.

    Without ``text`` the shard comes from torchrun's environment, ``(RANK, WORLD_SIZE)``, or is
    ``(0, 1)`` (everything) outside torchrun. Raises ``ValueError`` (one line) for anything else.
    """
    if text is None:
        r = ranks()
        i, n = r.rank, r.world_size
        source = f"RANK={i} WORLD_SIZE={n}"
    else:
        try:
            i, n = (int(v) for v in text.split("/"))
        except ValueError:
            raise ValueError(f"shard must look like i/n (e.g. 0/4), got {text!r}") from None
        source = repr(text)
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard i/n needs 0 <= i < n, got {source}")
    return i, n


def select_device(device: str, env=None) -> str:
    """Resolve ``auto`` / ``cpu`` / ``cuda`` for this process (module docstring).

    Under torchrun, ``auto`` and ``cuda`` first narrow ``CUDA_VISIBLE_DEVICES`` in ``env``
    (default ``os.environ``) to this rank's GPU; then ``auto`` becomes ``cuda`` when a GPU is
    usable, else ``cpu``. Taichi will start on the result (:func:`quadtk.ops.runtime.prefer`).
    Returns ``"cpu"`` or ``"cuda"`` (the process's own GPU is then ``cuda:0``).
    """
    from .core.device import DEVICES, resolve_device

    env = os.environ if env is None else env
    if device not in DEVICES:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {device!r}")
    if device != "cpu":
        _narrow_to_local_gpu(env)
    device = resolve_device(device)  # after the narrowing: the check must not start CUDA before it
    from .ops import runtime

    runtime.prefer(device)
    return device


def _narrow_to_local_gpu(env) -> None:
    """Under torchrun, make the ``LOCAL_RANK``-th visible GPU the only one (once per process)."""
    import torch

    r = ranks(env)
    if r.world_size <= 1 or env.get("QUADTK_GPU_SELECTED") == "1":
        return
    if torch.cuda.is_initialized():
        raise RuntimeError("CUDA was initialised before the rank set-up; each rank must choose its GPU first")
    visible = env.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        ids = [v.strip() for v in visible.split(",") if v.strip()]
    else:
        ids = [str(i) for i in range(torch.cuda.device_count())]  # NVML: the driver is not started
    if not ids:
        return  # no GPU: auto becomes the CPU, cuda fails where it is first used
    if r.local_rank >= len(ids):
        raise ValueError(f"LOCAL_RANK {r.local_rank} but only {len(ids)} GPU(s) are visible ({','.join(ids)})")
    env["CUDA_VISIBLE_DEVICES"] = ids[r.local_rank]
    env["QUADTK_GPU_SELECTED"] = "1"
