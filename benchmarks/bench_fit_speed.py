"""Fit speed on the full grid, before and after, in one run; memory and start-up.

    QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_fit_speed --baseline c9472da

1. **Full-grid fits** of the driving scenes ``generate_scene(seed)`` on the SurroundOcc grid
   (200x200x16; seed 0 is the built-in default scene) with ``--p`` primitives (default 400 and
   1600), every ``FitConfig`` default: IoU, mIoU, wall-clock seconds of the ``fit()`` call (the whole fit:
   initialisation, iterations, final evaluation), iterations and why it stopped. With
   ``--baseline REV`` the same fits run first with the code of git revision REV (checked out
   in a temporary worktree, same interpreter and libraries), so the two columns come from the
   same machine in the same run. Each code version fits in a fresh process that first compiles
   its kernels on a small untimed fit.
2. **``primitives = "auto"``** on ``--auto-seeds`` (default seed 0): the P it chose, its quality
   and its time.
3. **A fine grid** (``--fine``): ``generate_scene(0)`` on a grid of our own at 0.2 m, 500 x 500 x 40
   (10 M voxels, the SurroundOcc grid's extent and height), P = ``--fine-p`` (default 1600), every
   ``FitConfig`` default, in a fresh process (after the same untimed compile fit): fit seconds,
   IoU, mIoU, iterations and the process's peak RSS — with ``--baseline``, the baseline's first.
   Minutes per fit: off by default.
4. **Memory and start-up** (current code, a fresh process each): resident memory after
   ``import quadtk``; which heavy libraries a fit and an export load; peak RSS
   (``ru_maxrss``, runtime included) of a fit at P = ``--rss-p`` (default 12800,
   ``--rss-iters`` iterations).

The section goes between ``<!-- bench_fit_speed:start -->`` and ``<!-- bench_fit_speed:end -->`` of
BENCHMARKS.md; the raw figures to ``benchmarks/results/bench_fit_speed.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `quadtk fit` (cli/_common.py: fitter_process)
import benchmarks._env  # noqa: E402,F401
from benchmarks._report import command_line, machine, machine_line, markers, rich_table, write_section  # noqa: E402

HEAVY = ("taichi", "open3d", "torchvision", "tensorboard", "matplotlib", "PIL")

# Runs in a fresh interpreter with the code under test first on sys.path; uses only the API
# that the baseline revisions have too. argv[1]: the task as JSON; prints one JSON line.
WORKER = r"""
import json, os, resource, sys, time
task = json.loads(sys.argv[1])
sys.path.insert(0, task["root"])
t0 = time.perf_counter()
import quadtk
out = {"quadtk": quadtk.__file__, "import_s": time.perf_counter() - t0,
       "import_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
kind = task["kind"]
heavy = lambda: sorted(m for m in task["heavy"] if m in sys.modules)
out["after_import"] = heavy()
if kind == "import":
    print(json.dumps(out)); sys.exit(0)
try:  # what every quadtk command does first, in the versions that have it
    from quadtk.memory import reuse_freed_memory
    out["reuse_memory"] = reuse_freed_memory()
except ImportError:
    out["reuse_memory"] = False
from quadtk.ops.runtime import set_threads
set_threads(int(os.environ["QUADTK_THREADS"]))
from quadtk.core.grid import GridSpec
from quadtk.data.scenes import generate_scene
from quadtk.fit import FitConfig, fit
grid = GridSpec.surroundocc()
if task.get("crop"):
    grid = grid.crop(*task["crop"])
opt = {"iters": task["iters"]} if task.get("iters") else {}
if kind == "export":
    from quadtk.export import primitive_meshes
    from quadtk import Superquadrics
    sq = Superquadrics.create([[0.0, 0.0, 0.0]], [[1.0, 0.5, 0.5]], semantics=[4])
    primitive_meshes(sq)
    out["after_job"] = heavy(); print(json.dumps(out)); sys.exit(0)
if kind == "rss":
    labels = generate_scene(task["seeds"][0], grid)
    r = fit(labels, grid, FitConfig(primitives=task["p"], optim={"iters": task["iters"]}))
    out.update(peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, iou=r.metrics.iou,
               seconds=r.seconds, after_job=heavy())
    print(json.dumps(out)); sys.exit(0)
if kind == "fine":
    origin, voxel, shape = task["fine_grid"]
    fine = GridSpec(tuple(origin), voxel, tuple(shape))
    labels = generate_scene(0, fine)
    fit(generate_scene(0, grid), grid, FitConfig(primitives=16, optim={"iters": 2}))  # compile, untimed
    t = time.perf_counter()
    r = fit(labels, fine, FitConfig(primitives=task["p"], optim=opt) if opt else FitConfig(primitives=task["p"]))
    out.update(seconds=time.perf_counter() - t, iou=r.metrics.iou, miou=r.metrics.miou, iterations=r.iterations,
               stopped=getattr(r, "stopped", "iters"), voxels=fine.num_voxels,
               peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    print(json.dumps(out)); sys.exit(0)
# kind == "fits": one untimed warm-up (kernel compilation), then every seed and P
fit(generate_scene(0, grid), grid, FitConfig(primitives=16, optim={"iters": 2}))
rows = []
for seed in task["seeds"]:
    labels = generate_scene(seed, grid)
    for P in task["ps"]:
        t = time.perf_counter()
        r = fit(labels, grid, FitConfig(primitives=P, optim=opt) if opt else FitConfig(primitives=P))
        wall = time.perf_counter() - t  # timed here: FitResult.seconds left out the initialisation before 2026-12-15
        rows.append({"seed": seed, "P": P, "iou": r.metrics.iou, "miou": r.metrics.miou, "seconds": wall,
                     "iterations": r.iterations, "stopped": getattr(r, "stopped", "iters"),
                     "chosen_p": r.superquadrics.num_primitives, "auto": getattr(r, "auto", None)})
        print(json.dumps({"progress": rows[-1]}), file=sys.stderr, flush=True)
out["rows"] = rows
out["after_job"] = heavy()
print(json.dumps(out))
"""


def run_task(root: Path, task: dict, log) -> dict:
    """Run :data:`WORKER` on the code at ``root`` in a fresh interpreter; its JSON (or an error)."""
    env = dict(os.environ, PYTHONPATH=str(root))
    task = dict(task, root=str(root), heavy=list(HEAVY))
    proc = subprocess.Popen([sys.executable, "-c", WORKER, json.dumps(task)], cwd=str(root), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_lines = []
    for line in proc.stderr:  # progress as it comes
        err_lines.append(line.rstrip())
        if line.startswith('{"progress"'):
            r = json.loads(line)["progress"]
            log(f"  {root.name}: seed {r['seed']} P={r['P']} -> P {r['chosen_p']}: IoU {r['iou']:.4f} "
                f"mIoU {r['miou']:.4f} {r['seconds']:.1f} s, {r['iterations']} iters ({r['stopped']})")
    out = proc.stdout.read().strip().splitlines()
    proc.wait()
    if proc.returncode != 0 or not out:
        return {"error": f"exit {proc.returncode}: {' / '.join(err_lines[-3:])}"}
    return json.loads(out[-1])


@contextlib.contextmanager
def baseline_tree(rev: str):
    """A detached worktree of ``rev`` in a temporary folder, removed on leaving."""
    path = Path(tempfile.mkdtemp(prefix=f"quadtk-{rev[:10]}-"))
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev], check=True,
                       capture_output=True)
        yield path
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], capture_output=True)
        shutil.rmtree(path, ignore_errors=True)


def summary_rows(rows: list[dict], label: str) -> list[list[str]]:
    out = []
    for P in sorted({r["P"] for r in rows}, key=str):
        rs = [r for r in rows if r["P"] == P]
        out.append([label, str(P), f"{min(r['iou'] for r in rs):.4f}", f"{min(r['miou'] for r in rs):.4f}",
                    f"{statistics.mean(r['seconds'] for r in rs):.1f}", f"{max(r['seconds'] for r in rs):.1f}",
                    f"{statistics.mean(r['iterations'] for r in rs):.0f}", str(len(rs))])
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0,1,2,3,4", help="scene seeds (0 = the built-in default scene)")
    ap.add_argument("--p", default="400,1600", help="primitive counts")
    ap.add_argument("--baseline", default=None, help="git revision to fit with first, for a before/after in one run")
    ap.add_argument("--auto-seeds", default="0", help="seeds fitted with primitives = auto ('' = none)")
    ap.add_argument("--rss-p", type=int, default=12800, help="P of the peak-memory fit")
    ap.add_argument("--rss-iters", type=int, default=20, help="iterations of the peak-memory fit")
    ap.add_argument("--fine", action="store_true", help="also fit the 0.2 m grid (500x500x40; minutes per fit)")
    ap.add_argument("--fine-p", type=int, default=1600, help="P of the 0.2 m fit")
    ap.add_argument("--quick", action="store_true", help="smoke test: a 32x32x16 crop, 3 iterations, P 8, small RSS fit")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md or the results JSON")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "bench_fit_speed.json")
    args = ap.parse_args(argv)
    small = {}
    if args.quick:
        small = {"crop": [[68, 68, 0], [32, 32, 16]], "iters": 3}
        args.seeds, args.p, args.rss_p, args.rss_iters, args.fine_p = "0", "8", 32, 2, 8
        args.auto_seeds = "" if args.auto_seeds == "0" else args.auto_seeds
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    ps = [int(p) for p in args.p.split(",") if p.strip()]
    auto_seeds = [int(s) for s in args.auto_seeds.split(",") if s.strip()]
    info = machine()
    log = lambda m: print(m, flush=True)  # noqa: E731
    res = {"machine": info, "seeds": seeds, "ps": ps, "baseline": args.baseline,
           "date": _dt.datetime.now().strftime("%Y-%m-%d %H:%M")}

    if args.baseline:
        # before and after take turns, one scene at a time (each in a fresh process): a machine
        # whose speed drifts during the run slows both columns alike
        with baseline_tree(args.baseline) as tree:
            log(f"baseline {args.baseline} in {tree}, taking turns with the current code")
            for seed in seeds:
                for key, root in (("before", tree), ("after", ROOT)):
                    part = run_task(root, {"kind": "fits", "seeds": [seed], "ps": ps, **small}, log)
                    merged = res.setdefault(key, {"rows": []})
                    if "error" in part:
                        merged["error"] = part["error"]
                    merged["rows"] += part.get("rows", [])
                    merged["quadtk"] = part.get("quadtk", "?")
            log(f"  (baseline imported quadtk from {res['before'].get('quadtk', '?')})")
        for key in ("before", "after"):
            if "error" in res[key]:
                res[key] = {"error": res[key]["error"]}
    else:
        log("current code: fitting")
        res["after"] = run_task(ROOT, {"kind": "fits", "seeds": seeds, "ps": ps, **small}, log)
    if auto_seeds:
        log("current code: primitives = auto")
        res["auto"] = run_task(ROOT, {"kind": "fits", "seeds": auto_seeds, "ps": ["auto"], **small}, log)
    if args.fine:
        # quick: a 16 x 16 x 40 corner of the fine grid (its full height: the ground needs it)
        fine = [[-50.0, -50.0, -5.0], 0.2, [16, 16, 40] if args.quick else [500, 500, 40]]
        iters = {"iters": small["iters"]} if small else {}
        task = {"kind": "fine", "fine_grid": fine, "p": args.fine_p, **iters}
        if args.baseline:
            with baseline_tree(args.baseline) as tree:
                log(f"baseline {args.baseline}: the 0.2 m grid")
                res["fine_before"] = run_task(tree, task, log)
        log("current code: the 0.2 m grid")
        res["fine"] = run_task(ROOT, task, log)
        for key in ("fine_before", "fine") if args.baseline else ("fine",):
            r = res[key]
            if "error" not in r:
                log(f"  {key}: {r['seconds']:.1f} s, {r['iterations']} iters, IoU {r['iou']:.4f}, "
                    f"mIoU {r['miou']:.4f}, peak RSS {r['peak_rss_mb']:.0f} MB")
    log("memory and start-up")
    res["import"] = run_task(ROOT, {"kind": "import"}, log)
    res["export"] = run_task(ROOT, {"kind": "export"}, log)
    res["rss"] = run_task(ROOT, {"kind": "rss", "seeds": seeds or [0], "p": args.rss_p, **small, "iters": args.rss_iters},
                          log)

    hdr = ["code", "P", "IoU (lowest)", "mIoU (lowest)", "fit s (mean)", "fit s (max)", "iterations (mean)", "scenes"]
    rows = []
    for key, label in (("before", f"before ({args.baseline})"), ("after", "after (this commit)")):
        if key in res and "rows" in res[key]:
            rows += summary_rows(res[key]["rows"], label)
        elif key in res:
            rows.append([label, "—", res[key].get("error", "?"), "", "", "", "", ""])
    from rich.console import Console

    Console().print(rich_table("full-grid fits", hdr, rows))
    every_hdr = ["code", "seed", "P", "IoU", "mIoU", "fit s", "iterations", "stopped"]
    every = []
    for key in ("before", "after", "auto"):
        for r in res.get(key, {}).get("rows", []):
            p = f"auto → {r['chosen_p']}" if r["P"] == "auto" else str(r["P"])
            every.append([key, str(r["seed"]), p, f"{r['iou']:.4f}", f"{r['miou']:.4f}", f"{r['seconds']:.1f}",
                          str(r["iterations"]), r["stopped"]])
    if not args.no_write:
        write_results(args, res, hdr, rows, every_hdr, every, info, argv)
    return res


def _md(hdr, rows) -> list[str]:
    return ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)] + ["| " + " | ".join(r) + " |" for r in rows]


def write_results(args, res, hdr, rows, every_hdr, every, info, argv) -> None:
    from quadtk.io.atomic import atomic_path

    args.results.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.results, overwrite=True) as tmp:
        tmp.write_text(json.dumps(res, indent=1) + "\n")
    start, end = markers("bench_fit_speed")
    imp, exp, rss = res.get("import", {}), res.get("export", {}), res.get("rss", {})
    lines = [start, f"## Fit speed, before and after (`benchmarks/bench_fit_speed.py`, {res['date']})", "",
             machine_line(info), "",
             f"Command: `{command_line('benchmarks.bench_fit_speed', argv, info['threads'])}`", "",
             "Full 200x200x16 grid of `generate_scene(seed)` (seed 0 = the built-in default scene), every `FitConfig` "
             "default; fit s = wall-clock seconds of the `fit()` call (initialisation, iterations, final evaluation), each code version in a "
             "fresh process after an untimed compile fit. 'before' ran the code of the named revision from a temporary "
             "worktree, with the same interpreter and libraries, in the same run, taking turns with 'after' scene by scene; "
             f"both with OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')} (`quadtk fit`'s choice: "
             "cli/_common.py, fitter_process); each version runs as its `quadtk fit` does: where the code has "
             "`quadtk.memory.reuse_freed_memory` (every `quadtk` command calls it first) the worker calls it too, "
             "the revisions before it run on glibc's malloc defaults.", ""]
    lines += _md(hdr, rows) + ["", "Every fit:", ""] + _md(every_hdr, every) + [""]
    if "error" not in imp:
        lines.append(f"- `import quadtk`: {imp['import_s']:.2f} s, RSS {imp['import_rss_mb']:.0f} MB "
                     f"(torch's import is most of it); heavy libraries loaded: {', '.join(imp['after_import']) or 'none'}.")
    if "error" not in exp:
        lines.append(f"- an export (`primitive_meshes`) loads: {', '.join(exp['after_job']) or 'none of ' + ', '.join(HEAVY)}.")
    for key, label in (("fine_before", f"before ({args.baseline})"), ("fine", "after (this commit)")):
        r = res.get(key)
        if r is None:
            continue
        if "error" in r:
            lines.append(f"- the 0.2 m grid, {label}: {r['error']}")
            continue
        lines.append(f"- the 0.2 m grid (`generate_scene(0)` on 500x500x40 voxels of 0.2 m, {r['voxels'] / 1e6:.0f} M voxels, "
                     f"P = {args.fine_p}, `FitConfig` defaults), {label}: fit {r['seconds']:.1f} s, {r['iterations']} "
                     f"iterations ({r['stopped']}), IoU {r['iou']:.4f}, mIoU {r['miou']:.4f}, peak RSS "
                     f"{r['peak_rss_mb']:.0f} MB (runtime included).")
    if "error" not in rss:
        lines.append(f"- a fit at P = {args.rss_p} ({args.rss_iters} iterations, seed {(res['seeds'] or [0])[0]}): peak RSS "
                     f"{rss['peak_rss_mb']:.0f} MB (runtime included), {rss['seconds']:.1f} s; it loads "
                     f"{', '.join(rss['after_job'])}.")
    else:
        lines.append(f"- peak-memory fit: {rss['error']}")
    lines.append(end)
    write_section(args.output, "bench_fit_speed", "\n".join(lines))


if __name__ == "__main__":
    main()
