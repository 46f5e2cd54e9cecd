"""Environment defaults of the benchmark scripts; import it before torch or numpy.

Two threads unless ``QUADTK_THREADS`` says otherwise, for Taichi, torch and the BLAS/OpenMP
pools alike. (Taichi's version check is turned off by importing quadtk.) Freed memory is reused
as in every ``quadtk`` command (:func:`quadtk.memory.reuse_freed_memory`).
"""

import os

os.environ.setdefault("QUADTK_THREADS", "2")
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, os.environ["QUADTK_THREADS"])

from quadtk.memory import reuse_freed_memory  # noqa: E402  (after the thread settings: it imports torch)

reuse_freed_memory()
