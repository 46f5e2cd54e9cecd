"""Settings of the fitter: one dataclass, readable from a JSON or TOML file."""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

SHAPES = ("superquadric", "gaussian")
LOSS_KINDS = ("fit", "head")
CLASS_WEIGHTS = ("uniform", "reference", "balanced")


@dataclass
class LearningRates:
    """Adam learning rates: means in metres per step, scales in log units (relative change per
    step), the rest on the raw (pre-activation) values. All decay to 10 % over the run."""

    means: float = 0.05
    scales: float = 0.02
    quats: float = 0.01
    eps: float = 0.03
    opacity: float = 0.05
    semantics: float = 0.1


@dataclass
class FitConfig:
    """Everything :func:`quadtk.fit.fit` needs to know besides the grid.

    Attributes:
        primitives: number of primitives P (kept constant by pruning-and-splitting).
        shape: ``superquadric`` or ``gaussian`` (eps1 = eps2 = 1, fixed).
        iters: maximum number of Adam steps.
        loss: ``fit`` (Lovász over all non-noise voxels, empty included — the default) or
            ``head`` (the reference network's loss, for parity).
        scale_min, scale_max: range of the semi-axes in metres.
        eps_min, eps_max: range of the exponents.
        threshold: the mixture's contribution threshold tau.
        densify_every: iterations between prune-and-split steps (0 = never).
        densify_fraction: at most this fraction of P (at least 2 from P = 8 on) is pruned and
            re-used at each step; only faded primitives and those worth under half a voxel
            (leave-one-out: redundant or harmful) are pruned (see :mod:`quadtk.fit.fitter`).
        densify_until: fraction of ``iters`` after which the set of primitives is frozen.
        patience: stop when the loss has not improved by ``min_improvement`` (relative) for
            this many iterations (0 = run all ``iters``).
        eval_every: iterations between IoU/mIoU evaluations for the progress display.
        seed: seeds the initialisation and every random choice.
        device: ``cpu`` or ``cuda``.
        init_eps: initial exponents of superquadrics (boxy shapes fit voxels better).
        class_weights: NLL weights of the ``fit`` loss: ``uniform``, ``reference`` (the head
            loss's table, empty 0.5) or ``balanced`` (``sqrt(median count / count)`` per
            class present, clipped to [1, 8]: rare, small classes weigh more).
        adam_eps: Adam's epsilon. Larger than torch's 1e-8 so that primitives whose gradients
            have faded (a single-voxel cone that already fits) are not pushed around by
            full-size, sign-like steps (default scene: traffic-cone IoU 0.31 -> 0.54).
        sharpness: final occupancy sharpening of the ``fit`` loss (:func:`quadtk.losses.sharpen`),
            ramped up linearly from 1 over the first ``sharpen_until`` of the run; it moves the
            loss's optimum towards the argmax (IoU) optimum without changing the primitives.
    """

    primitives: int = 1600
    shape: str = "superquadric"
    iters: int = 200
    loss: str = "fit"
    scale_min: float = 0.1
    scale_max: float = 12.0
    eps_min: float = 0.1
    eps_max: float = 2.0
    threshold: float = 0.01
    densify_every: int = 50
    densify_fraction: float = 0.05
    densify_until: float = 0.7
    patience: int = 60
    min_improvement: float = 1e-3
    eval_every: int = 10
    seed: int = 0
    device: str = "cpu"
    init_eps: float = 0.5
    sharpness: float = 4.0
    sharpen_until: float = 0.3
    class_weights: str = "balanced"
    adam_eps: float = 1e-6
    lr: LearningRates = field(default_factory=LearningRates)

    def __post_init__(self) -> None:
        if isinstance(self.lr, dict):
            self.lr = LearningRates(**self.lr)
        if self.primitives < 1:
            raise ValueError(f"primitives must be at least 1, got {self.primitives}")
        if self.shape not in SHAPES:
            raise ValueError(f"shape must be one of {', '.join(SHAPES)}, got {self.shape!r}")
        if self.loss not in LOSS_KINDS:
            raise ValueError(f"loss must be one of {', '.join(LOSS_KINDS)}, got {self.loss!r}")
        if self.iters < 0:
            raise ValueError(f"iters must be >= 0, got {self.iters}")
        if not 0 < self.scale_min < self.scale_max:
            raise ValueError(f"need 0 < scale_min < scale_max, got {self.scale_min}, {self.scale_max}")
        if not 0 < self.eps_min < self.eps_max <= 4:
            raise ValueError(f"need 0 < eps_min < eps_max <= 4, got {self.eps_min}, {self.eps_max}")
        if not 0 <= self.densify_fraction < 0.5:
            raise ValueError(f"densify_fraction must be in [0, 0.5), got {self.densify_fraction}")
        if self.class_weights not in CLASS_WEIGHTS:
            raise ValueError(f"class_weights must be one of {', '.join(CLASS_WEIGHTS)}, got {self.class_weights!r}")
        if not self.adam_eps > 0:
            raise ValueError(f"adam_eps must be positive, got {self.adam_eps}")
        if self.sharpness < 1:
            raise ValueError(f"sharpness must be >= 1, got {self.sharpness}")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be cpu or cuda, got {self.device!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FitConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown fit setting(s): {', '.join(unknown)}")
        return cls(**d)

    @classmethod
    def from_file(cls, path) -> "FitConfig":
        """Read a ``.json`` or ``.toml`` file of settings (a ``[fit]`` table or the top level)."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as e:
            raise ValueError(f"{p}: cannot read config ({e.strerror})") from None
        try:
            d = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
        except (ValueError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"{p}: not valid {'TOML' if p.suffix.lower() == '.toml' else 'JSON'} ({e})") from None
        if not isinstance(d, dict):
            raise ValueError(f"{p}: config must be a table of settings")
        d = d.get("fit", d)
        try:
            return cls.from_dict(d)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{p}: {e}") from None
