"""Training checkpoints: everything a run needs to continue exactly where it stopped.

A checkpoint (``*.pt``, read with ``torch.load(weights_only=True)``: no code is unpickled) is
one dict::

    format "quadtk.checkpoint", version 1, quadtk_version
    step            optimizer steps done
    epoch, position where the data order stands (frames of ``epoch`` consumed)
    config          the TrainConfig as a dict
    model           the network's state dict
    optimizer, scheduler
    rng             torch (CPU and every CUDA device), numpy and Python generator states
    best            {"miou": ..., "step": ...} of the best validation so far
    world_size      processes that wrote it

It is written atomically (:func:`quadtk.io.atomic.atomic_path`: a temporary sibling flushed to
disk, then renamed), so a process killed at any moment — SIGKILL during the write included —
leaves the previous checkpoint intact; half-written temporaries start with ``.`` and are never
read. :func:`load_checkpoint` refuses, with one line naming the file, a file that is missing,
truncated or corrupt, one that is not a quadtk checkpoint, and (via :func:`check_config`) one
whose settings do not match the run's.

A run folder's checkpoints (``RUN/checkpoints/``) are kept by a :class:`Checkpointer`: it picks
and checks the one a run continues from, restores it, and writes ``last.pt`` with its
``keep_checkpoints`` newest numbered copies ``step-NNNNNN.pt`` and ``best.pt``; rank 0 alone
writes. :func:`load_model` rebuilds the network of a checkpoint (settings from the checkpoint,
weights loaded strictly: a missing or unexpected key is an error).
"""

from __future__ import annotations

import random
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..io.atomic import atomic_path
from ..model import QuadricFormer
from .config import TrainConfig, config_differences
from .distributed import Dist

FORMAT = "quadtk.checkpoint"
VERSION = 1
_NUMBERED = re.compile(r"step-(\d+)\.pt")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message is one line naming the file."""


class SettingsDiffer(CheckpointError):
    """A run's settings differ from those its folder or checkpoint was written with (a new run
    with other settings needs another folder)."""


class RunError(ValueError):
    """A run that cannot start or continue (settings, data, checkpoints); one line.

    Attributes:
        older: where the checkpoint to continue from is unusable, the run's newest other
            numbered checkpoint (one it may continue from instead), else None.
    """

    def __init__(self, message: str, older: Path | None = None):
        super().__init__(message)
        self.older = older


def rng_state() -> dict:
    """The states of every random generator a run draws from (tensors and plain values only)."""
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
        "python": [list(v) if isinstance(v, tuple) else v for v in random.getstate()],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path, state: dict) -> Path:
    """Write ``state`` (see the module docstring; format fields are added) atomically to ``path``."""
    from .. import __version__

    full = {"format": FORMAT, "version": VERSION, "quadtk_version": __version__, **state}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, overwrite=True) as tmp:
        torch.save(full, tmp)
    return path


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read and check a checkpoint; raises :class:`CheckpointError` (one line) when unusable."""
    p = Path(path)
    if not p.is_file():
        last = p.with_name("last.pt")
        hint = (f" (best.pt is written at the run's first validation; {last} is there)"
                if p.name == "best.pt" and last.is_file() else "")
        raise CheckpointError(f"{p}: checkpoint not found{hint}")
    try:
        data = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to read is a bad file
        msg = " ".join(str(e).split())[:160] or type(e).__name__
        raise CheckpointError(f"{p}: not a readable checkpoint (truncated or corrupt? {type(e).__name__}: {msg})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        fmt = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"{p}: not a quadtk checkpoint (format {fmt!r})")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{p}: checkpoint version {data.get('version')!r} is not supported (expected {VERSION})")
    for key in ("step", "config", "model", "optimizer", "scheduler", "rng", "epoch", "position"):
        if key not in data:
            raise CheckpointError(f"{p}: checkpoint has no {key!r} entry")
    try:
        data["train_config"] = TrainConfig.from_stored(data["config"])
    except ValueError as e:
        raise CheckpointError(f"{p}: its settings cannot be read ({e})") from None
    return data


def check_config(path, stored: TrainConfig, wanted: TrainConfig) -> None:
    """Refuse to continue a run whose settings differ from the checkpoint's (:class:`SettingsDiffer`, one line)."""
    diff = config_differences(stored, wanted)
    if diff:
        more = f" (+{len(diff) - 1} more)" if len(diff) > 1 else ""
        raise SettingsDiffer(f"{path}: settings differ from the checkpoint's: {diff[0]}{more}")


def numbered_checkpoints(folder: Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of ``step-NNNNNN.pt`` files in ``folder``, oldest first."""
    out = []
    for p in Path(folder).glob("step-*.pt"):
        m = _NUMBERED.fullmatch(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def latest(folder: Path) -> Path | None:
    """``last.pt`` in ``folder``, else its newest ``step-NNNNNN.pt``, else None (not loaded)."""
    folder = Path(folder)
    if (folder / "last.pt").exists():
        return folder / "last.pt"
    numbered = numbered_checkpoints(folder)
    return numbered[-1][1] if numbered else None


def prune_numbered(folder: Path, keep: int) -> None:
    """Remove all but the ``keep`` newest ``step-NNNNNN.pt`` files."""
    for _, p in numbered_checkpoints(folder)[: max(0, len(numbered_checkpoints(folder)) - keep)]:
        p.unlink(missing_ok=True)


@dataclass
class Progress:
    """Where a run stands: optimizer steps done, the data position (``position`` steps of
    ``epoch`` consumed) and the best validation so far (``{"miou", "iou", "step"}`` or None)."""

    step: int = 0
    epoch: int = 0
    position: int = 0
    best: dict | None = None


class Checkpointer:
    """The checkpoints of run folder ``run_dir`` (module docstring).

    ``parts`` (given to :meth:`restore` and :meth:`save`) are the objects whose state dicts a
    checkpoint holds, by name: ``model``, ``optimizer``, ``scheduler``.
    """

    def __init__(self, run_dir: Path, cfg: TrainConfig, dist: Dist):
        self.folder = Path(run_dir) / "checkpoints"
        self.cfg, self.dist = cfg, dist

    def load(self, resume=None) -> tuple[dict, Path] | None:
        """``(checkpoint, its path)`` to continue from — ``resume`` (a path), else the folder's
        newest — read and checked against the run's settings and process count; None when
        there is none (a new run).

        Raises:
            RunError: unreadable, or written by another number of processes; SettingsDiffer.
        """
        path = Path(resume) if resume is not None else latest(self.folder)
        if path is None:
            return None
        try:
            ckpt = load_checkpoint(path)
        except CheckpointError as e:
            older = [p for _, p in numbered_checkpoints(self.folder) if p != path]
            raise RunError(str(e), older[-1] if older else None) from None
        check_config(path, ckpt["train_config"], self.cfg)
        if ckpt.get("world_size", 1) != self.dist.world_size:
            raise RunError(f"{path}: written by {ckpt.get('world_size', 1)} processes, resumed with "
                           f"{self.dist.world_size}; the data order would change")
        return ckpt, path

    def restore(self, ckpt: dict, parts: dict, path: Path | None = None) -> Progress:
        """Load ``parts`` and every random generator from ``ckpt`` (read from ``path``); returns
        where the run stood.

        Raises:
            RunError: an optimizer state whose parameter groups do not fit the model's (a
                checkpoint of another model layout).
        """
        for name, part in parts.items():
            try:
                part.load_state_dict(ckpt[name])
            except ValueError as e:  # torch.optim: groups or parameters of another size
                raise RunError(f"{path or 'the checkpoint'}: its {name} state does not fit the model's parameters ({e})") from None
        set_rng_state(ckpt["rng"])
        return Progress(ckpt["step"], ckpt["epoch"], ckpt["position"], ckpt.get("best"))

    def save(self, progress: Progress, parts: dict) -> None:
        """Write ``last.pt`` and, with ``keep_checkpoints`` > 0, its numbered copy (the oldest
        copies beyond that many are removed)."""
        if not self.dist.main:
            return
        last = save_checkpoint(self.folder / "last.pt", self._state(progress, parts))
        if self.cfg.keep_checkpoints:
            with atomic_path(self.folder / f"step-{progress.step:06d}.pt", overwrite=True) as tmp:
                shutil.copyfile(last, tmp)
            prune_numbered(self.folder, self.cfg.keep_checkpoints)

    def save_best(self, progress: Progress, parts: dict) -> None:
        """Write ``best.pt``."""
        if self.dist.main:
            save_checkpoint(self.folder / "best.pt", self._state(progress, parts))

    def _state(self, progress: Progress, parts: dict) -> dict:
        return {"step": progress.step, "epoch": progress.epoch, "position": progress.position,
                "config": self.cfg.to_dict(), **{name: part.state_dict() for name, part in parts.items()},
                "rng": rng_state(), "best": progress.best, "world_size": self.dist.world_size}


def load_model(path, device: str = "cpu") -> tuple[QuadricFormer, TrainConfig, dict]:
    """``(model in eval mode on device, its TrainConfig, the checkpoint dict)`` of a checkpoint."""
    ckpt = load_checkpoint(path)
    cfg = ckpt["train_config"]
    model = QuadricFormer(cfg.model, pretrained=False)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        first = " ".join(str(e).split())[:200]
        raise CheckpointError(f"{path}: the weights do not fit the network of its settings ({first})") from None
    return model.to(device).eval(), cfg, ckpt
