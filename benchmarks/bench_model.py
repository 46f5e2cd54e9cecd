"""Benchmark of the QuadricFormer network: time per part, peak memory, parameter counts.

    QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_model

For each case (preset, batch size, mode), in a fresh subprocess:

- ``train``: one training step — forward (trunk + neck, encoder blocks), the mixture head on
  every supervised block output, the loss, backward, AdamW step; medians of ``--repeats`` steps
  after one warm-up step;
- ``infer``: ``model.eval()`` under ``torch.no_grad()`` — trunk + neck, encoder, the head on the
  final block only;
- peak RSS (``ru_maxrss`` of the subprocess, runtime included) and the RSS after building the
  model; a case whose RSS passes ``--mem-limit`` GB is stopped and reported as such.

``--device cuda`` runs the cases on the GPU (model, inputs and Taichi's kernels there; every
timing point waits for the GPU) and adds the peak of torch's CUDA allocations
(``torch.cuda.max_memory_allocated``: tensors of the network and of the mixture kernels; not the
CUDA context or Taichi's own runtime memory) and the inference latency next to the paper's
162 ms on an RTX 4090; its section of BENCHMARKS.md is ``bench_model_cuda``. ``--json FILE``
also writes the results as JSON.

Inputs: random normalised images at the preset's size, the nuScenes-like rig's ``lidar2img``
(:func:`quadtk.data.cameras.nuscenes_rig`) and the labels of the procedural scene seed 0 on the
preset's grid (so the Lovász term sees a real scene). Threads: ``QUADTK_THREADS`` (default 2)
for torch and Taichi. Written between ``<!-- bench_model:start -->`` and ``<!-- bench_model:end -->``
of BENCHMARKS.md unless ``--no-write``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: make the project importable
    sys.path.insert(0, str(ROOT))
import benchmarks._env  # noqa: E402,F401  (thread defaults before torch)
from benchmarks._report import command_line, machine, machine_line, markers, maxrss_mb, run_worker, write_section  # noqa: E402

PARTS = ("backbone", "encoder", "head", "loss", "backward", "optimizer")
DEFAULT_CASES = (("tiny", 1, "infer"), ("tiny", 1, "train"), ("tiny", 2, "infer"), ("tiny", 2, "train"),
                 ("nuscenes-1600", 1, "infer"), ("nuscenes-1600", 1, "train"))
#: a smoke-test size: the tiny preset on a 24 x 24 m crop with 40 primitives and 48x96 images
QUICK_OVERRIDES = {"image_size": [48, 96], "dim": 16, "ffn_dim": 32, "blocks": 1, "neck": {"channels": 16},
                   "anchors": {"num": 40}, "attention": {"groups": 2}, "prune_split": {"k": 6, "extra_blocks": 1},
                   "grid": {"origin": [-12.0, -12.0, -5.0], "voxel_size": [0.5, 0.5, 0.5], "shape": [48, 48, 16]}}


# --------------------------------------------------------------------------------------------
# worker side (a fresh subprocess per case)


def _inputs(cfg, batch: int):
    import numpy as np
    import torch

    from quadtk.data import generate_scene
    from quadtk.data.cameras import nuscenes_rig

    H, W = cfg.image_size
    gen = torch.Generator().manual_seed(0)
    images = torch.randn(batch, 6, 3, H, W, generator=gen)
    l2i = torch.stack([torch.as_tensor(c.lidar2img, dtype=torch.float32) for c in nuscenes_rig(H, W)])
    from quadtk import GridSpec

    full, grid = GridSpec.surroundocc(), cfg.grid  # scene 0 of the nuScenes grid, cropped to the model's
    lo = [round((o - fo) / v) for o, fo, v in zip(grid.origin, full.origin, full.voxel_size)]
    if full.crop(lo, grid.shape) != grid:
        raise ValueError(f"the model grid {grid} is not a crop of the SurroundOcc grid")
    scene = generate_scene(0, full)[lo[0]:lo[0] + grid.shape[0], lo[1]:lo[1] + grid.shape[1], lo[2]:lo[2] + grid.shape[2]]
    labels = torch.from_numpy(np.ascontiguousarray(scene).astype(np.int64))
    return images, l2i.expand(batch, 6, 4, 4).contiguous(), labels.expand(batch, *labels.shape).contiguous()


def _clock() -> float:
    """``time.perf_counter()`` once the GPU has finished what was queued (CUDA runs asynchronously)."""
    import torch

    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()
    return time.perf_counter()


def worker(task: dict) -> dict:
    import torch

    from quadtk.model import QuadricFormer, from_overrides
    from quadtk.ops import runtime

    device = task.get("device", "cpu")
    runtime.configure(threads=task["threads"])
    runtime.prefer(device)
    torch.set_num_threads(task["threads"])
    torch.manual_seed(0)
    cfg = from_overrides({"preset": task["preset"], **task.get("overrides", {})})
    model = QuadricFormer(cfg).to(device)
    images, l2i, labels = (t.to(device) for t in _inputs(cfg, task["batch"]))
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    res = {"params": model.parameter_counts(), "primitives": model.num_primitives, "image_size": list(cfg.image_size),
           "model_rss_mb": maxrss_mb()}
    train = task["mode"] == "train"
    model.train(train)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4) if train else None
    marks = {}  # the trunk + neck end where the anchors start (the forward's next part)
    model.anchors.register_forward_pre_hook(lambda module, args: marks.__setitem__("features", _clock()))

    def once() -> dict:
        with torch.set_grad_enabled(train):
            t0 = _clock()
            out = model(images, l2i)
            t1 = _clock()
            t = {"backbone": marks["features"] - t0, "encoder": t1 - marks["features"]}
            layers = model.supervised(out) if train else [out.final]
            occs = [model.head(sq) for sq in layers]
            t2 = _clock()
            t["head"] = t2 - t1
            if train:
                loss = torch.stack([model.head.loss(o, labels) for o in occs]).sum()
                t3 = _clock()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                t4 = _clock()
                opt.step()
                t.update(loss=t3 - t2, backward=t4 - t3, optimizer=_clock() - t4)
        t["total"] = sum(t.values())
        return t

    once()  # warm-up: kernel compilation, allocator
    runs = [once() for _ in range(task["repeats"])]
    res["median"] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    res["peak_rss_mb"] = maxrss_mb()
    if device == "cuda":
        res["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
        res["gpu"] = torch.cuda.get_device_name(0)
        res["taichi_arch"] = runtime.initialized_arch()
    return res


# --------------------------------------------------------------------------------------------
# parent side


def _fmt(x) -> str:
    return "—" if x is None else (f"{x:.3f}" if x < 10 else f"{x:.1f}")


HEADERS = ["preset", "B", "mode", "P", "images", *[f"{p} s" for p in PARTS], "total s", "s / frame", "peak RSS MB"]
PAPER_LATENCY_S = 0.162  # QuadricFormer's inference latency in the paper, RTX 4090


def headers(device: str = "cpu") -> list[str]:
    return HEADERS + (["peak CUDA MB"] if device == "cuda" else [])


def table_rows(results, device: str = "cpu") -> list[list[str]]:
    rows = []
    extra = 1 if device == "cuda" else 0
    for (preset, batch, mode), res in results:
        if "error" in res:
            rows.append([preset, str(batch), mode, "—", "—", *["—"] * len(PARTS), "stopped: " + res["error"], "—", "—",
                         *["—"] * extra])
            continue
        m = res["median"]
        rows.append([preset, str(batch), mode, str(res["primitives"]), "x".join(map(str, res["image_size"])),
                     *[_fmt(m.get(p)) for p in PARTS], _fmt(m["total"]), _fmt(m["total"] / batch),
                     f"{res['peak_rss_mb']:.0f}", *([f"{res['peak_cuda_mb']:.0f}"] if extra else [])])
    return rows


def gpu_lines(results) -> list[str]:
    """The GPU, and each inference case's latency next to the paper's."""
    lines = []
    for (preset, batch, mode), res in results:
        if "error" in res:
            continue
        if not lines:
            lines.append(f"- GPU: {res['gpu']} (Taichi on {res['taichi_arch']}).")
        if mode == "infer":
            ms = 1000 * res["median"]["total"] / batch
            lines.append(f"- `{preset}` B={batch} inference: {ms:.0f} ms per frame (paper: "
                         f"{1000 * PAPER_LATENCY_S:.0f} ms on an RTX 4090); peak CUDA allocations {res['peak_cuda_mb']:.0f} MB.")
    return lines


def param_lines(results) -> list[str]:
    seen, lines = set(), []
    for (preset, _, _), res in results:
        if preset in seen or "error" in res:
            continue
        seen.add(preset)
        p = res["params"]
        total = sum(p.values())
        lines.append(f"- `{preset}` parameters: " + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in p.items())
                     + f"; total {total / 1e6:.2f} M (model built: RSS {res['model_rss_mb']:.0f} MB).")
    return lines


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=None,
                    help="comma-separated preset:batch:mode (default: tiny 1/2 infer+train, nuscenes-1600 1 infer+train)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs after the warm-up (default 3)")
    ap.add_argument("--quick", action="store_true", help="a shrunken tiny model, one repeat (smoke test)")
    ap.add_argument("--mem-limit", type=float, default=20.0, help="GB of RSS after which a case is stopped")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds after which a case is stopped")
    ap.add_argument("--gpu-note", default="no GPU was available: the GPU latency (paper: 162 ms on an RTX 4090) is missing",
                    help="line about the GPU figure for the report")
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where the cases run (default cpu)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return {}
    if args.cases:
        cases = [(c.split(":")[0], int(c.split(":")[1]), c.split(":")[2]) for c in args.cases.split(",")]
    elif args.quick:
        cases = [("tiny", 1, "infer"), ("tiny", 2, "train")]
    else:
        cases = list(DEFAULT_CASES)
    repeats = 1 if args.quick else args.repeats
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 180))
    info = machine()
    results = []
    for preset, batch, mode in cases:
        console.print(f"[dim]{preset} B={batch} {mode} …[/dim]")
        task = {"preset": preset, "batch": batch, "mode": mode, "threads": info["threads"], "repeats": repeats,
                "overrides": QUICK_OVERRIDES if args.quick else {}, "device": args.device}
        results.append(((preset, batch, mode), run_worker("benchmarks.bench_model", task,
                                                          mem_limit_mb=args.mem_limit * 1024, timeout=args.timeout)))
    cuda = args.device == "cuda"
    table = Table(title=f"QuadricFormer on {args.device}, {info['threads']} threads, {info['model']}")
    for h in headers(args.device):
        table.add_column(h, justify="right")
    rows = table_rows(results, args.device)
    for r in rows:
        table.add_row(*r)
    console.print(table)
    lines = param_lines(results) + (gpu_lines(results) if cuda else [f"- GPU: {args.gpu_note}."])
    for line in lines:
        console.print(line)
    date = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    cmd = command_line("benchmarks.bench_model", argv, info["threads"])
    name = "bench_model_cuda" if cuda else "bench_model"
    md = [
        markers(name)[0],
        f"## The network{' on a GPU' if cuda else ''} (`benchmarks/bench_model.py`, {date})",
        "",
        machine_line(info) + f" Wall-clock medians of {repeats} after one warm-up, seconds per call for the whole batch. train = forward, "
        "mixture head on each supervised block, loss, backward, AdamW step; infer = eval mode without gradients, "
        "head on the final block. Inputs: random images, the rig's lidar2img, scene seed 0 as labels. "
        "Peak RSS = `ru_maxrss` of a fresh subprocess per row (runtime included)."
        + (" Peak CUDA = `torch.cuda.max_memory_allocated` (not the CUDA context or Taichi's runtime)." if cuda else ""),
        "",
        f"Command: `{cmd}`",
        "",
        "| " + " | ".join(headers(args.device)) + " |\n|" + "---|" * len(headers(args.device)),
        *("| " + " | ".join(r) + " |" for r in rows),
        "",
        *lines,
        markers(name)[1],
    ]
    section = "\n".join(md)
    if args.json:
        args.json.write_text(json.dumps({"device": args.device, "results": [[list(c), r] for c, r in results]}, indent=1))
    if not args.no_write:
        write_section(args.output, name, section)
        console.print(f"wrote {args.output}")
    return {"results": results, "table": rows, "markdown": section}


if __name__ == "__main__":
    main()
