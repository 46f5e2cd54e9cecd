"""Process memory: keep freed memory for the next allocation instead of handing it back.

glibc's ``malloc`` serves every request above its mmap threshold (at most 32 MiB) with a fresh
mapping and unmaps it on ``free``. A fit or a training step allocates the same large tensors
every iteration (a 0.2 m grid's gathers and gradients are 5-90 MB each), so each one is
page-faulted in again, a page at a time: on the 2-core development machine a product of two
``(1.2 M, 17)`` float32 arrays took 107 ms into a fresh tensor and 16 ms into reused memory,
and a fit iteration on the 0.2 m grid 1.63 s against 1.29 s (docs/design.md §6.5).

:func:`reuse_freed_memory` tells glibc (``mallopt``) to serve large requests from its heap too
(``M_MMAP_MAX = 0``) and to keep up to 1 GiB of freed memory at the heap's top
(``M_TRIM_THRESHOLD``), so freed blocks are reused. Every ``quadtk`` command calls it first
(``cli/main.py``); the benchmarks and the tests do the same. A Python program using the library
can call it once at start. It changes no result, only where memory comes from.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_MAX = -4
_KEEP = 1 << 30  # freed memory kept at the heap's top, bytes
_ENV = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_")
_applied: bool | None = None


def reuse_freed_memory() -> bool:
    """Make glibc's malloc reuse freed large blocks (see the module docstring).

    Returns True when the setting is in force: on Linux with glibc, unless the environment
    already tunes malloc (``MALLOC_MMAP_MAX_``, ``MALLOC_TRIM_THRESHOLD_`` or
    ``MALLOC_MMAP_THRESHOLD_``: the user's choice stands) or ``QUADTK_REUSE_MEMORY=0``. Calling
    it again does nothing more.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if not sys.platform.startswith("linux") or os.environ.get("QUADTK_REUSE_MEMORY", "1").strip() == "0":
        return False
    if any(v in os.environ for v in _ENV):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _KEEP))
    return _applied
