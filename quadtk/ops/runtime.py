"""The one place where Taichi is initialised (lazily, on the first kernel call).

Settings come from :func:`configure` or the environment:

- ``QUADTK_THREADS``: CPU threads for Taichi (and torch, through :func:`set_threads`); ``0`` or
  unset: all cores.
- ``QUADTK_FAST_MATH``: ``1`` to let Taichi use fast-math (default ``0``: IEEE semantics).
- ``QUADTK_CACHE``: folder of Taichi's offline kernel cache; default ``~/.cache/quadtk/taichi``.

Taichi runs one architecture per process, chosen when it starts: the process's device when one
was chosen (:func:`prefer`, which :func:`quadtk.parallel.select_device` calls for training,
evaluation, prediction and fitting), else the device of the first kernel call's arrays. The
architecture obtained is checked (``ti.gpu`` would fall back to the CPU silently). Once Taichi
runs, arrays on the other side are still accepted: Taichi 1.7 copies each array argument to the
architecture's memory for the launch and back afterwards (torch CUDA tensors to the host when it
runs on the CPU; host arrays to the GPU when it runs on CUDA), so a mismatch costs copies and
never fails. The slow direction — CUDA tensors computed on the CPU — is warned about once.
The CUDA backend runs on the first GPU the process can see (``cuda:0``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass
class _Settings:
    threads: int | None = None
    fast_math: bool | None = None
    cache_dir: str | None = None


_settings = _Settings()
_arch: str | None = None  # "cpu" or "cuda" once initialised
_preferred: str | None = None  # where Taichi starts (the process's device), when one was chosen
_ARCHS = ("cpu", "cuda")


def all_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def default_threads() -> int:
    """``QUADTK_THREADS`` (0 = all cores), or all cores when it is not set."""
    env = os.environ.get("QUADTK_THREADS")
    if env:
        try:
            n = int(env)
        except ValueError:
            n = -1
        if n < 0:
            raise ValueError(f"QUADTK_THREADS must be a whole number >= 0 (0 = all cores), got {env!r}")
        return n or all_cores()
    return all_cores()


def configure(threads: int | None = None, fast_math: bool | None = None, cache_dir: str | None = None) -> None:
    """Set Taichi options; must be called before the first kernel runs."""
    if _arch is not None:
        raise RuntimeError("Taichi is already initialised; call quadtk.ops.configure() before the first kernel")
    if threads is not None:
        _settings.threads = int(threads)
    if fast_math is not None:
        _settings.fast_math = bool(fast_math)
    if cache_dir is not None:
        _settings.cache_dir = str(cache_dir)


def set_threads(threads: int | None = None) -> int:
    """Use ``threads`` CPU threads in torch and Taichi; returns the number.

    ``None`` = :func:`default_threads` (``QUADTK_THREADS`` or all cores), ``0`` = all cores.
    Taichi takes the number when it starts (the first kernel call); once it runs, only torch's
    count changes.
    """
    import torch

    if threads is None:
        n = default_threads()
    elif threads < 0:
        raise ValueError(f"threads must be >= 0 (0 = all cores), got {threads}")
    else:
        n = threads or all_cores()
    torch.set_num_threads(n)
    if _arch is None:
        configure(threads=n)
    return n


def cache_dir() -> Path:
    d = _settings.cache_dir or os.environ.get("QUADTK_CACHE") or Path.home() / ".cache" / "quadtk" / "taichi"
    return Path(d)


def available() -> bool:
    """True when taichi can be imported."""
    try:
        import taichi  # noqa: F401
    except Exception:  # pragma: no cover - depends on the install
        return False
    return True


def initialized_arch() -> str | None:
    """``"cpu"`` or ``"cuda"``: where Taichi runs; ``None`` before it starts."""
    return _arch


def prefer(device_type: str) -> None:
    """Start Taichi on ``device_type`` ("cpu" or "cuda") when it starts, whatever the arrays of the
    first kernel call (the ray caster's host arrays, say); no effect once Taichi runs."""
    global _preferred
    if device_type not in _ARCHS:
        raise ValueError(f"Taichi runs on cpu or cuda, not {device_type!r}")
    _preferred = device_type


def ensure(device_type: str):
    """Start Taichi once (module docstring) for arrays on ``device_type`` ("cpu" or "cuda");
    returns the taichi module. Once it runs, arrays on the other device type are copied by
    Taichi for each launch (:func:`initialized_arch` says where kernels run)."""
    global _arch
    import taichi as ti

    if device_type not in _ARCHS:
        raise RuntimeError(f"the Taichi backend supports cpu and cuda tensors, not {device_type}")
    if _arch is not None:
        if _arch == "cpu" and device_type == "cuda":
            import warnings

            warnings.warn("Taichi runs on the CPU in this process, so CUDA tensors are copied to the host for each "
                          "kernel (slow); choose the device before the first kernel (quadtk.ops.runtime.prefer)",
                          RuntimeWarning, stacklevel=3)
        return ti
    device_type = _preferred or device_type
    fast = _settings.fast_math
    if fast is None:
        fast = os.environ.get("QUADTK_FAST_MATH", "0") not in ("0", "", "false", "off")
    threads = _settings.threads or default_threads()
    path = cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    kwargs = dict(
        default_fp=ti.f32,
        default_ip=ti.i32,
        fast_math=fast,
        offline_cache=True,
        offline_cache_file_path=str(path),
        log_level=ti.WARN,
    )
    if device_type == "cuda":
        ti.init(arch=ti.cuda, device_memory_GB=0.5, **kwargs)
    else:
        ti.init(arch=ti.cpu, cpu_max_num_threads=threads, **kwargs)
    got = ti.lang.impl.current_cfg().arch
    want = ti.cuda if device_type == "cuda" else ti.x64 if ti.lang.impl.current_cfg().arch == ti.x64 else ti.cpu
    if device_type == "cuda" and got != ti.cuda:
        raise RuntimeError(f"asked Taichi for CUDA but got {got}; is the CUDA driver visible?")
    if device_type == "cpu" and got not in (ti.x64, ti.arm64, want):
        raise RuntimeError(f"asked Taichi for the CPU but got {got}")
    _arch = device_type
    return ti
