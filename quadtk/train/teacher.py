"""Teacher primitives: the fitter's superquadrics of each training frame, and the set loss that
pulls the network's primitives onto them.

The per-voxel loss tells a misplaced primitive to shrink or fade, not where to go. The fitter
(:func:`quadtk.fit.fit`, the same differentiable op) turns a frame's ground-truth grid into the
primitives that explain it; with the network's primitive budget and ranges those are a target
for every slot. A frame is fitted once (:func:`fit_teachers`: ``quadtk fit``'s dataset mode,
resumable, with a manifest) and read back by token (:class:`TeacherStore`).

**Set loss** (:func:`set_loss`, per scene and supervised block). The predicted primitives (P) and
the teacher's (T) are matched one to one by the Hungarian algorithm
(``scipy.optimize.linear_sum_assignment``) on the cost

    C_ij = |m_i - m_j|_1 + |log s_i - log s_j|_1 + (1 - p_i[c_j])

(centres in metres, semi-axes as log ratios, ``c_j`` the teacher's class, ``p_i`` the predicted
class distribution), computed without gradient. For the matched pairs the loss is the mean of

    smooth-L1(m_i - m_j, beta 0.5 m) + |log s_i - log s_j|_1 + |eps1_i - eps1_j| + |eps2_i - eps2_j|
    + (1 - |<q_i, q_j>|) + |a_i - a_j| - log p_i[c_j]

and every predicted primitive left unmatched (P > T) adds ``unmatched x a_i`` (its opacity is
pushed to 0). The rotation term compares quaternions up to sign; a box can also be described
with permuted axes and another rotation, which the term does not see — the scale and centre
terms, and the voxel loss beside, carry the geometry.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from ..core.superquadrics import Superquadrics

MANIFEST = "teachers.json"
FAILED = "failed.txt"


class TeacherError(ValueError):
    """A teacher fit is missing, failed or unreadable (one line)."""


def hungarian(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rows, cols)`` int64 of a minimum-cost one-to-one matching of a ``(P, T)`` cost matrix
    (``min(P, T)`` pairs; scipy's ``linear_sum_assignment``, exact)."""
    from scipy.optimize import linear_sum_assignment

    c = cost.detach().to("cpu", torch.float64).numpy()
    if not torch.isfinite(cost).all():
        raise ValueError("the matching cost has NaN or Inf entries")
    r, k = linear_sum_assignment(c)
    return torch.as_tensor(r, dtype=torch.long), torch.as_tensor(k, dtype=torch.long)


def match_cost(pred: Superquadrics, teacher: Superquadrics) -> torch.Tensor:
    """``(P, T)`` matching cost of one scene's predicted and teacher primitives (module docstring)."""
    m = torch.cdist(pred.means[0].double(), teacher.means[0].double(), p=1)
    s = torch.cdist(pred.scales[0].double().log(), teacher.scales[0].double().log(), p=1)
    cls = teacher.semantics[0].argmax(-1)
    c = 1.0 - pred.semantics[0].double().index_select(1, cls)
    return (m + s + c).detach()


def set_loss(pred: Superquadrics, teacher: Superquadrics, unmatched: float = 1.0) -> dict:
    """The set loss of one scene (batch of one): ``{"loss", "matched", "unmatched"}`` (module
    docstring). ``pred`` carries gradients; ``teacher`` is a target."""
    if pred.batch_size != 1 or teacher.batch_size != 1:
        raise ValueError("set_loss takes one scene (batch size 1) of each")
    teacher = teacher.to(pred.means.device).map(lambda t: t.to(pred.dtype) if t.is_floating_point() else t).detach()
    P, T = pred.num_primitives, teacher.num_primitives
    zero = pred.means.sum() * 0.0
    if P == 0 or T == 0:
        rest = pred.opacity[0].sum() * unmatched / max(P, 1)
        return {"loss": zero + rest, "matched": 0, "unmatched": P}
    i, j = hungarian(match_cost(pred, teacher))
    i, j = i.to(pred.means.device), j.to(pred.means.device)
    pm = lambda t: t[0].index_select(0, i)  # noqa: E731
    tm = lambda t: t[0].index_select(0, j)  # noqa: E731
    centre = torch.nn.functional.smooth_l1_loss(pm(pred.means), tm(teacher.means), beta=0.5, reduction="none").sum(-1)
    scale = (pm(pred.scales).log() - tm(teacher.scales).log()).abs().sum(-1)
    shape = (pm(pred.eps1) - tm(teacher.eps1)).abs() + (pm(pred.eps2) - tm(teacher.eps2)).abs()
    rot = 1.0 - (pm(pred.quats) * tm(teacher.quats)).sum(-1).abs().clamp(max=1.0)
    opacity = (pm(pred.opacity) - tm(teacher.opacity)).abs()
    cls = tm(teacher.semantics).argmax(-1)
    nll = -pm(pred.semantics).gather(1, cls[:, None])[:, 0].clamp_min(1e-6).log()
    per_pair = centre + scale + shape + rot + opacity + nll
    loss = per_pair.mean()
    left = torch.ones(P, dtype=torch.bool, device=pred.means.device)
    left[i] = False
    if unmatched and bool(left.any()):
        loss = loss + unmatched * pred.opacity[0][left].sum() / P
    return {"loss": loss, "matched": int(i.numel()), "unmatched": int(left.sum())}


class TeacherStore:
    """The teacher primitives of a dataset, read from ``folder/<token>/primitives.safetensors``
    (what :func:`fit_teachers` writes) and kept in memory once read."""

    def __init__(self, folder):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise TeacherError(f"{self.folder}: no teacher folder (fit one with quadtk.train.teacher.fit_teachers)")
        self._cache: dict[str, Superquadrics] = {}

    def path(self, token: str) -> Path:
        return self.folder / token / "primitives.safetensors"

    def missing(self, tokens) -> list[str]:
        """The tokens whose teacher fit is absent (never fitted, or failed)."""
        return [t for t in tokens if not self.path(t).is_file()]

    def get(self, token: str) -> Superquadrics:
        """Frame ``token``'s teacher primitives ``(1, T)`` on the CPU, float32."""
        if token not in self._cache:
            from ..io.primitives import PrimitivesFormatError, load_primitives

            p = self.path(token)
            if not p.is_file():
                failed = self.folder / token / FAILED
                why = f"its fit failed: {failed.read_text().strip()}" if failed.is_file() else "not fitted"
                raise TeacherError(f"{self.folder}: no teacher for frame {token} ({why})")
            try:
                sq, _, _ = load_primitives(p)
            except PrimitivesFormatError as e:
                raise TeacherError(str(e)) from None
            self._cache[token] = sq
        return self._cache[token]


@dataclass
class TeacherReport:
    """What :func:`fit_teachers` did: frames fitted now, found done, failed (``name -> reason``)."""

    done: list[str]
    skipped: list[str]
    failed: dict[str, str]
    seconds: float


def teacher_fit_config(model, iters: int | None = None, seed: int = 0):
    """The :class:`~quadtk.fit.FitConfig` of a network's teachers: its learned-primitive budget,
    shape and ranges of semi-axes and exponents (``iters``: the fitter's maximum, default its own)."""
    from dataclasses import replace

    from ..fit import FitConfig
    from ..fit.config import FIT_RANGES

    r = model.ranges
    ranges = replace(FIT_RANGES, scale_min=max(FIT_RANGES.scale_min, r.scale_min), scale_max=r.scale_max,
                     eps_min=r.eps_min, eps_max=r.eps_max)
    extra = {} if iters is None else {"optim": {"iters": int(iters)}}
    return FitConfig(primitives=model.anchors.num, shape=model.shape, ranges=ranges, seed=seed, **extra)


def fit_teachers(dataset, folder, fit_cfg, *, shard: tuple[int, int] = (0, 1), on_frame=None) -> TeacherReport:
    """Fit the teachers of the frames of ``dataset`` (an :class:`~quadtk.data.OccupancyDataset`:
    its ground truth as the trainer reads it, mask included; ``shard = (i, n)``: frames ``i, i + n,
    ...``, for processes side by side) into ``folder/<token>/`` (the ``quadtk fit`` outputs).

    Resumable: a frame with a finished fit is kept. A frame whose fit fails is reported and its
    reason written to ``folder/<token>/failed.txt`` (cleared once it is fitted); the others go on.
    ``folder/teachers.json`` records the fit settings: fits made with other settings are refused.
    ``on_frame(token, status)`` is called after each frame (``done``, ``skipped``, ``failed: ...``).
    """
    from ..fit.run import FitInput, fit_one
    from ..io.atomic import atomic_path

    folder = Path(folder)
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard must be (i, n) with 0 <= i < n, got {shard}")
    folder.mkdir(parents=True, exist_ok=True)
    settings = json.loads(json.dumps(fit_cfg.to_dict()))
    manifest = folder / MANIFEST
    if manifest.is_file():
        if json.loads(manifest.read_text()).get("settings") != settings:
            raise TeacherError(f"{folder}: its teachers were fitted with other settings; use another folder")
    else:
        with atomic_path(manifest, overwrite=True) as tmp:
            tmp.write_text(json.dumps({"format": "quadtk.teachers", "settings": settings}, indent=2) + "\n")
    report = TeacherReport([], [], {}, 0.0)
    t0 = time.perf_counter()
    for index in range(i, len(dataset), n):
        name = str(dataset.frames[index][1]["token"])
        target = folder / name
        if (target / "primitives.safetensors").is_file() and (target / "metrics.json").is_file():
            report.skipped.append(name)
            status = "skipped"
        else:
            try:
                fit_one(FitInput(name, dataset.ground_truth(index)), target, fit_cfg, overwrite=True)
                (target / FAILED).unlink(missing_ok=True)
                report.done.append(name)
                status = "done"
            except Exception as e:  # noqa: BLE001 - one failing frame must not stop the others
                reason = str(e).splitlines()[0] if str(e) else type(e).__name__
                report.failed[name] = reason
                target.mkdir(parents=True, exist_ok=True)
                with atomic_path(target / FAILED, overwrite=True) as tmp:
                    tmp.write_text(reason + "\n")
                status = f"failed: {reason}"
        if on_frame:
            on_frame(name, status)
    report.seconds = time.perf_counter() - t0
    return report
