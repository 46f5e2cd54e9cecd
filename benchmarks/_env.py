"""Environment defaults of the benchmark scripts; import it before torch or numpy.

Two threads unless ``QUADTK_THREADS`` says otherwise, for Taichi, torch and the BLAS/OpenMP
pools alike. (Taichi's version check is turned off by importing quadtk.)
"""

import os

os.environ.setdefault("QUADTK_THREADS", "2")
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, os.environ["QUADTK_THREADS"])
