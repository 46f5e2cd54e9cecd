"""The training loop: set-up, then a short loop over its parts.

The parts: :class:`~.step.TrainStep` (forward, loss, backward, clip, optimizer step),
:class:`~.checkpoint.Checkpointer` (which checkpoint to continue from, restoring it, ``last.pt``
with its numbered copies, ``best.pt``), :class:`Validation` (scores every ``val_every`` steps,
the best kept), :class:`MetricsLogger` (``metrics.jsonl``, TensorBoard, progress) and
:class:`Leave` (when this call stops: the schedule's end, ``until_step``, the time limit or
SIGTERM). A run folder::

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

A call leaves early, with a checkpoint, at ``until_step`` (a step of the ``steps`` schedule,
which is not shortened), after the first step that ends ``time_limit_s`` seconds into the call,
or when SIGTERM arrives (what ``kill``, batch schedulers and ``torchrun`` send to stop a job): at
the end of the step in progress; every rank leaves at the same step. Ctrl-C (SIGINT) writes a
checkpoint of the last finished step and re-raises.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator

import torch
from torch.utils.data import DataLoader

from ..data import OccupancyDataset, collate_occupancy
from ..io.atomic import atomic_path
from ..model import QuadricFormer
from .checkpoint import Checkpointer, Progress, RunError, check_config
from .config import TrainConfig
from .distributed import Dist, parameter_checksum, ranks_agree, setup, teardown, wait_for_main
from .evaluate import EvalResult, evaluate, model_predictor
from .frames import FrameOrder, SeededAugment, open_dataset, resolve_splits
from .step import StepResult, TrainStep, build_optimizer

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


def train(cfg: TrainConfig, run_dir, *, resume=None, until_step: int | None = None, time_limit_s: float | None = None,
          on_step: Callable[[dict], None] | None = None, log: Callable[[str], None] = print) -> TrainResult:
    """Train (or continue training) in ``run_dir``.

    Args:
        cfg: the settings.
        run_dir: the run folder (module docstring).
        resume: continue from this checkpoint (None: from the folder's newest, if it has one).
        until_step: leave, with a checkpoint, once the run reaches this step of its
            ``cfg.steps`` schedule (the schedule is not shortened, unlike a smaller ``cfg.steps``;
            a run already there takes no step). None: run the schedule to its end.
        time_limit_s: leave, with a checkpoint, after the first step that ends this many seconds
            into the call (for a job with a wall-clock limit; the same call later continues).
        on_step: called on rank 0 after every step with ``{"step", "steps", "loss", "lr",
            "frames_per_s"}`` (for progress bars).
        log: where one-line messages go (rank 0).
    Raises:
        RunError / CheckpointError: a run that cannot start or continue (one line).
        ValueError: ``until_step`` < 1 or ``time_limit_s`` <= 0.
    """
    if until_step is not None and until_step < 1:
        raise ValueError(f"until_step must be >= 1, got {until_step}")
    if time_limit_s is not None and not time_limit_s > 0:
        raise ValueError(f"time_limit_s must be > 0, got {time_limit_s}")
    t_start = time.perf_counter()
    dist = setup(cfg.device)
    try:
        say = log if dist.main else (lambda m: None)
        trainer = _Trainer(resolve_model_config(cfg, say, dist), Path(run_dir), dist, resume, on_step, say)
        end = cfg.steps if until_step is None else min(cfg.steps, max(trainer.progress.step, until_step))
        return trainer.run(Leave(end, time_limit_s, t_start, dist), t_start)
    finally:
        teardown(dist)


def resolve_model_config(cfg: TrainConfig, log: Callable[[str], None] = print, dist: Dist | None = None) -> TrainConfig:
    """Fill in what the settings leave to the data: the anchors' P when read from a file (``num = 0``)."""
    a = cfg.model.anchors
    if a.init == "file" and a.num == 0:
        from ..io import load_primitives

        sq, _, _ = load_primitives(a.file)
        n = sq.batch_size * sq.num_primitives
        cfg = replace(cfg, model=replace(cfg.model, anchors=replace(a, num=n)))
    return cfg


class Leave:
    """When a call leaves the loop, with a checkpoint: at step ``end``, after the first step that
    ends ``time_limit_s`` seconds after ``t_start``, or at the end of the step in progress once
    SIGTERM has arrived. Used as a context manager (on the main thread), it turns SIGTERM into
    that request instead of the end of the process."""

    def __init__(self, end: int, time_limit_s: float | None, t_start: float, dist: Dist):
        self.end, self.time_limit_s, self.t_start, self.dist = end, time_limit_s, t_start, dist
        self.sigterm = False  # SIGTERM arrived in this process
        self.signalled = False  # left before ``end`` because SIGTERM arrived (in any process)
        self._previous = None

    def __enter__(self) -> "Leave":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._on_signal)
        return self

    def _on_signal(self, signum, frame) -> None:
        self.sigterm = True

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)

    def now(self, step: int) -> bool:
        """Whether to leave after ``step``; every rank gets the same answer (under torchrun this is
        a collective call: every rank makes it after every step)."""
        timed_out = self.time_limit_s is not None and time.perf_counter() - self.t_start >= self.time_limit_s
        flags = [float(self.sigterm), float(timed_out)]
        if self.dist.enabled:
            flag = torch.tensor(flags, device=self.dist.device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            flags = flag.tolist()
        self.signalled = bool(flags[0]) and step < self.end
        return step == self.end or self.signalled or bool(flags[1])


class MetricsLogger:
    """Rank 0's logs (nothing on other ranks): ``metrics.jsonl`` (a record every ``log_every``
    steps and per validation), TensorBoard scalars, the ``on_step`` callback and one-line
    messages. ``resume_step``: the step a resumed run continues from (later records are dropped)."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, dist: Dist, resume_step: int | None,
                 on_step: Callable[[dict], None] | None, log: Callable[[str], None]):
        self.path = run_dir / "metrics.jsonl"
        self.active, self.on_step, self.log = dist.main, on_step, log
        self.steps, self.log_every = cfg.steps, cfg.log_every
        self.per_step = cfg.batch_size * cfg.optim.accumulate * dist.world_size
        self.t_log, self.frames_since = time.perf_counter(), 0
        self.tb = None
        if not self.active:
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

    def step(self, progress: Progress, res: StepResult) -> None:
        """After an optimizer step: the callback, and a record every ``log_every`` steps and at the last."""
        step = progress.step
        self.frames_since += self.per_step
        if self.active and self.on_step:
            fps = self.frames_since / max(time.perf_counter() - self.t_log, 1e-9)
            self.on_step({"step": step, "steps": self.steps, "loss": res.loss, "lr": res.lr, "frames_per_s": fps})
        if self.log_every and (step % self.log_every == 0 or step == self.steps):
            fps = self.frames_since / max(time.perf_counter() - self.t_log, 1e-9)
            rec = {"step": step, "loss": res.loss, "layers": res.layers, "lr": res.lr, "frames_per_s": fps,
                   "epoch": progress.epoch, "time": time.time(), **({"rays": res.rays} if res.rays else {}),
                   **({"teacher": res.teacher} if res.teacher is not None else {})}
            self.write(rec, {"train/loss": res.loss, "train/lr": res.lr, "train/frames_per_s": fps,
                             **{f"train/ray_{k}": v for k, v in res.rays.items()},
                             **({"train/teacher": res.teacher} if res.teacher is not None else {})})
            self.t_log, self.frames_since = time.perf_counter(), 0

    def validation(self, step: int, res: EvalResult) -> None:
        self.write({"step": step, "val": res.to_dict()}, {"val/iou": res.metrics.iou, "val/miou": res.metrics.miou})
        self.log(f"step {step}: val IoU {res.metrics.iou:.4f} mIoU {res.metrics.miou:.4f} ({res.frames} frames, "
                 f"{res.latency_s:.3f} s/frame)")

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


class Validation:
    """Scores on the validation frames (the first ``data.val_frames``; every rank its share)
    every ``val_every`` steps and at the schedule's last step; remembers the best mIoU."""

    def __init__(self, dataset: OccupancyDataset, cfg: TrainConfig, dist: Dist):
        self.dataset, self.dist = dataset, dist
        self.every, self.steps, self.limit = cfg.val_every, cfg.steps, cfg.data.val_frames

    def due(self, step: int) -> bool:
        return bool(self.every and step % self.every == 0) or step == self.steps

    def __call__(self, model: QuadricFormer, progress: Progress) -> tuple[EvalResult, bool]:
        """``(scores, whether they are the best so far)``; the best is kept in ``progress.best``."""
        model.eval()
        res = evaluate(model_predictor(model, self.dist.device), self.dataset, dist=self.dist, frames=self.limit,
                       device=self.dist.device)
        model.train()
        better = progress.best is None or res.metrics.miou > progress.best["miou"]
        if better:
            progress.best = {"miou": res.metrics.miou, "iou": res.metrics.iou, "step": progress.step}
        return res, better


def _check_folder_settings(run_dir: Path, cfg: TrainConfig) -> None:
    """Refuse settings that differ from those the run folder was started with (its ``config.json``)."""
    path = run_dir / "config.json"
    if path.exists():
        try:
            stored = TrainConfig.from_file(path, stored=True)
        except ValueError as e:
            raise RunError(f"{path}: cannot read the run's settings ({e})") from None
        check_config(path, stored, cfg)


def _open_frames(cfg: TrainConfig, dist: Dist, log) -> tuple[SeededAugment, OccupancyDataset]:
    """The training frames (augmented) and the validation frames; rank 0 generates the synthetic
    dataset if needed while the others wait. Refuses frames on another grid than the model's."""
    if dist.main:
        splits = resolve_splits(cfg.data, cfg.model.grid, log=log)
    wait_for_main(dist)
    if not dist.main:
        splits = resolve_splits(cfg.data, cfg.model.grid, log=lambda m: None)
    train_set = SeededAugment(open_dataset(splits[0], cfg.data, cfg.model.image_size), cfg.model.image_size, cfg.seed,
                              cfg.data.augment)
    val_set = open_dataset(splits[1], cfg.data, cfg.model.image_size)
    want = cfg.model.grid
    for ds, what in ((train_set.base, "training"), (val_set, "validation")):
        grid = ds.ground_truth(0).grid
        if grid != want:
            raise RunError(f"{ds.infos_path}: the {what} frames' grid {grid.shape} at {grid.origin} differs from the "
                           f"model's grid {want.shape} at {want.origin}; set model.grid")
    return train_set, val_set


def _check_teachers(cfg: TrainConfig, train_set: OccupancyDataset) -> None:
    """Every training frame has its teacher fit, or the run does not start (one line)."""
    from .teacher import TeacherError, TeacherStore

    try:
        store = TeacherStore(cfg.teacher.folder)
    except TeacherError as e:
        raise RunError(str(e)) from None
    missing = store.missing(str(fr["token"]) for _, fr in train_set.frames)
    if missing:
        raise RunError(f"{store.folder}: {len(missing)} of {len(train_set)} training frames have no teacher fit "
                       f"(first: {missing[0]}); fit them with `quadtk teachers --config <settings>`")


class _Trainer:
    """A run's parts, set up in the run folder (restored from a checkpoint when it has one), and
    the loop that calls them."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, dist: Dist, resume, on_step, log):
        self.cfg, self.run_dir, self.dist, self.log = cfg, run_dir, dist, log
        run_dir.mkdir(parents=True, exist_ok=True)
        _check_folder_settings(run_dir, cfg)
        self.checkpointer = Checkpointer(run_dir, cfg, dist)
        found = self.checkpointer.load(resume)
        if dist.main and not (run_dir / "config.json").exists():
            cfg.save(run_dir / "config.json", overwrite=False)
        self.train_set, val_set = _open_frames(cfg, dist, log)
        if cfg.teacher.weight > 0:
            _check_teachers(cfg, self.train_set.base)
        per_step = cfg.batch_size * cfg.optim.accumulate * dist.world_size
        self.order = FrameOrder(len(self.train_set), cfg.seed, per_step, dist.rank, dist.world_size)

        torch.manual_seed(cfg.seed)
        self.model = QuadricFormer(cfg.model, pretrained=found is None).to(dist.device)
        if self.model.weights_report is not None:
            log(str(self.model.weights_report))
        optimizer, scheduler = build_optimizer(self.model, cfg)
        self.parts = {"model": self.model, "optimizer": optimizer, "scheduler": scheduler}
        self.progress = Progress()
        if found is not None:
            self.progress = self.checkpointer.restore(found[0], self.parts, found[1])
            log(f"continuing {run_dir} from {found[1].name} at step {self.progress.step}")
        self.train_step = TrainStep(self.model, optimizer, scheduler, cfg, dist)
        self.validation = Validation(val_set, cfg, dist)
        self.metrics = MetricsLogger(run_dir, cfg, dist, None if found is None else self.progress.step, on_step, log)

    def run(self, leave: Leave, t_start: float) -> TrainResult:
        """Steps until ``leave`` says so, then the summary."""
        cfg, p = self.cfg, self.progress
        self.model.train()
        sampler = list(self.order.micro_batches(p.epoch, p.position, leave.end - p.step, cfg.batch_size))
        loader = DataLoader(self.train_set, batch_sampler=sampler, num_workers=cfg.data.workers,
                            collate_fn=collate_occupancy)
        batches = iter(loader)
        try:
            with leave:
                losses, final = self._loop(batches, leave)
        finally:
            self.metrics.close()
            del batches, loader  # stops the workers
        return self._finish(losses, final, leave.signalled, t_start)

    def _loop(self, batches: Iterator[dict], leave: Leave) -> tuple[list[float], dict | None]:
        """The loop: a step, its logs, a validation and a checkpoint when due; ``(losses, last validation)``."""
        p, cfg = self.progress, self.cfg
        losses, final = [], None
        try:
            while p.step < leave.end:
                res = self.train_step(batches, p.step + 1)
                p.step += 1
                p.epoch, p.position = self.order.advance(p.epoch, p.position)
                losses.append(res.loss)
                self.metrics.step(p, res)
                leaving = leave.now(p.step)
                if self.validation.due(p.step):
                    scores, better = self.validation(self.model, p)
                    self.metrics.validation(p.step, scores)
                    final = scores.to_dict()
                    if better:
                        self.checkpointer.save_best(p, self.parts)
                if (cfg.ckpt_every and p.step % cfg.ckpt_every == 0) or p.step == cfg.steps or leaving:
                    self.checkpointer.save(p, self.parts)
                if leaving:
                    break
        except KeyboardInterrupt:
            self.checkpointer.save(p, self.parts)
            self.log(f"interrupted: checkpoint at step {p.step} written; continue with the same command")
            raise
        return losses, final

    def _finish(self, losses: list[float], final: dict | None, signalled: bool, t_start: float) -> TrainResult:
        """Check that the ranks agree and write ``summary.json``."""
        p, dist = self.progress, self.dist
        in_sync = ranks_agree(parameter_checksum(self.model), dist)
        if signalled:
            self.log(f"stopped by SIGTERM: checkpoint at step {p.step} written; continue with the same command")
        result = TrainResult(self.run_dir, p.step, losses, p.best, final, in_sync, time.perf_counter() - t_start, signalled)
        if dist.main:
            summary = {"step": p.step, "steps": self.cfg.steps, "best": p.best, "final": final, "ranks_in_sync": in_sync,
                       "world_size": dist.world_size, "seconds": result.seconds}
            with atomic_path(self.run_dir / "summary.json", overwrite=True) as tmp:
                tmp.write_text(json.dumps(summary, indent=2) + "\n")
        return result
