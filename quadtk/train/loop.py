"""The training loop, top to bottom: set-up, resume, steps, logs, validation, checkpoints.

A run folder::

    RUN/config.json              the settings (written once; a resumed run must match them)
    RUN/checkpoints/last.pt      the newest checkpoint (every ``ckpt_every`` steps and at the end)
    RUN/checkpoints/step-NNNNNN.pt   the ``keep_checkpoints`` newest numbered copies
    RUN/checkpoints/best.pt      the checkpoint of the best validation mIoU
    RUN/metrics.jsonl            one JSON line per logged step and per validation
    RUN/tb/                      TensorBoard scalars (``tensorboard --logdir RUN/tb``)
    RUN/summary.json             the last step, best and final validation, ranks in sync

:func:`train` on a folder that holds a checkpoint continues from it: model, optimizer,
schedule, every random generator and the data position are restored, so the losses of the
continued run equal those of an uninterrupted one (single process; tested). Steps after the
checkpoint that were logged before a crash are dropped from ``metrics.jsonl`` and redone.
Under ``torchrun`` every rank runs this function; rank 0 alone writes.

SIGTERM (what ``kill``, batch schedulers and ``torchrun`` send to stop a job) asks the run to
leave at the end of the step in progress, with a checkpoint; every rank leaves at the same
step. Ctrl-C (SIGINT) writes a checkpoint of the last finished step and re-raises.
"""

from __future__ import annotations

import json
import math
import shutil
import signal
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import torch
from torch.utils.data import DataLoader

from ..io.atomic import atomic_path
from ..model import QuadricFormer
from .checkpoint import (CheckpointError, check_config, latest, load_checkpoint, numbered_checkpoints, prune_numbered,
                         rng_state, save_checkpoint, set_rng_state)
from .config import TrainConfig
from .data import FrameOrder, SeededAugment, open_dataset, resolve_splits
from .distributed import Dist, parameter_checksum, ranks_agree, setup, teardown, wait_for_main
from .evaluate import evaluate, model_predictor


class RunError(ValueError):
    """A run that cannot start or continue (settings, data, checkpoints); one line."""


@dataclass
class TrainResult:
    """What :func:`train` returns (on every rank)."""

    run_dir: Path
    step: int
    losses: list[float]
    best: dict | None
    final: dict | None
    ranks_in_sync: bool
    seconds: float
    stopped_by_signal: bool = False  # left early on SIGTERM (a checkpoint of ``step`` was written)


class _StopRequest:
    """Between :meth:`install` and :meth:`restore` (on the main thread), SIGTERM sets
    :attr:`received` instead of ending the process, so the loop can finish its step and write a
    checkpoint."""

    def __init__(self):
        self.received = False
        self._previous = None

    @classmethod
    def install(cls) -> "_StopRequest":
        req = cls()
        if threading.current_thread() is threading.main_thread():
            req._previous = signal.signal(signal.SIGTERM, req._on_signal)
        return req

    def _on_signal(self, signum, frame) -> None:
        self.received = True

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


def lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    """Linear warm-up from 1 % to the peak, then cosine to ``min_lr`` (factor of the peak lr)."""
    o = cfg.optim
    floor = o.min_lr / o.lr

    def f(step: int) -> float:
        if o.warmup and step < o.warmup:
            return 0.01 + 0.99 * step / o.warmup
        span = max(1, cfg.steps - o.warmup)
        t = min(1.0, (step - o.warmup) / span)
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * t))

    return f


def build_optimizer(model: QuadricFormer, cfg: TrainConfig):
    groups = model.parameter_groups()
    mult = cfg.model.backbone.lr_mult
    params = [{"params": groups["other"], "lr": cfg.optim.lr}]
    if groups["backbone"] and mult > 0:
        params.append({"params": groups["backbone"], "lr": cfg.optim.lr * mult})
    opt = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    return opt, sched


def resolve_model_config(cfg: TrainConfig) -> TrainConfig:
    """Fill in what the settings leave to the data: the anchors' P when read from a file (``num = 0``)."""
    a = cfg.model.anchors
    if a.init == "file" and a.num == 0:
        from ..io import load_primitives

        sq, _, _ = load_primitives(a.file)
        n = sq.batch_size * sq.num_primitives
        cfg = replace(cfg, model=replace(cfg.model, anchors=replace(a, num=n)))
    return cfg


class _Writer:
    """Rank 0's logs: ``metrics.jsonl`` and TensorBoard (nothing on other ranks)."""

    def __init__(self, run_dir: Path, active: bool, resume_step: int | None):
        self.path = run_dir / "metrics.jsonl"
        self.active = active
        self.tb = None
        if not active:
            return
        if resume_step is not None and self.path.exists():  # drop records of steps that are redone
            keep = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            with atomic_path(self.path, overwrite=True) as tmp:
                tmp.write_text("".join(k + "\n" for k in keep))
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=None if resume_step is None else resume_step + 1)

    def write(self, record: dict, scalars: dict[str, float]) -> None:
        if not self.active:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        for k, v in scalars.items():
            if v is not None and math.isfinite(v):
                self.tb.add_scalar(k, v, record["step"])
        self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _prepare_run(run_dir: Path, cfg: TrainConfig, resume, dist: Dist) -> tuple[dict | None, Path | None]:
    """Check the folder's settings and pick the checkpoint to continue from (or None)."""
    cfg_path = run_dir / "config.json"
    ckpt_dir = run_dir / "checkpoints"
    if cfg_path.exists():
        try:
            stored = TrainConfig.from_file(cfg_path)
        except ValueError as e:
            raise RunError(f"{cfg_path}: cannot read the run's settings ({e})") from None
        check_config(cfg_path, stored, cfg)
    path = Path(resume) if resume not in (None, True, False, "auto") else (latest(ckpt_dir) if resume is not False else None)
    if resume is False and path is None and latest(ckpt_dir) is not None:
        raise RunError(f"{run_dir} already holds a run; continue it (leave out --no-resume) or use another --out")
    if path is None:
        return None, None
    try:
        ckpt = load_checkpoint(path)
    except CheckpointError as e:
        older = [p for _, p in numbered_checkpoints(ckpt_dir) if p != path]
        hint = f"; resume from an older one with --resume {older[-1]}" if older else ""
        raise RunError(f"{e}{hint}") from None
    check_config(path, ckpt["train_config"], cfg)
    if ckpt.get("world_size", 1) != dist.world_size:
        raise RunError(f"{path}: written by {ckpt.get('world_size', 1)} processes, resumed with {dist.world_size}; "
                       "the data order would change")
    return ckpt, path


def train(cfg: TrainConfig, run_dir, *, resume=None, stop_after: int | None = None, until_step: int | None = None,
          time_limit_s: float | None = None, on_step: Callable[[dict], None] | None = None, log: Callable[[str], None] = print) -> TrainResult:
    """Train (or continue training) in ``run_dir``.

    Args:
        cfg: the settings.
        run_dir: the run folder (module docstring).
        resume: None / "auto": continue from the folder's newest checkpoint if it has one;
            a path: continue from that checkpoint; False: refuse a folder that holds a run.
        stop_after: leave after this many steps of this call (a checkpoint is written first).
        until_step: leave once the run reaches this step of its ``cfg.steps`` schedule (likewise;
            the schedule is not shortened, unlike a smaller ``cfg.steps``).
        time_limit_s: leave after the first step that ends this many seconds into the call
            (likewise with a checkpoint).
        on_step: called on rank 0 after every step with ``{"step", "steps", "loss", "lr",
            "frames_per_s"}`` (for progress bars).
        log: where one-line messages go (rank 0).
    Raises:
        RunError / CheckpointError: a run that cannot start or continue (one line).
    """
    t_start = time.perf_counter()
    dist = setup(cfg.device)
    try:
        return _train(cfg, Path(run_dir), dist, resume, stop_after, until_step, time_limit_s, on_step,
                      log if dist.main else (lambda m: None), t_start)
    finally:
        teardown(dist)


def _train(cfg, run_dir, dist, resume, stop_after, until_step, time_limit_s, on_step, log, t_start) -> TrainResult:
    from ..data import collate_occupancy
    cfg = resolve_model_config(cfg)
    device = dist.device
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt, ckpt_path = _prepare_run(run_dir, cfg, resume, dist)
    if dist.main and not (run_dir / "config.json").exists():
        cfg.save(run_dir / "config.json", overwrite=False)

    # data: rank 0 generates the synthetic dataset if needed, the others wait for it
    if dist.main:
        splits = resolve_splits(cfg.data, cfg.model.head.grid, log=log)
    wait_for_main(dist)
    if not dist.main:
        splits = resolve_splits(cfg.data, cfg.model.head.grid, log=lambda m: None)
    train_set = SeededAugment(open_dataset(splits[0], cfg.data, cfg.model.image_size, transform=None),
                              cfg.model.image_size, cfg.seed, cfg.data.augment)
    val_set = open_dataset(splits[1], cfg.data, cfg.model.image_size)
    for ds, what in ((train_set.base, "training"), (val_set, "validation")):
        grid = ds.ground_truth(0).grid
        if grid != cfg.model.head.grid:
            raise RunError(f"{ds.infos_path}: the {what} frames' grid {grid.shape} at {grid.origin} differs from the "
                           f"model's head grid {cfg.model.head.grid.shape} at {cfg.model.head.grid.origin}; set model.head.grid")
    per_step = cfg.batch_size * cfg.optim.accumulate * dist.world_size
    order = FrameOrder(len(train_set), cfg.seed, per_step, dist.rank, dist.world_size)

    torch.manual_seed(cfg.seed)
    model = QuadricFormer(cfg.model, pretrained=ckpt is None).to(device)
    if model.weights_report is not None:
        log(str(model.weights_report))
    opt, sched = build_optimizer(model, cfg)
    step, epoch, pos, best = 0, 0, 0, None
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        try:
            opt.load_state_dict(ckpt["optimizer"])
        except ValueError as e:  # parameter groups of another size: written by another model layout
            raise RunError(f"{ckpt_path}: its optimizer state does not fit the model's parameters ({e}); "
                           "use another --out folder to start a new run") from None
        sched.load_state_dict(ckpt["scheduler"])
        set_rng_state(ckpt["rng"])
        step, epoch, pos, best = ckpt["step"], ckpt["epoch"], ckpt["position"], ckpt.get("best")
        log(f"continuing {run_dir} from {ckpt_path.name} at step {step}")
    ddp = model
    if dist.enabled:
        from torch.nn.parallel import DistributedDataParallel

        ddp = DistributedDataParallel(model, device_ids=[0] if device == "cuda" else None)
    writer = _Writer(run_dir, dist.main, step if ckpt is not None else None)
    ckpt_dir = run_dir / "checkpoints"

    def state() -> dict:
        return {"step": step, "epoch": epoch, "position": pos, "config": cfg.to_dict(), "model": model.state_dict(),
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "rng": rng_state(), "best": best,
                "world_size": dist.world_size}

    def checkpoint() -> None:
        if not dist.main:
            return
        last = save_checkpoint(ckpt_dir / "last.pt", state())
        if cfg.keep_checkpoints:
            with atomic_path(ckpt_dir / f"step-{step:06d}.pt", overwrite=True) as tmp:
                shutil.copyfile(last, tmp)
            prune_numbered(ckpt_dir, cfg.keep_checkpoints)

    def validate() -> dict:
        nonlocal best
        model.eval()
        res = evaluate(model_predictor(model, device), val_set, dist=dist, frames=cfg.data.val_frames, device=device)
        model.train()
        rec = {"step": step, "val": res.to_dict()}
        writer.write(rec, {"val/iou": res.metrics.iou, "val/miou": res.metrics.miou})
        log(f"step {step}: val IoU {res.metrics.iou:.4f} mIoU {res.metrics.miou:.4f} ({res.frames} frames, "
            f"{res.latency_s:.3f} s/frame)")
        if best is None or res.metrics.miou > best["miou"]:
            best = {"miou": res.metrics.miou, "iou": res.metrics.iou, "step": step}
            if dist.main:
                save_checkpoint(ckpt_dir / "best.pt", state())
        return rec["val"]

    losses, final = [], None
    model.train()
    t_log, frames_since = time.perf_counter(), 0
    end = cfg.steps  # the step this call leaves at (with a checkpoint)
    if stop_after:
        end = min(end, step + stop_after)
    if until_step is not None:
        end = min(end, max(step, until_step))
    remaining = end - step
    loader = DataLoader(train_set, batch_sampler=list(order.micro_batches(epoch, pos, remaining, cfg.batch_size)),
                        num_workers=cfg.data.workers, collate_fn=collate_occupancy)
    batches = iter(loader)
    n_micro = cfg.optim.accumulate
    signalled = False
    stop = _StopRequest.install()
    try:
        while step < end:
            total, layer_terms = 0.0, None
            for m in range(n_micro):
                batch = next(batches)
                sync = nullcontext() if (not dist.enabled or m == n_micro - 1) else ddp.no_sync()
                with sync:
                    out = ddp(batch["images"].to(device), batch["lidar2img"].to(device))
                    mask = None if batch["mask"] is None else batch["mask"].to(device)
                    L = model.loss(out, batch["labels"].to(device), mask)
                    (L["loss"] / n_micro).backward()
                total += float(L["loss"].detach()) / n_micro
                terms = torch.stack(L["layers"]) / n_micro
                layer_terms = terms if layer_terms is None else layer_terms + terms
            if not math.isfinite(total):
                raise FloatingPointError(f"step {step + 1}: the loss is {total}; stopping (last checkpoint kept)")
            if cfg.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            opt.step()
            sched.step()
            opt.zero_grad(set_to_none=True)
            step += 1
            epoch, pos = order.advance(epoch, pos)
            if dist.enabled:
                t = torch.tensor([total], dtype=torch.float64, device=device)
                torch.distributed.all_reduce(t)
                total = float(t) / dist.world_size
            losses.append(total)
            frames_since += per_step
            lr = opt.param_groups[0]["lr"]
            if dist.main and on_step:
                dt = max(time.perf_counter() - t_log, 1e-9)
                on_step({"step": step, "steps": cfg.steps, "loss": total, "lr": lr, "frames_per_s": frames_since / dt})
            if cfg.log_every and (step % cfg.log_every == 0 or step == cfg.steps):
                dt = max(time.perf_counter() - t_log, 1e-9)
                rec = {"step": step, "loss": total, "layers": [float(v) for v in layer_terms], "lr": lr,
                       "frames_per_s": frames_since / dt, "epoch": epoch, "time": time.time()}
                writer.write(rec, {"train/loss": total, "train/lr": lr, "train/frames_per_s": rec["frames_per_s"]})
                t_log, frames_since = time.perf_counter(), 0
            last_step = step == cfg.steps
            leaving = step == end
            flags = [float(stop.received), float(time_limit_s is not None and time.perf_counter() - t_start >= time_limit_s)]
            if dist.enabled:  # every rank leaves at the same step
                flag = torch.tensor(flags, device=device)
                torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
                flags = flag.tolist()
            signalled = bool(flags[0]) and step < end
            leaving = leaving or signalled or bool(flags[1])
            if (cfg.val_every and step % cfg.val_every == 0) or last_step:
                final = validate()
            if (cfg.ckpt_every and step % cfg.ckpt_every == 0) or last_step or leaving:
                checkpoint()
            if leaving:
                break
    except KeyboardInterrupt:
        checkpoint()
        log(f"interrupted: checkpoint at step {step} written; continue with the same command")
        raise
    finally:
        stop.restore()
        writer.close()
        del batches, loader  # stops the workers
    in_sync = ranks_agree(parameter_checksum(model), dist)
    if signalled:
        log(f"stopped by SIGTERM: checkpoint at step {step} written; continue with the same command")
    result = TrainResult(run_dir, step, losses, best, final, in_sync, time.perf_counter() - t_start, signalled)
    if dist.main:
        summary = {"step": step, "steps": cfg.steps, "best": best, "final": final, "ranks_in_sync": in_sync,
                   "world_size": dist.world_size, "seconds": result.seconds}
        with atomic_path(run_dir / "summary.json", overwrite=True) as tmp:
            tmp.write_text(json.dumps(summary, indent=2) + "\n")
    return result
