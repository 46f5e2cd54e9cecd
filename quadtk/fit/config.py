"""Settings of the fitter: a dataclass of small groups, readable from a JSON or TOML file.

The groups (:class:`FitOptimConfig`, :class:`FitLossConfig`, :class:`FitPruneSplitConfig`,
:class:`FitAutoConfig` and the attribute ranges, a :class:`quadtk.core.ParamRanges`) are small
dataclasses of their own; the ``Fit`` prefix keeps them apart from the network's and the
training run's groups of the same purpose (:class:`quadtk.model.PruneSplitConfig`,
:class:`quadtk.train.OptimConfig`), which set other things. A file holds a ``[fit]`` table (or
the settings at its top level) with one sub-table per group::

    [fit]
    primitives = 1600
    [fit.optim]
    iters = 200
    [fit.optim.lr]
    means = 0.05
    [fit.loss]
    kind = "fit"
    [fit.prune_split]
    every = 50
    [fit.ranges]
    scale_max = 12.0

The flat names of earlier versions (``iters``, ``densify_every``, ``scale_max``, a ``loss``
string, ...) are still read, each with a warning naming its new key.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from ..core.superquadrics import SHAPES, ParamRanges
from ..io.settings import merge_settings, move_settings, nested_settings, read_config_file
from ..losses import LOSS_KINDS

CLASS_WEIGHTS = ("uniform", "reference", "balanced")

FIT_RANGES = ParamRanges(scale_min=0.1, scale_max=12.0, eps_min=0.1, eps_max=2.0)
"""The fitter's attribute ranges: semi-axes 0.1-12 m (whole roads and buildings; the network's
``ParamRanges()`` stops at 3.2 m), exponents 0.1-2. Missing keys of a ``ranges`` table come
from here."""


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
class FitOptimConfig:
    """Adam and when to stop.

    Attributes:
        iters: maximum number of Adam steps (0: evaluate the initialisation only).
        lr: learning rates per attribute (:class:`LearningRates`).
        adam_eps: Adam's epsilon. Larger than torch's 1e-8 so that primitives whose gradients
            have faded (a single-voxel cone that already fits) are not pushed around by
            full-size, sign-like steps (docs/design.md §9.5).
        patience: stop when the loss has not improved by ``min_improvement`` (relative) for
            this many iterations (0 = run all ``iters``).
        min_improvement: see ``patience``.
        stable_evals: stop once the set of primitives is frozen (after ``prune_split.until``) and
            the predicted labels have changed in at most ``stable_fraction`` of the occupied
            ground-truth voxels (at least 1 voxel) between this many consecutive evaluations
            (every ``eval_every`` iterations); 0 = never. The fit has converged in what it
            predicts: more iterations only sharpen probabilities.
        stable_fraction: see ``stable_evals``. 3e-4: on the five benchmark scenes at P = 1600
            the fits stop after 160 iterations where 1e-4 ran 180-200, for at most 0.0003 less
            IoU (`benchmarks/bench_fit_speed.py`, 2026-12-15).
    """

    iters: int = 200
    lr: LearningRates = field(default_factory=LearningRates)
    adam_eps: float = 1e-6
    patience: int = 60
    min_improvement: float = 1e-3
    stable_evals: int = 2
    stable_fraction: float = 3e-4

    def __post_init__(self) -> None:
        if isinstance(self.lr, dict):
            self.lr = LearningRates(**self.lr)
        if self.iters < 0:
            raise ValueError(f"iters must be >= 0 (0 = evaluate the initialisation only), got {self.iters}")
        if not self.adam_eps > 0:
            raise ValueError(f"adam_eps must be positive, got {self.adam_eps}")
        if self.stable_evals < 0 or not 0 <= self.stable_fraction < 1:
            raise ValueError(f"optim.stable_evals must be >= 0 and optim.stable_fraction in [0, 1), "
                             f"got {self.stable_evals} and {self.stable_fraction}")


@dataclass
class FitLossConfig:
    """The loss against the ground-truth grid.

    Attributes:
        kind: the loss kind (:data:`quadtk.losses.LOSS_KINDS`, as the network's
            ``head.loss_kind``): ``fit`` (Lovász over all non-noise voxels, empty included — the
            default) or ``head`` (the reference network's loss, for parity).
        class_weights: NLL weights of the ``fit`` loss: ``uniform``, ``reference`` (the head
            loss's table, empty 0.5) or ``balanced`` (``sqrt(median count / count)`` per
            class present, clipped to [1, 8]: rare, small classes weigh more).
        sharpness: final occupancy sharpening of the ``fit`` loss (:func:`quadtk.losses.sharpen`),
            ramped up linearly from 1 over the first ``sharpen_until`` of the run; it moves the
            loss's optimum towards the argmax (IoU) optimum without changing the primitives.
        sharpen_until: fraction of the run over which ``sharpness`` is ramped in.
    """

    kind: str = "fit"
    class_weights: str = "balanced"
    sharpness: float = 4.0
    sharpen_until: float = 0.3

    def __post_init__(self) -> None:
        if self.kind not in LOSS_KINDS:
            raise ValueError(f"loss must be one of {', '.join(LOSS_KINDS)}, got {self.kind!r}")
        if self.class_weights not in CLASS_WEIGHTS:
            raise ValueError(f"class_weights must be one of {', '.join(CLASS_WEIGHTS)}, got {self.class_weights!r}")
        if self.sharpness < 1:
            raise ValueError(f"sharpness must be >= 1, got {self.sharpness}")


@dataclass
class FitPruneSplitConfig:
    """Prune-and-split (:mod:`quadtk.fit.fitter`): re-use useless primitives, keeping P.

    Attributes:
        every: iterations between prune-and-split steps (0 = never).
        fraction: at most this fraction of P (at least 2 from P = 8 on) is pruned and re-used at
            each step; only faded primitives and those worth under half a voxel (leave-one-out:
            redundant or harmful) are pruned.
        until: fraction of the iterations after which the set of primitives is frozen.
    """

    every: int = 50
    fraction: float = 0.05
    until: float = 0.7

    def __post_init__(self) -> None:
        if self.every < 0:
            raise ValueError(f"prune_split.every must be >= 0 (0 = never), got {self.every}")
        if not 0 <= self.fraction < 0.5:
            raise ValueError(f"prune_split.fraction must be in [0, 0.5), got {self.fraction}")


@dataclass
class FitAutoConfig:
    """``primitives = "auto"`` (:mod:`quadtk.fit.auto`): the smallest P that reaches a quality.

    The fit starts with ``start`` primitives and grows by ``growth`` (new primitives split the
    worst-fitting ones and cover the missed regions; the others keep their fitted values) until
    both targets are reached; then ``refine`` bisection steps between the last P that missed and
    the first that reached, each pruning the least useful primitives of the smallest good fit.
    No stage starts from scratch.

    Attributes:
        iou: target IoU (occupied vs empty). 0.99: the driving scenes reach it near P = 1000
            (0.937 at P = 400, 0.996 at 1600 in bench_fit); past it, doubling P buys < 0.01.
        miou: target mIoU over the classes present. 0.98: per-class errors of 2 % are below
            what a network trained on the fit can resolve, and every class must still be there.
        start: primitives of the first stage.
        growth: factor between stages (> 1).
        max_primitives: never more than this; if it misses the targets the fit is returned anyway
            (``metrics.json``'s ``auto.reached`` says so).
        stage_iters: iterations of every warm-started stage (the first runs ``optim.iters``).
        refine: bisection steps after the targets are first reached (0 = keep that P).
    """

    iou: float = 0.99
    miou: float = 0.98
    start: int = 32
    growth: float = 2.0
    max_primitives: int = 12800
    stage_iters: int = 100
    refine: int = 2

    def __post_init__(self) -> None:
        if not (0.0 < self.iou <= 1.0 and 0.0 < self.miou <= 1.0):
            raise ValueError(f"auto targets must be in (0, 1], got iou {self.iou}, miou {self.miou}")
        if self.start < 1 or self.max_primitives < self.start:
            raise ValueError(f"auto needs 1 <= start <= max_primitives, got {self.start} and {self.max_primitives}")
        if not self.growth > 1.0:
            raise ValueError(f"auto.growth must be > 1, got {self.growth}")
        if self.stage_iters < 1 or self.refine < 0:
            raise ValueError(f"auto.stage_iters must be >= 1 and auto.refine >= 0, got {self.stage_iters}, {self.refine}")


# group name -> its class; the ranges group is a ParamRanges completed from FIT_RANGES
_GROUPS = {"optim": FitOptimConfig, "loss": FitLossConfig, "prune_split": FitPruneSplitConfig,
           "ranges": ParamRanges, "auto": FitAutoConfig}
# flat names of earlier versions -> their place now
_MOVED = {
    "iters": "optim.iters", "lr": "optim.lr", "adam_eps": "optim.adam_eps", "patience": "optim.patience",
    "min_improvement": "optim.min_improvement",
    "class_weights": "loss.class_weights", "sharpness": "loss.sharpness", "sharpen_until": "loss.sharpen_until",
    "densify_every": "prune_split.every", "densify_fraction": "prune_split.fraction",
    "densify_until": "prune_split.until",
    "scale_min": "ranges.scale_min", "scale_max": "ranges.scale_max", "eps_min": "ranges.eps_min",
    "eps_max": "ranges.eps_max",
}


def _ranges(value) -> ParamRanges:
    return replace(FIT_RANGES, **value) if isinstance(value, dict) else value


@dataclass
class FitConfig:
    """Everything :func:`quadtk.fit.fit` needs to know besides the grid.

    Attributes:
        primitives: number of primitives P (kept constant by pruning-and-splitting), or
            ``"auto"``: the smallest P that reaches the targets of ``auto``.
        shape: ``superquadric`` or ``gaussian`` (eps1 = eps2 = 1, fixed).
        ranges: ranges of the semi-axes (metres) and exponents (:data:`FIT_RANGES`).
        init_eps: initial exponents of superquadrics (boxy shapes fit voxels better).
        threshold: the mixture's contribution threshold tau.
        optim: Adam, iterations and stopping (:class:`FitOptimConfig`).
        loss: the loss (:class:`FitLossConfig`).
        prune_split: prune-and-split (:class:`FitPruneSplitConfig`).
        auto: how ``primitives = "auto"`` chooses P (:class:`FitAutoConfig`).
        eval_every: iterations between IoU/mIoU evaluations for the progress display.
        seed: seeds the initialisation and every random choice (>= 0).
        device: ``cpu`` or ``cuda``.

    Groups may be given as dicts (``FitConfig(optim={"iters": 50})``); a ``ranges`` dict is
    completed from :data:`FIT_RANGES`.
    """

    primitives: int | str = 1600
    shape: str = "superquadric"
    ranges: ParamRanges = FIT_RANGES
    init_eps: float = 0.5
    threshold: float = 0.01
    optim: FitOptimConfig = field(default_factory=FitOptimConfig)
    loss: FitLossConfig = field(default_factory=FitLossConfig)
    prune_split: FitPruneSplitConfig = field(default_factory=FitPruneSplitConfig)
    auto: FitAutoConfig = field(default_factory=FitAutoConfig)
    eval_every: int = 10
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.ranges = _ranges(self.ranges)
        for name in ("optim", "loss", "prune_split", "auto"):
            value = getattr(self, name)
            if isinstance(value, dict):
                setattr(self, name, _GROUPS[name](**value))
        if isinstance(self.primitives, str) and self.primitives.strip().isdigit():
            self.primitives = int(self.primitives)
        if self.primitives != "auto" and (isinstance(self.primitives, bool) or not isinstance(self.primitives, int)
                                          or self.primitives < 1):
            raise ValueError(f"primitives must be a whole number >= 1 or 'auto', got {self.primitives!r}")
        if self.shape not in SHAPES:
            raise ValueError(f"shape must be one of {', '.join(SHAPES)}, got {self.shape!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.eval_every < 1:
            raise ValueError(f"eval_every must be at least 1, got {self.eval_every}")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be cpu or cuda, got {self.device!r}")

    def to_dict(self) -> dict:
        """The settings as nested dicts (what :meth:`from_dict` and the files read)."""
        return asdict(self)

    def updated(self, changes: dict) -> "FitConfig":
        """A copy with ``changes`` applied; keys name a setting by its path (``"optim.iters"``)."""
        return FitConfig.from_dict(merge_settings(self.to_dict(), nested_settings(changes)))

    @classmethod
    def from_dict(cls, d: dict) -> "FitConfig":
        """Settings from nested dicts (:meth:`to_dict`); earlier flat names are moved, with a
        warning each. Unknown names are a ``ValueError`` naming them."""
        moves = {"loss": "loss.kind", **_MOVED} if isinstance(d.get("loss"), str) else _MOVED  # a flat loss kind
        d = move_settings(d, moves, "fit")
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        for group, kind in _GROUPS.items():
            table = d.get(group)
            if table is None:
                continue
            if not isinstance(table, dict):
                raise ValueError(f"fit setting {group} must be a table")
            unknown += [f"{group}.{k}" for k in sorted(set(table) - {f.name for f in fields(kind)})]
            lr = table.get("lr") if group == "optim" else None
            if lr is not None:
                if not isinstance(lr, dict):
                    raise ValueError("fit setting optim.lr must be a table")
                unknown += [f"optim.lr.{k}" for k in sorted(set(lr) - {f.name for f in fields(LearningRates)})]
        if unknown:
            raise ValueError(f"unknown fit setting(s): {', '.join(unknown)}")
        return cls(**d)

    @classmethod
    def from_file(cls, path) -> "FitConfig":
        """Read a ``.json`` or ``.toml`` file of settings (a ``[fit]`` table or the top level)."""
        d = read_config_file(path)
        d = d.get("fit", d)
        try:
            return cls.from_dict(d)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{Path(path)}: {e}") from None

