"""Environment defaults of the benchmark scripts; import it before torch, numpy or Taichi.

Two threads unless ``QUADTK_THREADS`` says otherwise, for Taichi, torch and the BLAS/OpenMP
pools alike, and Taichi's version check off.
"""

import os

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("QUADTK_THREADS", "2")
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, os.environ["QUADTK_THREADS"])
