"""Benchmark of mesh export (``quadtk export``): superquadric scenes and voxel grids to .ply / .glb.

    TI_SKIP_VERSION_CHECK=ON QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_export [--repeats 3]

Measures, median of ``--repeats`` runs each (after one untimed warm-up that fills the
per-resolution sample tables):

- 6400 superquadrics (``random_superquadrics(6400, GridSpec.surroundocc(), seed=0)``, every
  primitive kept: ``min_opacity=0``) at the default resolution (24 segments around, 12 pole to
  pole: 266 vertices, 528 triangles each): building the scene mesh (``scene_mesh``), writing it
  (``write_mesh``) as .ply and .glb, and ``export_file`` end to end from a primitives file
  (``.safetensors``: load + mesh + write, what `quadtk export` runs) to .ply and .glb; also the
  per-primitive .glb (one glTF node per primitive). Target: <= 5 s per export.
- the voxel mesh of the built-in default scene (``quadtk.data.default_scene()``, SurroundOcc grid
  200x200x16): ``voxel_mesh`` and ``export_file`` from its SurroundOcc ``.npy`` to .ply and .glb.

Threads: ``QUADTK_THREADS`` (default 2) for torch and the BLAS/OpenMP pools (meshing is numpy).
The results go between ``<!-- bench_export:start -->`` and ``<!-- bench_export:end -->`` in
``BENCHMARKS.md`` (re-read right before writing; the rest of the file is kept), unless ``--no-write``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import benchmarks._env  # noqa: E402, F401  (thread and Taichi defaults, before torch)

import torch  # noqa: E402

from quadtk.core import GridSpec  # noqa: E402
from quadtk.core.random import random_superquadrics  # noqa: E402
from quadtk.export import mesh as M  # noqa: E402
from quadtk.export import writers as W  # noqa: E402
from quadtk.io import OccupancyGrid, save_grid, save_primitives  # noqa: E402
from quadtk.io.atomic import atomic_path  # noqa: E402

from benchmarks._report import cpu_model, loadavg, markers, write_section  # noqa: E402

MARK_START, MARK_END = markers("bench_export")
TARGET_S = 5.0


def _median_time(fn, repeats: int) -> tuple[float, float, object]:
    """(median s, min s, last result) of ``repeats`` calls of ``fn()``."""
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), min(times), out


def bench_superquadrics(tmp: Path, primitives: int, repeats: int, resolution: int = M.DEFAULT_RESOLUTION) -> list[tuple]:
    grid = GridSpec.surroundocc()
    sq = random_superquadrics(primitives, grid, seed=0)
    src = save_primitives(tmp / "prims.safetensors", sq, grid)
    M.scene_mesh(sq, resolution=resolution, min_opacity=0.0)  # warm-up: sample tables ...
    for fmt in ("ply", "glb"):  # ... and Open3D's import (slow on first use)
        W.write_mesh(M.superquadric_mesh(), tmp / f"warm.{fmt}", overwrite=True)
    rows = []
    t, tmin, mesh = _median_time(lambda: M.scene_mesh(sq, resolution=resolution, min_opacity=0.0), repeats)
    what = f"{primitives} superquadrics, resolution {resolution}"
    rows.append((f"{what}: `scene_mesh` ({mesh.num_vertices:,} vertices, {mesh.num_triangles:,} triangles)", t, tmin, None))
    for fmt in ("ply", "glb"):
        out = tmp / f"scene.{fmt}"
        t, tmin, _ = _median_time(lambda: W.write_mesh(mesh, out, overwrite=True), repeats)
        rows.append((f"... `write_mesh` .{fmt}", t, tmin, out.stat().st_size))
    for fmt in ("ply", "glb"):
        out = tmp / f"export.{fmt}"
        t, tmin, _ = _median_time(
            lambda: W.export_file(src, out, min_opacity=0.0, resolution=resolution, overwrite=True), repeats)
        rows.append((f"**`export_file` .safetensors -> .{fmt}** (load + mesh + write; target <= {TARGET_S:.0f} s)",
                     t, tmin, out.stat().st_size))
    out = tmp / "per.glb"
    t, tmin, _ = _median_time(
        lambda: W.export_file(src, out, per_primitive=True, min_opacity=0.0, resolution=resolution, overwrite=True),
        repeats)
    rows.append((f"`export_file` .safetensors -> .glb, `--per-primitive` ({primitives} nodes)", t, tmin, out.stat().st_size))
    return rows


def bench_voxels(tmp: Path, repeats: int) -> list[tuple]:
    from quadtk.data import default_scene

    labels, grid = default_scene()
    src = save_grid(tmp / "gt.npy", OccupancyGrid(labels=labels, grid=grid, format="surroundocc"))
    rows = []
    t, tmin, vm = _median_time(lambda: M.voxel_mesh(labels, grid), repeats)
    rows.append((f"default scene ({int((labels < 17).sum()):,} occupied voxels): `voxel_mesh` "
                 f"({vm.num_vertices:,} vertices, {vm.num_triangles:,} triangles)", t, tmin, None))
    for fmt in ("ply", "glb"):
        out = tmp / f"gt.{fmt}"
        t, tmin, _ = _median_time(lambda: W.export_file(src, out, overwrite=True), repeats)
        rows.append((f"... `export_file` SurroundOcc .npy -> .{fmt}", t, tmin, out.stat().st_size))
    return rows


def section(rows: list[tuple], threads: int, repeats: int, load_before: str, load_after: str) -> str:
    lines = [
        MARK_START,
        "## Mesh export (`quadtk export`, `benchmarks/bench_export.py`)",
        "",
        f"Machine: {cpu_model()} ({platform.machine()}), {os.cpu_count()} cores visible, shared with other "
        f"jobs (load average {load_before} before, {load_after} after); {threads} threads (torch, BLAS); "
        f"Python {platform.python_version()}, numpy meshing, writers of `quadtk.export.writers`. "
        f"Median and min of {repeats} run(s) after a warm-up; file sizes as written.",
        "",
        "| what | median | min | file |",
        "|---|---|---|---|",
    ]
    for what, t, tmin, size in rows:
        size_s = "" if size is None else f"{size / 2**20:.1f} MiB"
        lines.append(f"| {what} | {t:.2f} s | {tmin:.2f} s | {size_s} |")
    lines += ["", "Command: `TI_SKIP_VERSION_CHECK=ON QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_export`.",
              MARK_END]
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--primitives", type=int, default=6400, help="superquadrics in the exported scene")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per row (median and min reported)")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    args = ap.parse_args(argv)
    threads = int(os.environ["QUADTK_THREADS"])
    torch.set_num_threads(threads)
    load_before = loadavg()
    with tempfile.TemporaryDirectory(prefix="quadtk-bench-export-") as tmp:
        rows = bench_superquadrics(Path(tmp), args.primitives, args.repeats)
        rows += bench_voxels(Path(tmp), args.repeats)
    load_after = loadavg()
    text = section(rows, threads, args.repeats, load_before, load_after)
    print(text)
    if not args.no_write:
        write_section(args.output, "bench_export", text)
        print(f"wrote the bench_export section of {args.output}")
    return {"rows": rows, "markdown": text}


if __name__ == "__main__":
    main()
