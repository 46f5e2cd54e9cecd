"""Benchmark of the mixture op: Taichi kernels against the PyTorch twin.

    QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_mixture

On the nuScenes grid (``GridSpec.surroundocc()``: 200x200x16 voxels of 0.5 m) and the seeded
scene ``random_superquadrics(P, grid, seed=0)`` (scales 0.5-3 m, eps in [0.25, 1.5], random
rotations, 17 classes), float32, for each P:

- forward and forward+backward medians of ``superquadric_mixture`` (whole op: support plan,
  tile binning, kernels, 17-class semantics) for ``backend="taichi"`` and ``backend="torch"``,
  after one warm-up call; the backward is that of ``sum(probs * w) + sum(occupancy)`` with a
  fixed per-channel weight ``w``, so every output channel carries a gradient;
- contributing primitive-voxel pairs (``q > tau``), counted once with the twin's no-grad math
  (in the Taichi worker, after its peak memory is read), and pairs per second;
- peak memory: every (backend, P) runs in a fresh subprocess, whose
  ``getrusage(RUSAGE_SELF).ru_maxrss`` (resident-set high-water mark, includes the Python,
  torch and Taichi runtime: see the "idle" figure) is reported; the parent kills a twin run whose
  RSS passes ``--mem-limit`` or whose time passes ``--timeout`` and says so in the table;
- the first call (JIT compilation) in a fresh process with an empty and with a warm offline cache.

Threads: Taichi and torch both use ``QUADTK_THREADS`` (default 2). Freed memory is reused as in
every ``quadtk`` command (:mod:`quadtk.memory`; ``QUADTK_REUSE_MEMORY=0`` for glibc's defaults). Results are printed as a
table and written between ``<!-- bench_mixture:start -->`` and ``<!-- bench_mixture:end -->``
in ``BENCHMARKS.md`` (unless ``--no-write``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: make the project importable
    sys.path.insert(0, str(ROOT))
from benchmarks._report import command_line, machine, markers, maxrss_mb as _maxrss_mb, write_section  # noqa: E402
from benchmarks._report import run_worker as _run_worker  # noqa: E402

MARK_START, MARK_END = markers("bench_mixture")
DEFAULT_SIZES = (1600, 6400, 12800)
QUICK_SIZES = (40,)
QUICK_GRID = ((-8.0, -8.0, -2.0), 0.5, (32, 32, 8))


def _threads() -> int:
    return max(1, int(os.environ.get("QUADTK_THREADS", "2")))


# --------------------------------------------------------------------------------------------
# worker side (runs in a fresh subprocess)


def _grid(spec):
    from quadtk import GridSpec

    return GridSpec.surroundocc() if spec is None else GridSpec(*spec)


def _setup(threads: int):
    import torch

    from quadtk.memory import reuse_freed_memory
    from quadtk.ops import runtime

    reuse_freed_memory()  # as every quadtk command (QUADTK_REUSE_MEMORY=0: glibc's defaults)

    if runtime.initialized_arch() is None:
        runtime.configure(threads=threads)
    torch.set_num_threads(threads)
    return torch


def _clock():
    return time.perf_counter(), time.process_time()


def _step(torch, sq, grid, backend: str, backward: bool):
    from quadtk import superquadric_mixture

    s = sq.map(lambda t: t.detach().clone().requires_grad_(True))
    w0, c0 = _clock()
    out = superquadric_mixture(s, grid, backend=backend)
    if backward:
        w = torch.linspace(0.5, 1.5, out.probs.shape[1], dtype=out.probs.dtype).reshape(1, -1, 1, 1, 1)
        ((out.probs * w).sum() + out.occupancy.sum()).backward()
    w1, c1 = _clock()
    return w1 - w0, c1 - c0


def worker_time(task: dict) -> dict:
    torch = _setup(task["threads"])
    from quadtk.core.random import random_superquadrics

    grid = _grid(task["grid"])
    sq = random_superquadrics(task["P"], grid, seed=0, dtype=torch.float32)
    idle = _maxrss_mb()
    res = {"idle_rss_mb": idle}
    modes = ["fwd", "fwdbwd"] if task["backward"] else ["fwd"]
    _step(torch, sq, grid, task["backend"], task["backward"])  # warm-up (compiles the kernels)
    for mode in modes:
        runs = [_step(torch, sq, grid, task["backend"], mode == "fwdbwd") for _ in range(task["repeats"])]
        res[mode] = {
            "wall": statistics.median(r[0] for r in runs),
            "cpu": statistics.median(r[1] for r in runs),
            "walls": [r[0] for r in runs],
        }
    res["peak_rss_mb"] = _maxrss_mb()  # before the pair count below, which allocates its own chunks
    if task.get("count"):
        res["count"] = worker_count(task)
    return res


def worker_count(task: dict) -> dict:
    """Contributing pairs (q_cut > 0, i.e. q > tau) with the twin's math, in no-grad chunks."""
    torch = _setup(task["threads"])
    from quadtk.core.random import random_superquadrics
    from quadtk.core.superquadrics import world_to_local
    from quadtk.ops import reference
    from quadtk.ops.support import DEFAULT_THRESHOLD, plan_support

    grid = _grid(task["grid"])
    sq = random_superquadrics(task["P"], grid, seed=0, dtype=torch.float32)
    rot = world_to_local(sq.quats)
    plan = plan_support(sq.means, rot, sq.scales, sq.eps1, grid, DEFAULT_THRESHOLD)
    hull = int(plan.candidate_voxels.sum())
    pairs = reference.contributing_pairs(sq.means, rot, sq.scales.log(), sq.eps1, sq.eps2, plan)
    contributing = sum(int(pi.numel()) for pi, _, _ in pairs)
    return {"hull_pairs": hull, "pairs": contributing}


def worker_first(task: dict) -> dict:
    """Time of the first forward+backward in this process (kernel compilation or cache load)."""
    torch = _setup(task["threads"])
    from quadtk.core.random import random_superquadrics

    grid = _grid(task["grid"])
    sq = random_superquadrics(task["P"], grid, seed=0, dtype=torch.float32)
    first = _step(torch, sq, grid, "taichi", True)
    again = _step(torch, sq, grid, "taichi", True)
    return {"first": first[0], "second": again[0]}


WORKERS = {"time": worker_time, "count": worker_count, "first": worker_first}


# --------------------------------------------------------------------------------------------
# parent side


def run_worker(task: dict, **kwargs) -> dict:
    return _run_worker("benchmarks.bench_mixture", task, **kwargs)


def _fmt_s(x):
    return "—" if x is None else (f"{x:.3f}" if x < 10 else f"{x:.1f}")


def _get(res, mode, key="wall"):
    return res.get(mode, {}).get(key) if isinstance(res, dict) and "error" not in res else None


def benchmark(sizes, repeats: int, grid_spec, *, mem_limit_mb: float, timeout: float, first_call: bool, log=print):
    threads = _threads()
    rows = []
    for P in sizes:
        base = {"P": P, "grid": grid_spec, "threads": threads, "repeats": repeats}
        log(f"P={P}: taichi (then the pair count) …")
        tai = run_worker({**base, "kind": "time", "backend": "taichi", "backward": True, "count": True})
        count = tai.get("count", {})
        log(f"P={P}: torch twin …")
        twin = run_worker({**base, "kind": "time", "backend": "torch", "backward": True},
                          mem_limit_mb=mem_limit_mb, timeout=timeout)
        twin_note = ""
        if "error" in twin:
            twin_note = f"twin fwd+bwd stopped ({twin['error']}); forward only"
            log(f"P={P}: {twin_note}")
            twin = run_worker({**base, "kind": "time", "backend": "torch", "backward": False},
                              mem_limit_mb=mem_limit_mb, timeout=timeout)
            if "error" in twin:
                twin_note = f"twin stopped ({twin['error']}) in fwd+bwd and in fwd alone: no twin figures"
        rows.append({"P": P, "count": count, "taichi": tai, "torch": twin, "note": twin_note})
    first = None
    if first_call:
        with tempfile.TemporaryDirectory() as cache:
            task = {"P": sizes[0], "grid": grid_spec, "threads": threads, "kind": "first"}
            log("first call, empty cache …")
            cold = run_worker(task, env_extra={"QUADTK_CACHE": cache})
            log("first call, warm cache …")
            warm = run_worker(task, env_extra={"QUADTK_CACHE": cache})
        first = {"P": sizes[0], "cold": cold, "warm": warm}
    return rows, first


HEADERS = [
    "P", "pairs (q>τ)", "taichi fwd s", "taichi f+b s", "twin fwd s", "twin f+b s",
    "fwd ×", "f+b ×", "taichi Mpairs/s f+b", "taichi RSS MB", "twin RSS MB",
]


def table_rows(rows):
    out = []
    for r in rows:
        tf, tfb = _get(r["taichi"], "fwd"), _get(r["taichi"], "fwdbwd")
        pf, pfb = _get(r["torch"], "fwd"), _get(r["torch"], "fwdbwd")
        pairs = r["count"].get("pairs")
        ratio = lambda a, b: "—" if a is None or b is None else f"{b / a:.1f}"  # noqa: E731
        rss = lambda res: "—" if "error" in res else f"{res['peak_rss_mb']:.0f}"  # noqa: E731
        out.append([
            str(r["P"]),
            "—" if pairs is None else f"{pairs / 1e6:.2f} M",
            _fmt_s(tf), _fmt_s(tfb), _fmt_s(pf), _fmt_s(pfb), ratio(tf, pf), ratio(tfb, pfb),
            "—" if pairs is None or tfb is None else f"{pairs / tfb / 1e6:.1f}",
            rss(r["taichi"]), rss(r["torch"]),
        ])
    return out


def notes(rows, first, info):
    lines = []
    for r in rows:
        if r["note"]:
            lines.append(f"- P={r['P']}: {r['note']}.")
        for b in ("taichi", "torch"):
            if "error" in r[b] and not (b == "torch" and r["note"]):
                lines.append(f"- P={r['P']} {b}: {r[b]['error']}.")
        if "error" not in r["taichi"]:
            t = r["taichi"]
            lines.append(
                f"- P={r['P']}: taichi CPU time (process, both threads) fwd {t['fwd']['cpu']:.3f} s, "
                f"f+b {t['fwdbwd']['cpu']:.3f} s; idle RSS after imports {t['idle_rss_mb']:.0f} MB; "
                f"hull pairs {r['count'].get('hull_pairs', 0) / 1e6:.1f} M."
            )
    if first:
        c, w = first["cold"], first["warm"]
        if "error" in c or "error" in w:
            lines.append(f"- first call: {c.get('error') or w.get('error')}")
        else:
            lines.append(
                f"- first call (P={first['P']}, fwd+bwd, fresh process): empty offline cache "
                f"{c['first']:.2f} s, warm cache {w['first']:.2f} s; second call {w['second']:.3f} s."
            )
    return lines


def render_markdown(rows, first, info, args_line, grid_desc, repeats):
    head = "| " + " | ".join(HEADERS) + " |\n|" + "---|" * len(HEADERS) + "\n"
    body = "".join("| " + " | ".join(r) + " |\n" for r in table_rows(rows))
    date = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    text = [
        MARK_START,
        f"## Mixture op: Taichi vs PyTorch twin (`benchmarks/bench_mixture.py`, {date})",
        "",
        f"Machine: {info['model']}, {info['cores']} cores; threads used: {info['threads']} (Taichi and torch); "
        f"load average at start {info['load']}; torch {info['torch']}, Taichi {info['taichi']}, "
        f"Python {info['python']}.",
        f"Grid {grid_desc}; scene `random_superquadrics(P, grid, seed=0)`, float32, 17 classes, τ = 0.01. "
        f"Medians of {repeats} runs after one warm-up, wall-clock seconds of the whole op "
        "(support plan, binning, kernels, semantics); f+b = forward + backward of "
        "`sum(probs * w) + sum(occupancy)`. × = twin time / Taichi time. "
        "RSS = `ru_maxrss` of a fresh subprocess per backend and P (includes the runtime). "
        f"Freed memory {'reused' if os.environ.get('QUADTK_REUSE_MEMORY', '1').strip() != '0' else 'returned (glibc defaults)'}"
        " (`quadtk.memory`, as in every `quadtk` command).",
        "",
        f"Command: `{args_line}`",
        "",
        head + body,
        *notes(rows, first, info),
        MARK_END,
    ]
    return "\n".join(text)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=lambda s: tuple(int(v) for v in s.split(",")), default=None,
                    help="comma-separated primitive counts (default 1600,6400,12800)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs after the warm-up (default 3)")
    ap.add_argument("--quick", action="store_true", help="tiny grid and sizes (smoke test)")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    ap.add_argument("--no-first-call", action="store_true", help="skip the compile-time measurement")
    ap.add_argument("--mem-limit", type=float, default=8.0, help="GB of RSS after which a twin run is stopped")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds after which a twin run is stopped")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        task = json.loads(args.worker)
        print(json.dumps(WORKERS[task["kind"]](task)))
        return {}

    grid_spec = list(QUICK_GRID) if args.quick else None
    sizes = args.sizes or (QUICK_SIZES if args.quick else DEFAULT_SIZES)
    repeats = 1 if args.quick and args.repeats == 3 else args.repeats
    if repeats < 1:
        ap.error("--repeats must be at least 1")
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 170))
    info = machine()
    rows, first = benchmark(sizes, repeats, grid_spec, mem_limit_mb=args.mem_limit * 1024,
                            timeout=args.timeout, first_call=not args.no_first_call,
                            log=lambda m: console.print(f"[dim]{m}[/dim]"))
    table = Table(title=f"superquadric_mixture, float32, {info['threads']} threads, {info['model']}")
    for h in HEADERS:
        table.add_column(h, justify="right")
    for r in table_rows(rows):
        table.add_row(*r)
    console.print(table)
    for line in notes(rows, first, info):
        console.print(line)
    grid_desc = ("32x32x8 of 0.5 m (quick)" if args.quick else "GridSpec.surroundocc() 200x200x16 of 0.5 m")
    args_line = command_line("benchmarks.bench_mixture", argv, info["threads"])
    section = render_markdown(rows, first, info, args_line, grid_desc, repeats)
    if not args.no_write:
        write_section(args.output, "bench_mixture", section)
        console.print(f"wrote {args.output}")
    return {"rows": rows, "first": first, "table": table_rows(rows), "markdown": section}


if __name__ == "__main__":
    main()
