"""GPU acceptance check: every CUDA path of quadtk once, on one NVIDIA GPU, in at most 8 minutes.

    bash scripts/gpu_check.sh            # what `make gpu-check` runs; uses the .venv of `make setup`

Stages, each in fresh processes with its own timeout (the whole check stops at ``--budget``
seconds, 480 by default):

1. ``cuda tests``: ``pytest -m cuda`` — the tests that need a GPU;
2. ``mixture op``: Taichi's CUDA kernels against the PyTorch twin on CUDA — values and the
   gradients of every attribute, superquadrics and Gaussians — and both timed (forward +
   backward) on 1600 primitives on the SurroundOcc grid;
3. ``bench_model``: :mod:`benchmarks.bench_model` ``--device cuda`` for ``nuscenes-1600``, batch 1,
   inference (latency next to the paper's 162 ms on an RTX 4090) and a training step, with the
   peak of torch's CUDA allocations;
4. ``train tiny``: ``quadtk train --preset tiny --device cuda``, 50 steps, generating a small
   synthetic dataset first in the same process (ray caster, then CUDA training), one
   validation, then ``quadtk eval --device cuda`` of the checkpoint;
5. ``torchrun``: ``torchrun --nproc-per-node 1`` — an NCCL process group with a DDP training
   step of a small network (mixture head included) on the GPU, then ``quadtk train`` started
   by torchrun;
6. ``fit``: ``quadtk fit`` of the built-in scene on CUDA and on the CPU — time and IoU side by side.

It prints one Markdown table (stage, result, seconds, figures) and exits 1 when any stage failed
or ran out of time. Without a GPU it says so in one line and exits 0. It installs nothing:
it runs with the interpreter that started it (the script passes the project's ``.venv``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = 480.0
TRAIN_STEPS = 50


class StageError(Exception):
    """A stage failed; the message (one line) goes into the table."""


@dataclass
class Context:
    """What the stages share: the interpreter, a scratch folder, the environment and the clock."""

    work: Path
    deadline: float
    python: str = sys.executable
    env: dict = field(default_factory=lambda: dict(os.environ))
    stage_deadline: float = math.inf

    def run(self, cmd: list[str]) -> str:
        """Run ``cmd`` in the project folder within the stage's time; its stdout, or StageError."""
        left = min(self.deadline, self.stage_deadline) - time.monotonic()
        if left <= 0.5:
            raise StageError("out of time")
        proc = subprocess.Popen(cmd, cwd=str(ROOT), env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)
        try:
            out, err = proc.communicate(timeout=left)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the command and everything it started
            proc.communicate()
            raise StageError(f"ran out of time ({_short(cmd)})") from None
        if proc.returncode != 0:
            tail = [line for line in (err or out).strip().splitlines() if line.strip()][-1:] or ["no output"]
            raise StageError(f"{_short(cmd)} exited {proc.returncode}: {tail[0][:200]}")
        if "copied to the host for each kernel" in err:
            raise StageError(f"{_short(cmd)}: Taichi ran on the CPU for CUDA tensors")
        return out

    def quadtk(self, *args) -> str:
        return self.run([self.python, "-m", "quadtk_cli", *map(str, args)])


def _short(cmd: list[str]) -> str:
    words = [Path(c).name if i == 0 else c for i, c in enumerate(cmd)]
    return " ".join(words[:6]) + (" ..." if len(words) > 6 else "")


def _last_json(text: str) -> dict:
    lines = [line for line in text.strip().splitlines() if line.startswith("{")]
    if not lines:
        raise StageError("no result printed")
    return json.loads(lines[-1])


# --------------------------------------------------------------------------------------------
# stages: each returns the figures for the table, or raises StageError


def stage_cuda_tests(ctx: Context) -> str:
    out = ctx.run([ctx.python, "-m", "pytest", "-q", "-m", "cuda", "-p", "no:cacheprovider", "tests"])
    summary = [line for line in out.strip().splitlines() if " in " in line and ("passed" in line or "skipped" in line)]
    if not summary or "passed" not in summary[-1]:
        raise StageError(f"no CUDA test passed ({summary[-1] if summary else 'no summary'})")
    return summary[-1].strip("= ")


def stage_mixture(ctx: Context) -> str:
    r = _last_json(ctx.run([ctx.python, "-m", "benchmarks.gpu_check", "--worker", "mixture"]))
    return (f"max difference to the twin on CUDA: probs {r['probs']:.1e}, gradients {r['grads']:.1e} (relative); "
            f"P=1600 on 200x200x16, forward + backward: Taichi {r['taichi_ms']:.0f} ms, twin {r['twin_ms']:.0f} ms")


def stage_bench_model(ctx: Context) -> str:
    path = ctx.work / "bench_model.json"
    ctx.run([ctx.python, "-m", "benchmarks.bench_model", "--device", "cuda", "--repeats", "3", "--no-write",
             "--cases", "nuscenes-1600:1:infer,nuscenes-1600:1:train", "--json", str(path)])
    cases = {tuple(case)[2]: res for case, res in json.loads(path.read_text())["results"]}
    bad = [f"{mode}: {res['error']}" for mode, res in cases.items() if "error" in res]
    if bad:
        raise StageError("; ".join(bad))
    infer, train = cases["infer"], cases["train"]
    return (f"nuscenes-1600 inference {1000 * infer['median']['total']:.0f} ms/frame (paper: 162 ms on an RTX 4090), "
            f"peak CUDA {infer['peak_cuda_mb']:.0f} MB; training step {train['median']['total']:.2f} s, "
            f"peak CUDA {train['peak_cuda_mb']:.0f} MB; {infer['gpu']}")


def _train_config(ctx: Context, steps: int, name: str) -> Path:
    cfg = {"model": {"preset": "tiny"}, "device": "cuda", "steps": steps, "val_every": steps, "ckpt_every": steps,
           "data": {"synth_root": str(ctx.work / "synth"), "synth_train": 16, "synth_val": 4, "val_frames": 4}}
    path = ctx.work / f"{name}.json"
    path.write_text(json.dumps(cfg))
    return path


def stage_train(ctx: Context) -> str:
    run = ctx.work / "train"
    t0 = time.monotonic()
    ctx.quadtk("train", "--config", _train_config(ctx, TRAIN_STEPS, "train"), "--out", run, "--quiet")
    seconds = time.monotonic() - t0
    summary = json.loads((run / "summary.json").read_text())
    losses = [r["loss"] for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if "loss" in r]
    if summary["step"] != TRAIN_STEPS or not all(map(math.isfinite, losses)):
        raise StageError(f"stopped at step {summary['step']} (losses {losses[:1]} ... {losses[-1:]})")
    report = ctx.work / "eval.json"
    ctx.quadtk("eval", run / "checkpoints" / "last.pt", "--device", "cuda", "--frames", "4", "--out", report, "--quiet")
    ev = json.loads(report.read_text())
    return (f"{TRAIN_STEPS} steps (data generated first) in {seconds:.0f} s, {summary['seconds'] / TRAIN_STEPS:.2f} s/step "
            f"with set-up; loss {losses[0]:.3f} -> {losses[-1]:.3f}; eval on CUDA: IoU {ev['iou']:.3f}, "
            f"{1000 * ev['latency_s']:.0f} ms/frame, peak CUDA {ev['peak_memory_mb']:.0f} MB")


def stage_torchrun(ctx: Context) -> str:
    launch = [ctx.python, "-m", "torch.distributed.run", "--nproc-per-node", "1", "--master-port", "29561"]
    r = _last_json(ctx.run([*launch, "-m", "benchmarks.gpu_check", "--worker", "nccl"]))
    run = ctx.work / "torchrun"
    ctx.run([*launch, "-m", "quadtk_cli", "train", "--config", _train_config(ctx, 4, "torchrun"), "--out", str(run),
             "--quiet"])
    summary = json.loads((run / "summary.json").read_text())
    if summary["step"] != 4:
        raise StageError(f"quadtk train under torchrun stopped at step {summary['step']}")
    return (f"NCCL group ({r['backend']}), DDP on cuda:0, {r['steps']} steps, loss {r['loss']:.3f}, all-reduce ok; "
            f"`quadtk train` under torchrun: 4 steps")


def stage_fit(ctx: Context) -> str:
    got = {}
    for device in ("cuda", "cpu"):
        out = ctx.work / f"fit-{device}"
        t0 = time.monotonic()
        ctx.quadtk("fit", "--device", device, "--out", out, "--force", "--quiet")
        m = json.loads((out / "metrics.json").read_text())
        got[device] = (m["iou"], m["miou"], time.monotonic() - t0)
    (ci, cm, cs), (pi, pm, ps) = got["cuda"], got["cpu"]
    text = (f"CUDA: IoU {ci:.4f} mIoU {cm:.4f} in {cs:.0f} s; CPU ({ctx.env.get('QUADTK_THREADS')} threads): "
            f"IoU {pi:.4f} mIoU {pm:.4f} in {ps:.0f} s")
    if abs(ci - pi) > 0.01 or abs(cm - pm) > 0.02:
        raise StageError("the CUDA fit is off the CPU's: " + text)
    return text


STAGES: list[tuple[str, float, Callable[[Context], str]]] = [
    ("cuda tests", 200, stage_cuda_tests),
    ("mixture op", 120, stage_mixture),
    ("bench_model", 200, stage_bench_model),
    ("train tiny", 200, stage_train),
    ("torchrun", 150, stage_torchrun),
    ("fit", 200, stage_fit),
]


def run_stages(stages, ctx: Context) -> tuple[list[list[str]], bool]:
    """Run every stage (each within its own timeout and the overall deadline); table rows and
    whether all passed."""
    rows, ok = [], True
    for name, timeout, fn in stages:
        t0 = time.monotonic()
        ctx.stage_deadline = t0 + timeout
        try:
            result, figures = "ok", fn(ctx)
        except StageError as e:
            result, figures = "FAILED", str(e)
        except Exception as e:  # noqa: BLE001 - a broken stage is a failed stage; the others still run
            result, figures = "FAILED", f"{type(e).__name__}: {e}".splitlines()[0]
        ok = ok and result == "ok"
        rows.append([name, result, f"{time.monotonic() - t0:.0f}", figures])
    return rows, ok


def table(rows: list[list[str]]) -> str:
    lines = ["| stage | result | seconds | figures |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(cell.replace("|", "/") for cell in r) + " |" for r in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# workers (run in their own processes)


def worker_mixture() -> dict:
    import torch

    from quadtk import GridSpec, superquadric_mixture
    from quadtk.core.random import random_superquadrics
    from quadtk.ops import runtime
    from tests.test_mixture import run, scene

    runtime.prefer("cuda")
    worst_p = worst_g = 0.0
    for shape in ("superquadric", "gaussian"):
        sq = scene(torch.float32).to("cuda")
        if shape == "gaussian":
            sq = sq.replace(eps1=torch.ones_like(sq.eps1), eps2=torch.ones_like(sq.eps2))
        twin, g_twin = run(sq, "torch")
        out, g = run(sq, "taichi")
        if runtime.initialized_arch() != "cuda" or out.probs.device.type != "cuda":
            raise RuntimeError(f"Taichi ran on {runtime.initialized_arch()}, not CUDA")
        torch.testing.assert_close(out.probs, twin.probs, atol=3e-5, rtol=1e-4, msg=lambda m: f"{shape} probs: {m}")
        worst_p = max(worst_p, (out.probs - twin.probs).abs().max().item())
        for k in g_twin:
            scale = max(g_twin[k].abs().max().item(), 1.0)
            err = (g[k] - g_twin[k]).abs().max().item() / scale
            if not err <= 2e-5:
                raise RuntimeError(f"{shape}: gradient of {k} differs by {err:.2e} (relative) from the twin's")
            worst_g = max(worst_g, err)
    grid = GridSpec.surroundocc()
    big = random_superquadrics(1600, grid, seed=0, dtype=torch.float32, scale_range=(0.3, 2.0)).to("cuda")
    times = {}
    for backend in ("taichi", "torch"):
        runs = []
        for _ in range(3):
            sq = big.map(lambda t: t.detach().clone().requires_grad_(True))
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = superquadric_mixture(sq, grid, backend=backend)
            (out.occupancy.sum() + out.probs[:, :17].sum()).backward()
            torch.cuda.synchronize()
            runs.append(time.perf_counter() - t0)
        times[backend] = 1000 * sorted(runs)[1]  # the median of three (the first compiles)
    return {"probs": worst_p, "grads": worst_g, "taichi_ms": times["taichi"], "twin_ms": times["torch"]}


def worker_nccl() -> dict:
    import torch
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    from quadtk.model import QuadricFormer
    from quadtk.parallel import select_device
    from quadtk.train.distributed import DATA_WAIT
    from tests.test_model_quadricformer import micro, random_labels, rig_inputs

    device = select_device("cuda")
    dist.init_process_group(backend="nccl")
    wait = dist.new_group(backend="gloo", timeout=DATA_WAIT)
    try:
        torch.manual_seed(0)
        model = QuadricFormer(micro()).to(device)
        ddp = DistributedDataParallel(model, device_ids=[0])
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        images, l2i = (t.to(device) for t in rig_inputs(1))
        labels = random_labels(1).to(device)
        for _ in range(2):
            loss = model.loss(ddp(images, l2i), labels)["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
        total = torch.ones(1, device=device)
        dist.all_reduce(total)
        dist.barrier(group=wait)
        if total.item() != dist.get_world_size():
            raise RuntimeError(f"all-reduce gave {total.item()}")
        return {"backend": dist.get_backend(), "steps": 2, "loss": loss.item()}
    finally:
        dist.destroy_process_group()


WORKERS = {"mixture": worker_mixture, "nccl": worker_nccl}


def gpu_missing() -> str | None:
    """Why there is nothing to check here (one line), or None when torch sees an NVIDIA GPU."""
    import torch

    if not torch.cuda.is_available():
        seen = os.environ.get("CUDA_VISIBLE_DEVICES")
        return ("gpu_check: no NVIDIA GPU visible to torch (torch.cuda.is_available() is False"
                + (f", CUDA_VISIBLE_DEVICES={seen!r}" if seen is not None else "") + "); nothing to check")
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget", type=float, default=BUDGET_S, help="seconds for the whole check (default 480)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the runs' outputs in this folder")
    ap.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(WORKERS[args.worker]()))
        return 0
    why = gpu_missing()
    if why:
        print(why)
        return 0
    env = dict(os.environ)
    env.setdefault("QUADTK_THREADS", str(len(os.sched_getaffinity(0))))
    with tempfile.TemporaryDirectory(prefix="quadtk-gpu-check-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        ctx = Context(work=work, deadline=time.monotonic() + args.budget, env=env)
        t0 = time.monotonic()
        rows, ok = run_stages(STAGES, ctx)
    print(table(rows))
    print(f"\ngpu_check: {'all stages passed' if ok else 'FAILED'} in {time.monotonic() - t0:.0f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
