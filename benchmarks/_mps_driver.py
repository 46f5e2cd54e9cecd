"""Runs Marching-Primitives (MPS) on one binary voxel grid, for ``benchmarks/bench_objects.py``.

    MPS_PYTHON benchmarks/_mps_driver.py MPS_DIR GRID.npy OUT.json [faces|centres]

Run by an interpreter that has MPS's dependencies (numpy, scipy, scikit-image), not by quadtk's
(this file imports neither quadtk nor torch). It puts ``MPS_DIR`` on ``sys.path``, imports
``mps`` from ``MPS_DIR/MPS.py`` as it is, and builds its input the way MPS's example
``main.py`` does, on MPS's normalised grid (the ``*_normalized.csv`` examples: grid points
``linspace(-1, 1, n)`` per axis):

- ``voxelGrid``: ``size`` (n, n, n), ``range`` [-1, 1, -1, 1, -1, 1], ``x``/``y``/``z``
  linspaces, ``points`` (3, n^3) flattened in Fortran order (x fastest), ``interval``
  2 / (n - 1), ``truncation`` 1.2 x interval, ``disp_range``, ``visualizeArclength``;
- the SDF from the binary grid ``GRID.npy`` (bool, indexed [x, y, z], voxel i of axis x at
  grid point x[i]), negative inside as MPS expects (its regions are ``sdf <= threshold < 0``),
  from ``d_in`` / ``d_out``, the distance from a voxel centre to the nearest centre of the
  other kind (``scipy.ndimage.distance_transform_edt``, in voxels), times ``interval``:
  ``faces`` (default) ``0.5 - d_in`` inside and ``d_out - 0.5`` outside, the distance to the
  voxels' faces (a part one or two voxels thick is at -0.5 voxel); ``centres`` ``-d_in`` and
  ``d_out`` (-1 voxel there). Flattened in Fortran order like ``points``, then clipped to
  +-truncation.

Only the ``mps()`` call is timed (``time.perf_counter``); MPS's progress prints are kept (counts of
its accepted and rejected regions and the last lines go into the JSON) and written to stderr.
``OUT.json`` gets the primitives both as MPS returns them (rows eps1, eps2, scale x3, Euler
angles x3 (Z, Y, X: R = Rz Ry Rx, MPS's ``eul2rotm``), translation x3, normalised units) and in
voxel units of the benchmark's grid (voxel i's centre at i + 0.5: scales / interval,
translation 0.5 + (t + 1) / interval; exponents and angles unchanged), the seconds and the
library versions. One BLAS thread: the caller sets OMP/OPENBLAS/MKL_NUM_THREADS=1 (forced here too).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import contextlib  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

RANGE = (-1.0, 1.0)  # MPS's normalised grid, per axis


def voxel_grid(n: int) -> dict:
    """MPS's ``voxelGrid`` of an ``n^3`` grid on ``RANGE``, as its ``main.py`` builds it."""
    lo, hi = RANGE
    grid = {"size": np.ones(3, dtype=int) * n, "range": np.array([lo, hi, lo, hi, lo, hi])}
    grid["x"] = np.linspace(grid["range"][0], grid["range"][1], int(grid["size"][0]))
    grid["y"] = np.linspace(grid["range"][2], grid["range"][3], int(grid["size"][1]))
    grid["z"] = np.linspace(grid["range"][4], grid["range"][5], int(grid["size"][2]))
    x, y, z = np.meshgrid(grid["x"], grid["y"], grid["z"], indexing="ij")
    grid["points"] = np.stack((x, y, z), axis=3).reshape((-1, 3), order="F").T
    grid["interval"] = (grid["range"][1] - grid["range"][0]) / (grid["size"][0] - 1)
    grid["truncation"] = 1.2 * grid["interval"]
    grid["disp_range"] = [-np.inf, grid["truncation"]]
    grid["visualizeArclength"] = 0.01 * np.sqrt(grid["range"][1] - grid["range"][0])
    return grid


SDF_MODES = ("faces", "centres")


def signed_distance(occ: np.ndarray, interval: float, mode: str = "faces") -> np.ndarray:
    """SDF ``(X, Y, Z)`` of a bool grid at the voxel centres, negative inside (``mode``: module docstring)."""
    from scipy.ndimage import distance_transform_edt

    if mode not in SDF_MODES:
        raise ValueError(f"unknown SDF mode {mode!r}; use one of {', '.join(SDF_MODES)}")
    half = 0.5 if mode == "faces" else 0.0
    d_in = distance_transform_edt(occ)
    d_out = distance_transform_edt(~occ)
    return np.where(occ, half - d_in, d_out - half) * interval


def to_voxel_units(rows: np.ndarray, interval: float) -> np.ndarray:
    """MPS rows (normalised units) -> the same rows in voxel units of the benchmark's grid."""
    out = np.array(rows, dtype=np.float64).reshape(-1, 11)
    out[:, 2:5] /= interval
    out[:, 8:11] = 0.5 + (out[:, 8:11] - RANGE[0]) / interval
    return out


def run(mps_dir: str, grid_path: str, out_path: str, sdf_mode: str = "faces") -> dict:
    sys.path.insert(0, os.path.abspath(mps_dir))
    from MPS import mps  # noqa: PLC0415  (MPS.py of mps_dir, unmodified)

    occ = np.load(grid_path).astype(bool)
    n = occ.shape[0]
    if occ.ndim != 3 or occ.shape != (n, n, n):
        raise ValueError(f"the grid must be cubic (n, n, n), got {occ.shape}")
    grid = voxel_grid(n)
    sdf = signed_distance(occ, grid["interval"], sdf_mode).reshape(-1, order="F")
    sdf = np.clip(sdf, -grid["truncation"], grid["truncation"])
    log = io.StringIO()
    try:
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(log):
            x = mps(sdf, grid)
        seconds = time.perf_counter() - t0
    finally:
        sys.stderr.write(log.getvalue())
    lines = log.getvalue().splitlines()
    rows = np.array(x, dtype=np.float64).reshape(-1, 11)
    import scipy
    import skimage

    res = {
        "seconds": seconds,
        "primitives": to_voxel_units(rows, grid["interval"]).tolist(),
        "primitives_mps": rows.tolist(),
        "regions": {"accepted": sum("ACCEPTED" in ln for ln in lines), "rejected": sum("REJECTED" in ln for ln in lines),
                    "rounds": sum(ln.startswith("Number of regions") for ln in lines)},
        "log_tail": lines[-12:],
        "sdf": sdf_mode,
        "grid": {"size": n, "range": list(RANGE), "interval": grid["interval"], "truncation": grid["truncation"]},
        "versions": {"python": sys.version.split()[0], "numpy": np.__version__, "scipy": scipy.__version__,
                     "scikit-image": skimage.__version__},
        "threads": {v: os.environ[v] for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
    }
    with open(out_path, "w") as fh:
        json.dump(res, fh)
    return res


if __name__ == "__main__":
    if len(sys.argv) not in (4, 5):
        sys.exit("usage: _mps_driver.py MPS_DIR GRID.npy OUT.json [faces|centres]")
    run(*sys.argv[1:])
