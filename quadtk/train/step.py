"""One optimizer step of the training loop: forward, loss, backward, clip, step.

:class:`TrainStep` owns the network (wrapped in ``DistributedDataParallel`` under torchrun), the
AdamW optimizer and the learning-rate schedule. A call runs ``optim.accumulate`` micro-batches
(forward, :meth:`TrainStep.loss`, backward; gradients are synchronised over the ranks on the
last one only), clips the global gradient norm, steps the optimizer and the schedule, and
returns the loss averaged over the micro-batches and the ranks. :meth:`TrainStep.loss` is the
loss of one micro-batch: the one place a new loss term goes.
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Callable, Iterator

import torch

from ..model import ModelOutput, QuadricFormer
from .config import TrainConfig
from .distributed import Dist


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
    """AdamW over the network's parameters and its :func:`lr_lambda` schedule: the trunk's lr
    times ``backbone.lr_mult`` (a factor of 0 leaves it out), the anchors', refine layers' and
    heads' times ``optim.lr_mult``. The first group holds every parameter at the base rate in the
    model's order (with all factors 1, the one group of earlier versions, so their optimizer
    states still fit); each other factor has a group of its own."""
    groups = model.parameter_groups()
    m = cfg.optim.lr_mult
    mult = {"anchors": m.anchors, "refine": m.refine, "heads": m.heads, "other": 1.0}
    base = {id(p) for k, f in mult.items() if f == 1.0 for p in groups[k]}
    params = [{"params": [p for p in model.parameters() if id(p) in base], "lr": cfg.optim.lr}]
    params += [{"params": groups[k], "lr": cfg.optim.lr * f} for k, f in mult.items() if f != 1.0 and groups[k]]
    trunk = cfg.model.backbone.lr_mult
    if groups["backbone"] and trunk > 0:
        params.append({"params": groups["backbone"], "lr": cfg.optim.lr * trunk})
    opt = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    return opt, sched


@dataclass
class StepResult:
    """What one optimizer step gives: the loss (mean over micro-batches and ranks), each supervised
    block's term of this rank (mean over micro-batches), the learning rate after the step, the
    ray head's terms of this rank (``{"depth", "class"}``, mean over micro-batches; empty without it)
    and the teacher set loss of this rank (unweighted, mean over micro-batches; None without it)."""

    loss: float
    layers: list[float]
    lr: float
    rays: dict[str, float] = field(default_factory=dict)
    teacher: float | None = None


class TrainStep:
    """Forward, loss, backward, clip and optimizer step (module docstring).

    Args:
        model: the network, on ``dist.device``, with its weights in place (wrapped in DDP here
            when there are several processes); optimizer, scheduler: from :func:`build_optimizer`;
        cfg: the run's settings (accumulation, clipping); dist: this process's place.
    """

    def __init__(self, model: QuadricFormer, optimizer, scheduler, cfg: TrainConfig, dist: Dist):
        self.model, self.optimizer, self.scheduler = model, optimizer, scheduler
        self.dist, self.device = dist, dist.device
        self.accumulate, self.grad_clip = cfg.optim.accumulate, cfg.optim.grad_clip
        self.visible_loss, self.grid = cfg.visible_loss, cfg.model.grid
        self.teacher = cfg.teacher
        self.teachers = None
        if cfg.teacher.weight > 0:
            from .teacher import TeacherStore

            self.teachers = TeacherStore(cfg.teacher.folder)
        self.ddp = model
        if dist.enabled:
            from torch.nn.parallel import DistributedDataParallel

            self.ddp = DistributedDataParallel(model, device_ids=[0] if self.device == "cuda" else None)

    def loss(self, out: ModelOutput, batch: dict) -> dict:
        """The loss of one micro-batch: ``{"loss": total (scalar tensor), "layers": [per supervised
        block, detached]}``; today the head loss of the last supervised blocks
        (:meth:`QuadricFormer.loss`), on the camera-visible voxels only with ``visible_loss``. A new
        term is added to ``"loss"`` here."""
        mask = batch["mask"]
        if self.visible_loss:
            from ..core.views import Views
            from ..data.raycast import camera_visibility

            seen = torch.from_numpy(camera_visibility(batch["labels"], self.grid,
                                                      Views.of_images(batch["images"], batch["lidar2img"])))
            mask = seen if mask is None else seen & mask.bool()
        mask = None if mask is None else mask.to(self.device)
        terms = self.model.loss(out, batch["labels"].to(self.device), mask)
        if self.teachers is not None:
            terms["teacher"] = self.teacher_loss(out, batch)
            terms["loss"] = terms["loss"] + self.teacher.weight * terms["teacher"]
        return terms

    def teacher_loss(self, out: ModelOutput, batch: dict) -> torch.Tensor:
        """The set loss toward the frames' teacher primitives (:func:`quadtk.train.teacher.set_loss`),
        summed over the supervised blocks and averaged over the scenes of the batch."""
        from .teacher import set_loss

        tokens = batch["token"] if isinstance(batch["token"], (list, tuple)) else [batch["token"]]
        total = 0.0
        for sq in self.model.supervised(out):
            for b, token in enumerate(tokens):
                one = sq.map(lambda t, b=b: t[b : b + 1])
                total = total + set_loss(one, self.teachers.get(str(token)), self.teacher.unmatched)["loss"] / len(tokens)
        return total

    def __call__(self, micro_batches: Iterator[dict], step: int) -> StepResult:
        """Optimizer step number ``step`` (counted from 1) on the next ``accumulate`` micro-batches.

        Raises:
            FloatingPointError: the loss is not finite (nothing is stepped).
        """
        n = self.accumulate
        total, layers, rays, teacher = 0.0, None, {}, None
        for m in range(n):
            batch = next(micro_batches)
            sync = nullcontext() if (not self.dist.enabled or m == n - 1) else self.ddp.no_sync()
            with sync:
                out = self.ddp(batch["images"].to(self.device), batch["lidar2img"].to(self.device))
                terms = self.loss(out, batch)
                (terms["loss"] / n).backward()
            total += float(terms["loss"].detach()) / n
            per_layer = torch.stack(terms["layers"]) / n
            layers = per_layer if layers is None else layers + per_layer
            for k, v in (terms.get("rays") or {}).items():
                rays[k] = rays.get(k, 0.0) + float(v) / n
            if "teacher" in terms:
                teacher = (teacher or 0.0) + float(terms["teacher"].detach()) / n
        if not math.isfinite(total):
            raise FloatingPointError(f"step {step}: the loss is {total}; stopping (last checkpoint kept)")
        if self.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.dist.enabled:
            t = torch.tensor([total], dtype=torch.float64, device=self.device)
            torch.distributed.all_reduce(t)
            total = float(t) / self.dist.world_size
        return StepResult(total, [float(v) for v in layers], self.optimizer.param_groups[0]["lr"], rays, teacher)
