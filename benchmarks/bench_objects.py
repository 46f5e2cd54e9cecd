"""Object benchmark: quadtk's fit against Marching-Primitives (MPS) on binary object grids.

    python3 -m venv /work/scratch/mps-venv && /work/scratch/mps-venv/bin/pip install numpy scipy scikit-image
    QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_objects --mps DIR --mps-python /work/scratch/mps-venv/bin/python

``DIR`` holds ``MPS.py`` of the Python port of Marching-Primitives (FisherYuuri/Marching-Primitives-Python,
with its ``utils.py``); it is not part of quadtk. Side by side, in one run, on each object of
``benchmarks/_objects.py`` (``--objects``; default the real meshes of :data:`~benchmarks._objects.MESHES`,
shipped in pybullet's data package: bunny, duck, kuka-link, gear; the procedural insect, nut, plane and
chair on request) on an ``--size``^3 grid (default 64, 0.5 m voxels, one class):

1. **MPS**: ``benchmarks/_mps_driver.py`` run by ``--mps-python`` in a subprocess (one BLAS
   thread: OMP/OPENBLAS/MKL_NUM_THREADS=1) calls ``mps()`` unmodified on the truncated SDF of the
   binary grid, built the way MPS's ``main.py`` builds its input (conventions in the driver's
   docstring); only the ``mps()`` call is timed. Its superquadrics are voxelised on the same grid
   with the inside-outside function: a voxel centre is inside a primitive when ``F <= 1``
   in its frame (rotation ``Rz Ry Rx`` of its Euler angles, as MPS's ``eul2rotm``), and the IoU
   against the object is taken.
2. **quadtk**: :func:`quadtk.fit.fit` on the same labels with ``P`` = the number of primitives MPS
   returned (``--p`` to force one; 8 when MPS did not run), at most ``--iters`` iterations, every
   other setting the ``FitConfig`` default but ``scale_max`` (``--scale-max``, 16 m); wall-clock
   seconds by ``time.perf_counter`` around the fit, ``QUADTK_THREADS`` threads (default 2), after one
   untimed warm-up fit that compiles the kernels. The thin-limbed object (``insect``) is also fitted
   at ``--insect-p`` (default 16). IoU of the predicted occupancy on the same voxels.

Without ``--mps``, or when ``DIR`` has no ``MPS.py``, MPS is skipped (said in the table and the
section) and only quadtk runs. Output: a table; the ``bench_objects`` section of ``BENCHMARKS.md``
(between ``<!-- bench_objects:start -->`` and ``<!-- bench_objects:end -->``) and the raw results
in ``benchmarks/results/bench_objects.json``, unless ``--no-write``; ``--mps-sdf`` picks MPS's SDF
of the binary grid (``faces``, the default, or ``centres``: ``_mps_driver.py``); with ``--picture PNG`` a
picture per object of the ground truth, MPS's and quadtk's voxels (Open3D offscreen renderer).
``--quick`` is a tiny run for the smoke test (24^3 grids, 4 iterations).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `quadtk fit` (cli/_common.py: fitter_process)
import benchmarks._env  # noqa: E402, F401  (thread and Taichi defaults, before torch)

import numpy as np  # noqa: E402

from quadtk.export.mesh import inside_outside  # noqa: E402
from quadtk.fit import FitConfig  # noqa: E402
from quadtk.io.atomic import atomic_path  # noqa: E402

from benchmarks._objects import MESHES, SHAPES, labels_of, named_objects  # noqa: E402
from benchmarks._report import (command_line, loadavg, machine, machine_line, markers, rich_table,  # noqa: E402
                                write_section)
from benchmarks.bench_fit import _f, _log, _md, run_fit  # noqa: E402

MARK_START, MARK_END = markers("bench_objects")
DRIVER = Path(__file__).resolve().parent / "_mps_driver.py"
FALLBACK_P = 8  # quadtk's budget where MPS did not run
MPS_THREADS = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
SDF_TEXT = {"faces": "to the voxel faces (a part one or two voxels thick is at -0.5 voxel; `--mps-sdf faces`)",
            "centres": "between voxel centres (-1 voxel in a part one or two voxels thick; `--mps-sdf centres`)"}


# ---------------------------------------------------------------------------------------------
# superquadrics as MPS writes them -> voxels
# ---------------------------------------------------------------------------------------------
def euler_zyx(angles) -> np.ndarray:
    """Rotation ``Rz(a0) Ry(a1) Rx(a2)`` of MPS's Euler angles (its ``eul2rotm``, ZYX intrinsic)."""
    a, b, c = (float(v) for v in angles)
    rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[math.cos(b), 0.0, math.sin(b)], [0.0, 1.0, 0.0], [-math.sin(b), 0.0, math.cos(b)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(c), -math.sin(c)], [0.0, math.sin(c), math.cos(c)]])
    return rz @ ry @ rx


def superquadric_voxels(rows, shape) -> np.ndarray:
    """Bool grid ``shape`` of the voxel centres (index + 0.5, voxel units) inside any superquadric of
    ``rows`` (each eps1, eps2, scale x3, Euler ZYX x3, translation x3, in voxel units, as MPS's rows):
    ``F(R^T (p - t)) <= 1`` with F the inside-outside function (:func:`quadtk.export.mesh.inside_outside`).
    Each primitive is tested on the voxels of the axis-aligned box around its rotated box ``|x_i| <= a_i``."""
    occ = np.zeros(tuple(shape), bool)
    top = np.asarray(shape) - 1
    for row in np.asarray(rows, dtype=np.float64).reshape(-1, 11):
        if not np.all(np.isfinite(row)):
            continue
        eps1, eps2, a, R, t = row[0], row[1], row[2:5], euler_zyx(row[5:8]), row[8:11]
        half = np.abs(R) @ a
        if np.any(t + half < 0.5) or np.any(t - half > top + 0.5):  # no voxel centre in its box
            continue
        lo = np.clip(np.floor(t - half - 0.5), 0, top).astype(int)
        hi = np.clip(np.ceil(t + half - 0.5), 0, top).astype(int)
        axes = [np.arange(lo[d], hi[d] + 1) + 0.5 for d in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        with np.errstate(all="ignore"):
            f = inside_outside((centres - t) @ R, a, eps1, eps2)
        occ[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1, lo[2]:hi[2] + 1] |= f <= 1.0
    return occ


def binary_iou(pred: np.ndarray, target: np.ndarray) -> float:
    union = int((pred | target).sum())
    return float((pred & target).sum()) / union if union else 1.0


# ---------------------------------------------------------------------------------------------
# MPS in its own interpreter
# ---------------------------------------------------------------------------------------------
def mps_status(mps_dir: Path | None) -> str | None:
    """``None`` when MPS can run from ``mps_dir``, else why it is skipped."""
    if mps_dir is None:
        return "MPS skipped: no --mps folder given"
    if not (mps_dir / "MPS.py").is_file():
        return f"MPS skipped: no MPS.py in {mps_dir}"
    return None


def check_mps_python(python: str) -> str | None:
    """``None`` when ``python`` is an interpreter that imports MPS's dependencies, else a one-line reason."""
    p = Path(python)
    if not p.is_file() or not os.access(p, os.X_OK):
        return f"--mps-python {python}: not an executable file"
    try:
        proc = subprocess.run([str(p), "-c", "import numpy, scipy.ndimage, scipy.optimize, skimage.measure"],
                              capture_output=True, text=True, timeout=120, env=_mps_env())
    except (OSError, subprocess.SubprocessError) as e:
        return f"--mps-python {python}: cannot run it ({e})"
    if proc.returncode:
        last = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return f"--mps-python {python} cannot import MPS's dependencies (numpy, scipy, scikit-image): {last}"
    return None


def _mps_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(MPS_THREADS)
    return env


def run_mps(occ: np.ndarray, mps_dir: Path, python: str, timeout: float, sdf: str = "faces") -> dict:
    """MPS on the bool grid ``occ`` through ``_mps_driver.py`` (``sdf``: its SDF mode): its JSON, or
    ``{"error": reason}``."""
    with tempfile.TemporaryDirectory(prefix="quadtk-mps-") as tmp:
        grid, out = Path(tmp) / "grid.npy", Path(tmp) / "out.json"
        np.save(grid, occ.astype(bool))
        try:
            proc = subprocess.run([python, str(DRIVER), str(mps_dir), str(grid), str(out), sdf], capture_output=True,
                                  text=True, timeout=timeout, env=_mps_env(), cwd=tmp)
        except subprocess.TimeoutExpired:
            return {"error": f"ran past {timeout:.0f} s"}
        if proc.returncode or not out.exists():
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            return {"error": f"exit {proc.returncode}: {last}"}
        res = json.loads(out.read_text())
    res["P"] = len(res["primitives"])
    return res


# ---------------------------------------------------------------------------------------------
# the benchmark
# ---------------------------------------------------------------------------------------------
def _fit_row(o: dict, P: int, args) -> dict:
    t = time.perf_counter()
    r = run_fit(o["labels"], o["grid"], "superquadric", "fit", P, args.iters, scale_max=args.scale_max)
    seconds = time.perf_counter() - t
    pred = r["prediction"].numpy()
    occ = (pred >= 1) & (pred <= 16)
    return {"object": o["name"], "P": P, "iou": binary_iou(occ, o["occ"]), "fit_iou": r["iou"], "seconds": seconds,
            "fit_seconds": r["seconds"], "iterations": r["iterations"], "stopped": r["stopped"],
            "hull_pairs": r["hull_pairs"], "prediction": occ}


def bench(args, console, objects: list[dict]) -> dict:
    skipped = mps_status(args.mps)
    out = {"size": args.size, "iters": args.iters, "scale_max": args.scale_max, "p": args.p, "mps_skipped": skipped,
           "mps_sdf": args.mps_sdf, "objects": [{k: o[k] for k in ("name", "what", "occupied")} for o in objects], "mps": {}, "rows": []}
    if skipped:
        _log(console, skipped)
    t = time.perf_counter()
    run_fit(objects[0]["labels"], objects[0]["grid"], "superquadric", "fit", 2, 2, scale_max=args.scale_max)
    out["warmup_s"] = time.perf_counter() - t
    _log(console, f"warm-up fit {out['warmup_s']:.1f} s")
    for o in objects:
        P = args.p
        if not skipped:
            m = run_mps(o["occ"], args.mps, args.mps_python, args.mps_timeout, args.mps_sdf)
            if "error" not in m:
                m["voxels"] = superquadric_voxels(m["primitives"], o["occ"].shape)
                m["iou"] = binary_iou(m["voxels"], o["occ"])
                _log(console, f"{o['name']:8s} MPS: P={m['P']} IoU {m['iou']:.3f} {m['seconds']:.1f} s")
                P = P or max(1, m["P"])
            else:
                _log(console, f"{o['name']:8s} MPS failed: {m['error']}")
            out["mps"][o["name"]] = m
        P = P or FALLBACK_P
        budgets = [P] + [p for p in args.insect_p if p != P and o["name"] == "insect"]
        for p in budgets:
            r = _fit_row(o, p, args)
            r["with_mps"] = p == budgets[0]
            out["rows"].append(r)
            _log(console, f"{o['name']:8s} quadtk: P={p} IoU {r['iou']:.3f} {r['seconds']:.1f} s, "
                          f"{r['iterations']} iters")
    return out


def _mps_cells(m: dict | None, skipped: str | None) -> list[str]:
    if skipped:
        return ["skipped", "—", "—", "—"]
    if m is None or "error" in m:
        return ["failed", "—", "—", "—"]
    return [str(m["P"]), _f(m["iou"]), _f(m["seconds"], 1), f"{m['regions']['accepted']} / {m['regions']['rejected']}"]


def table(res: dict) -> tuple[list[str], list[list[str]]]:
    hdr = ["object", "voxels", "MPS P", "MPS IoU", "MPS s", "MPS regions kept / rejected", "quadtk P", "quadtk IoU",
           "quadtk s", "quadtk iters"]
    occupied = {o["name"]: o["occupied"] for o in res["objects"]}
    rows = []
    for r in res["rows"]:
        mps = _mps_cells(res["mps"].get(r["object"]), res["mps_skipped"]) if r["with_mps"] else [""] * 4
        rows.append([r["object"], str(occupied[r["object"]]), *mps, str(r["P"]), _f(r["iou"]), _f(r["seconds"], 1),
                     str(r["iterations"])])
    return hdr, rows


def section(res: dict, T, meta: dict) -> str:
    n = res["size"]
    budget = (f"P = {res['p']} (`--p`)" if res["p"] else
              f"P = the number of primitives MPS returned (P = {FALLBACK_P} where MPS did not run)")
    L = [MARK_START, f"## Objects: quadtk vs Marching-Primitives (`benchmarks/bench_objects.py`, {meta['date']})", "",
         machine_line(meta["machine"]) + f" Load average after {meta['load_after']}; total run {meta['total_s'] / 60:.1f} min.",
         "",
         f"Threads: MPS 1 BLAS thread (OMP/OPENBLAS/MKL_NUM_THREADS=1, one process); quadtk "
         f"{meta['machine']['threads']} (`QUADTK_THREADS`, torch and Taichi).", "",
         f"Command: `{meta['command']}`", "",
         f"Settings: {n}³ binary grids (0.5 m voxels, one class) of the objects below (`benchmarks/_objects.py`: real "
         "meshes shipped in pybullet's data package, scaled so that their longest side spans n - 4 voxels and voxelised "
         "at the voxel centres by Open3D's ray-casting occupancy, three rays a point; or procedural shapes). "
         "MPS: the Python port of Marching-Primitives (FisherYuuri/Marching-Primitives-Python), `mps()` with its default "
         "parameters, run unmodified by `benchmarks/_mps_driver.py` on the truncated SDF of the binary grid (signed "
         f"Euclidean distance {SDF_TEXT[res['mps_sdf']]}, negative inside, on MPS's normalised grid [-1, 1]³ as its "
         "`main.py` reads it, truncation 1.2 voxels); MPS s = the `mps()` call alone; regions kept / rejected = the "
         "regions MPS accepted (one primitive each) and rejected. Its superquadrics are voxelised on the same "
         f"grid (a voxel centre is inside when the inside-outside function F <= 1). quadtk: `quadtk.fit.fit` with {budget}, "
         f"at most {res['iters']} "
         f"iterations, `scale_max` {res['scale_max']:g} m, the other settings the `FitConfig` default; quadtk s = "
         f"wall clock of the fit after an untimed warm-up ({res['warmup_s']:.0f} s). IoU = binary IoU of the "
         "occupied voxels against the object, both methods on the same voxels.", ""]
    for o in res["objects"]:
        L.append(f"- {o['name']}: {o['what']}; {o['occupied']} voxels.")
    L += [""] + _md(*T)
    if res["mps_skipped"]:
        L += ["", f"{res['mps_skipped']}."]
    errors = [f"{k}: {m['error']}" for k, m in res["mps"].items() if "error" in m]
    if errors:
        L += ["", "MPS failed on " + "; ".join(errors) + "."]
    L += ["", *meta.get("notes", []), MARK_END]
    return "\n".join(L).replace("\n\n\n", "\n\n")


def raw(res: dict, meta: dict) -> dict:
    """The JSON of the results: everything but the voxel grids."""
    mps = {k: {x: v for x, v in m.items() if x != "voxels"} for k, m in res["mps"].items()}
    rows = [{k: v for k, v in r.items() if k != "prediction"} for r in res["rows"]]
    return {"meta": meta, **{k: v for k, v in res.items() if k not in ("mps", "rows")}, "mps": mps, "rows": rows}


def picture(res: dict, objects: list[dict], path: Path, console) -> None:
    """One row per object: ground truth, MPS's voxels, quadtk's voxels (same viewpoint)."""
    from quadtk.export.mesh import voxel_mesh
    from quadtk.export.render import RenderError, compose_side_by_side, default_viewpoint, render_meshes, save_png

    strips = []
    try:
        for o in objects:
            grid = o["grid"]
            ijk = np.argwhere(o["occ"])  # frame the object: its voxels' box, one voxel around
            vs = np.asarray(grid.voxel_size)
            view = default_viewpoint((ijk.min(0) - 1) * vs, (ijk.max(0) + 2) * vs, aspect=4 / 3)
            m = res["mps"].get(o["name"], {})
            r = next(x for x in res["rows"] if x["object"] == o["name"] and x["with_mps"])
            sets = [(f"{o['name']}: ground truth", o["occ"])]
            if "voxels" in m:
                sets.append((f"MPS P={m['P']} IoU {m['iou']:.3f}", m["voxels"]))
            sets.append((f"quadtk P={r['P']} IoU {r['iou']:.3f}", r["prediction"]))
            images = [render_meshes([voxel_mesh(labels_of(v), grid)], 400, 300, view) for _, v in sets]
            strips.append(compose_side_by_side(images, [t for t, _ in sets]))
    except RenderError as e:
        _log(console, f"no picture: {e}")
        return
    w = max(s.shape[1] for s in strips)
    image = np.concatenate([np.pad(s, ((0, 8), (0, w - s.shape[1]), (0, 0)), constant_values=255) for s in strips])
    save_png(image, path, overwrite=True)
    _log(console, f"wrote {path}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=64, help="grid size n (n^3 voxels)")
    ap.add_argument("--objects", default=",".join(MESHES),
                    help=f"comma-separated objects: real meshes {', '.join(MESHES)} (the default), procedural {', '.join(SHAPES)}")
    ap.add_argument("--iters", type=int, default=None, help="quadtk iterations at most (default FitConfig's)")
    ap.add_argument("--p", type=int, default=None, help="quadtk's budget (default: MPS's primitive count)")
    ap.add_argument("--insect-p", default="16", help="also fit the thin-limbed object at these budgets (comma-separated)")
    ap.add_argument("--scale-max", type=float, default=16.0, help="quadtk's scale_max, metres")
    ap.add_argument("--mps", type=Path, default=None, help="folder holding MPS.py; MPS is skipped without it")
    ap.add_argument("--mps-python", default=sys.executable, help="interpreter with numpy, scipy and scikit-image")
    ap.add_argument("--mps-timeout", type=float, default=3600.0, help="seconds MPS may take per object")
    ap.add_argument("--mps-sdf", choices=("faces", "centres"), default="faces",
                    help="MPS's SDF of the binary grid: distance to the voxel faces (default) or between voxel centres")
    ap.add_argument("--quick", action="store_true", help="tiny run for the smoke test (24^3 grids, 4 iterations)")
    ap.add_argument("--no-write", action="store_true", help="do not write BENCHMARKS.md or the JSON")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "bench_objects.json")
    ap.add_argument("--picture", type=Path, default=None, help="also render the voxel sets to this PNG")
    ap.add_argument("--note", action="append", default=[], help="a line added to the section")
    args = ap.parse_args(argv)
    if args.quick:
        args.size = 24
        args.iters = min(args.iters or 4, 4)
    if args.iters is None:
        args.iters = FitConfig().optim.iters
    if args.size < 16:
        ap.error(f"--size must be at least 16, got {args.size}")
    if args.iters < 1 or (args.p is not None and args.p < 1) or args.mps_timeout <= 0:
        ap.error("--iters, --p and --mps-timeout must be positive")
    args.objects = [x.strip() for x in args.objects.split(",") if x.strip()]
    unknown = [x for x in args.objects if x not in SHAPES and x not in MESHES]
    if unknown or not args.objects:
        ap.error(f"--objects: unknown {', '.join(unknown) or '(none given)'}; choose from {', '.join([*MESHES, *SHAPES])}")
    try:
        args.insect_p = [int(p) for p in args.insect_p.split(",") if p.strip()]
    except ValueError:
        ap.error(f"--insect-p must be comma-separated integers, got {args.insect_p!r}")
    if any(p < 1 for p in args.insect_p):
        ap.error("--insect-p budgets must be positive")
    if mps_status(args.mps) is None:
        why = check_mps_python(args.mps_python)
        if why:
            ap.error(why)

    from rich.console import Console

    from quadtk.ops.runtime import set_threads

    console = Console(width=200)
    threads = set_threads(int(os.environ["QUADTK_THREADS"]))
    info = machine()
    info["threads"] = threads
    meta = {"machine": info, "date": _dt.datetime.now().strftime("%Y-%m-%d %H:%M"), "mps_threads": MPS_THREADS,
            "command": command_line("benchmarks.bench_objects", argv, threads), "notes": list(args.note)}
    console.print(f"[bold]bench_objects[/bold] on {info['model']} ({info['cores']} cores), quadtk {threads} threads, "
                  f"MPS 1 BLAS thread, load {info['load']}, {meta['date']}")
    t0 = time.perf_counter()
    objects = named_objects(args.size, args.objects)  # once: the fits and the picture share them
    res = bench(args, console, objects)
    meta.update(total_s=time.perf_counter() - t0, load_after=loadavg())
    T = table(res)
    console.print(rich_table(f"objects {args.size}³: MPS vs quadtk", *T))
    text = section(res, T, meta)
    if args.picture:
        picture(res, objects, args.picture, console)
    if not args.no_write:
        write_section(args.output, "bench_objects", text)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(args.json, overwrite=True) as tmp:
            tmp.write_text(json.dumps(raw(res, meta), indent=1))
        console.print(f"wrote the bench_objects section of {args.output} and {args.json}")
    return {"results": res, "table": T, "markdown": text, "meta": meta}


if __name__ == "__main__":
    main()
