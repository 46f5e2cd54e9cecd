"""Settings of a training run: the model, the data, the optimisation and the loop's rhythm.

A :class:`TrainConfig` nests a :class:`~quadtk.model.ModelConfig` (``model``), a
:class:`DataConfig` and an :class:`OptimConfig`. Files: a ``[train]`` table in TOML (or the
same keys in JSON); ``model`` may name a ``preset`` and override parts of it::

    [train]
    steps = 4000
    batch_size = 1
    [train.model]
    preset = "tiny"
    shape = "gaussian"
    [train.optim]
    lr = 4e-4

Without a ``preset`` the model starts from :data:`DEFAULT_PRESET`; the keys given override it
and nothing else. :func:`layered_settings` stacks the layers of a command line: the defaults,
the preset, a settings file and options, each changing only the keys it names.

The run folder keeps the settings it was started with (``config.json``); a resumed run must
have the same settings except those in :data:`RESUMABLE_CHANGES`.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field, replace

from ..core.device import DEVICES
from ..io.settings import (ConfigError, config_from_dict, config_to_dict, merge_settings, nested_settings, read_config_file,
                           require, write_config_file)
from ..model.config import ModelConfig, from_overrides, preset

#: Settings that may differ between a run and its resumption (they do not change what a step computes).
RESUMABLE_CHANGES = ("steps", "val_every", "ckpt_every", "log_every", "keep_checkpoints", "data.workers",
                     "data.val_frames", "device")
#: The model preset of a run whose settings name none.
DEFAULT_PRESET = "tiny"
#: The base of **stored** run settings (a run folder's ``config.json``, a checkpoint's settings)
#: for keys they lack: what ``tiny`` was before it took the options of design §11.5. Stored
#: settings are complete for their version; a key added since (``refine.residual``,
#: ``ray_head``, ``anchors.placed``, ...) had its "off" value then, which ``tiny-paper`` holds.
STORED_BASE_PRESET = "tiny-paper"


@dataclass(frozen=True)
class DataConfig:
    """Where the frames come from.

    Attributes:
        train: info pickle of the training frames (nuScenes / SurroundOcc / Occ3D layout, or what
            ``quadtk synth`` writes), or a folder holding ``synth_infos_train.pkl``; None: the
            synthetic dataset under ``synth_root``, generated on first use.
        val: info pickle of the validation frames (None: ``synth_infos_val.pkl`` beside ``train``).
        data_root: folder the image paths are relative to (default: the pickle's folder).
        occ_root: folder of the ground-truth files (default: ``data_root``).
        occ_format: ``auto``, ``surroundocc`` or ``occ3d``.
        synth_root, synth_train, synth_val: the generated synthetic dataset (train / val frames;
            val uses seed 1, train seed 0).
        synth_shift: frames of the synthetic layout-shift split (``boulevard`` layout, seed 2),
            generated when an evaluation asks for it (``quadtk eval --split shift``).
        augment: random resize / crop / flip / colour jitter of the training images.
        workers: DataLoader worker processes.
        val_frames: validate on the first N frames only (0 = all).
    """

    train: str | None = None
    val: str | None = None
    data_root: str | None = None
    occ_root: str | None = None
    occ_format: str = "auto"
    synth_root: str = "data/synth"
    synth_train: int = 200
    synth_val: int = 50
    synth_shift: int = 50
    augment: bool = True
    workers: int = 0
    val_frames: int = 0

    def __post_init__(self) -> None:
        require(self.occ_format in ("auto", "surroundocc", "occ3d"), f"data.occ_format must be auto, surroundocc or occ3d, got {self.occ_format!r}")
        require(self.synth_train >= 1 and self.synth_val >= 1 and self.synth_shift >= 1,
                "data.synth_train, data.synth_val and data.synth_shift must be >= 1")
        require(self.workers >= 0 and self.val_frames >= 0, "data.workers and data.val_frames must be >= 0")


@dataclass(frozen=True)
class LrMultipliers:
    """Factors of ``optim.lr`` (and of the whole schedule) per group of parameters; the trunk's is
    ``model.backbone.lr_mult``. The paper's rate (4e-4) was set for ~560,000 frame presentations:
    a learned anchor, stored in a logit space, moves about ``lr`` per Adam step, which a run of a
    few thousand steps cannot afford (design §11.6).

    Attributes:
        anchors: the learned anchors' raw attributes and instance features (``model.anchors``).
        refine: every block's refine layer (the attributes it predicts or adds).
        heads: the ray head and the placed anchors' feature map.
    """

    anchors: float = 1.0
    refine: float = 1.0
    heads: float = 1.0

    def __post_init__(self) -> None:
        for name in ("anchors", "refine", "heads"):
            v = getattr(self, name)
            require(math.isfinite(v) and v > 0, f"optim.lr_mult.{name} must be a finite number > 0, got {v}")


@dataclass(frozen=True)
class TeacherConfig:
    """The set loss toward the fitter's primitives of each training frame
    (:mod:`quadtk.train.teacher`, design §11.7).

    Attributes:
        weight: the set loss's weight per supervised block (0 = off).
        folder: the teacher fits, ``<folder>/<token>/primitives.safetensors``
            (:func:`quadtk.train.teacher.fit_teachers`: ``quadtk fit`` of the training infos with
            the network's budget and ranges); every training frame needs one.
        unmatched: weight of the opacity of predicted primitives left without a teacher.
    """

    weight: float = 0.0
    folder: str | None = None
    unmatched: float = 1.0

    def __post_init__(self) -> None:
        require(math.isfinite(self.weight) and self.weight >= 0,
                f"teacher.weight must be a finite number >= 0, got {self.weight}")
        require(math.isfinite(self.unmatched) and self.unmatched >= 0,
                f"teacher.unmatched must be a finite number >= 0, got {self.unmatched}")
        require(self.weight == 0 or self.folder, "teacher.weight > 0 needs teacher.folder (the teacher fits)")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with a linear warm-up and a cosine decay to ``min_lr``; the trunk's learning rate is
    multiplied by ``model.backbone.lr_mult``, those of the anchors, refine layers and heads by
    ``lr_mult``.

    Attributes:
        lr, min_lr: peak and final learning rate; weight_decay: AdamW's.
        warmup: steps of linear warm-up from ``lr / 100``.
        grad_clip: clip the global gradient norm (0 = off).
        accumulate: micro-batches per optimizer step (gradient accumulation).
        lr_mult: :class:`LrMultipliers` (all 1: the paper's single rate).
    """

    lr: float = 4e-4
    min_lr: float = 4e-5
    weight_decay: float = 0.01
    warmup: int = 500
    grad_clip: float = 35.0
    accumulate: int = 1
    lr_mult: LrMultipliers = field(default_factory=LrMultipliers)

    def __post_init__(self) -> None:
        if isinstance(self.lr_mult, dict):  # OptimConfig(lr_mult={"anchors": 10.0})
            object.__setattr__(self, "lr_mult", LrMultipliers(**self.lr_mult))
        require(self.lr > 0 and 0 <= self.min_lr <= self.lr, f"need 0 <= optim.min_lr <= optim.lr, lr > 0; got {self.min_lr}, {self.lr}")
        require(self.warmup >= 0 and self.grad_clip >= 0 and self.weight_decay >= 0, "optim.warmup, grad_clip and weight_decay must be >= 0")
        require(self.accumulate >= 1, f"optim.accumulate must be >= 1, got {self.accumulate}")


@dataclass(frozen=True)
class TrainConfig:
    """A training run.

    Attributes:
        model: the network (default: the :data:`DEFAULT_PRESET` preset, ``tiny``).
        data, optim: see :class:`DataConfig`, :class:`OptimConfig`.
        steps: optimizer steps in all.
        batch_size: frames per process per micro-batch (the global batch is
            ``batch_size x accumulate x processes``).
        seed: seeds the model's initialisation, the order of the frames and the augmentation (>= 0).
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        val_every: steps between validations (0 = only at the end); the best by mIoU is kept.
        ckpt_every: steps between checkpoints (and one at the end).
        log_every: steps between log lines (``metrics.jsonl``, TensorBoard).
        keep_checkpoints: numbered checkpoints kept besides ``last.pt`` and ``best.pt``.
        visible_loss: score the occupancy loss only on the voxels the cameras see (traced for each
            training frame through its ground truth with the cameras of its augmented images,
            :func:`quadtk.data.raycast.camera_visibility`; inside the dataset's own mask, if any).
        teacher: the set loss toward each frame's fitted primitives (:class:`TeacherConfig`).
    """

    model: ModelConfig = field(default_factory=lambda: preset(DEFAULT_PRESET))
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    steps: int = 4000
    batch_size: int = 1
    seed: int = 0
    device: str = "auto"
    val_every: int = 500
    ckpt_every: int = 100
    log_every: int = 10
    keep_checkpoints: int = 2
    visible_loss: bool = False
    teacher: TeacherConfig = field(default_factory=TeacherConfig)

    def __post_init__(self) -> None:
        require(self.steps >= 1, f"steps must be >= 1, got {self.steps}")
        require(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        require(self.seed >= 0, f"seed must be >= 0, got {self.seed}")
        require(self.device in DEVICES, f"device must be one of {DEVICES}, got {self.device!r}")
        require(min(self.val_every, self.ckpt_every, self.log_every, self.keep_checkpoints) >= 0,
               "val_every, ckpt_every, log_every and keep_checkpoints must be >= 0")

    def replace(self, **changes) -> "TrainConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """Nested settings; ``model`` may hold ``preset = "name"`` (default :data:`DEFAULT_PRESET`)
        plus overrides of that preset."""
        d = dict(d)
        model = d.pop("model", None)
        cfg = config_from_dict(cls, d)
        if model is not None:
            try:
                cfg = replace(cfg, model=from_overrides(model, base=cfg.model))
            except ValueError as e:
                raise ConfigError(f"model: {e}") from None
        return cfg

    @classmethod
    def from_stored(cls, d: dict) -> "TrainConfig":
        """Stored run settings (:data:`STORED_BASE_PRESET`): a ``model`` without a preset is read
        over ``tiny-paper``, so that settings written before an option existed read with it off."""
        d = dict(d)
        if isinstance(d.get("model"), dict) and "preset" not in d["model"]:
            d["model"] = {"preset": STORED_BASE_PRESET, **d["model"]}
        return cls.from_dict(d)

    @classmethod
    def from_file(cls, path, stored: bool = False) -> "TrainConfig":
        """A settings file; ``stored``: a run folder's ``config.json`` (:meth:`from_stored`)."""
        d = read_config_file(path, table="train")
        try:
            return cls.from_stored(d) if stored else cls.from_dict(d)
        except ValueError as e:
            raise ConfigError(f"{path}: {e}") from None

    def save(self, path, overwrite: bool = True):
        return write_config_file(path, self.to_dict(), overwrite=overwrite)


def layered_settings(file=None, options: dict | None = None) -> dict:
    """The settings of a run, each layer over the one before: the defaults, the model's preset,
    a settings file, options (a command line's).

    Args:
        file: a ``.toml`` / ``.json`` settings file (its ``[train]`` table, or the top level); it
            changes only the keys it sets.
        options: settings by dotted path (``"optim.lr"``, ``"model.anchors.num"``,
            ``"model.preset"``), over the file's; ``None`` values are left out (not given).

    Returns:
        Nested settings for :meth:`TrainConfig.from_dict`, whose ``["model"]["preset"]`` is the
        preset that applies: the one in ``options``, else the file's, else :data:`DEFAULT_PRESET`.

    Raises:
        ConfigError: the file cannot be read, or its settings are not valid on their own (the
            message names the file).
    """
    d = {}
    if file is not None:
        d = read_config_file(file, table="train")
        try:
            TrainConfig.from_dict(d)
        except ValueError as e:
            raise ConfigError(f"{file}: {e}") from None
    d = merge_settings(d, nested_settings({k: v for k, v in (options or {}).items() if v is not None}))
    d["model"] = {"preset": DEFAULT_PRESET, **d.get("model", {})}
    return d


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(a: TrainConfig, b: TrainConfig, ignore=RESUMABLE_CHANGES) -> list[str]:
    """Dotted names of the settings that differ between ``a`` and ``b`` (``ignore`` left out)."""
    fa, fb = _flatten(a.to_dict()), _flatten(b.to_dict())
    keys = sorted(set(fa) | set(fb))
    return [k for k in keys if fa.get(k) != fb.get(k) and k not in ignore]
