"""Settings of the QuadricFormer network: small typed dataclasses and named presets.

A :class:`ModelConfig` holds the scene the whole network works in (the voxel ``grid`` and the
activation ``ranges`` of the primitives' attributes) and one dataclass per part (backbone, neck,
anchors, attention, sparse convolution, refine, pruning-and-splitting, head, ray head). Presets (:data:`PRESETS`, :func:`preset`):

- ``tiny``: ResNet-18 trunk, 112x200 images, 600 learned primitives, 64 channels, 2 + 2 blocks,
  with what makes it learn from its images in CPU hours (design §10, measured in BENCHMARKS.md,
  ``bench_train``): the ray head's dense image-plane supervision, 432 more primitives placed per
  frame on the rays it sees hit something (``anchors.placed = (6, 12)``, ``placed_select =
  "evidence"``), residual refinement, and only the last block supervised.
- ``tiny-paper``: the same network with the paper's recipe (no ray head, learned anchors only,
  attributes re-predicted by every block, the last two blocks supervised) — the baseline of
  ``bench_train``.
- ``nuscenes-1600``, ``nuscenes-6400``, ``nuscenes-12800``: the paper's settings — ResNet-101
  with modulated deformable convolution in stages 3-4 (stem, first stage and BN frozen),
  864x1600 images, FPN with 128 channels on C3-C5 plus one extra level, 4 blocks, then
  pruning-and-splitting and 2 more blocks.

Every config round-trips through :meth:`ModelConfig.to_dict` / :meth:`ModelConfig.from_dict`
and JSON/TOML files (:meth:`ModelConfig.save`, :meth:`ModelConfig.from_file`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from ..core.grid import GridSpec
from ..core.rays import DEPTH_SPACINGS
from ..core.superquadrics import SHAPES, ParamRanges
from ..io.settings import (ANY, config_from_dict, config_to_dict, drop_removed, merge_settings, move_settings,
                           read_config_file, require, write_config_file)
from ..losses import LOSS_KINDS
from ..ops.mixture import BACKENDS

RESNET_DEPTHS = (18, 34, 50, 101)
SPARSE_IMPLS = ("auto", "torch", "spconv")
PRUNE_CRITERIA = ("volume", "opacity_volume")
ANCHOR_INITS = ("uniform", "file")
#: How the rays of the placed anchors are chosen (:attr:`AnchorConfig.placed_select`).
PLACED_SELECTS = ("grid", "evidence")
HEAD_CLASS_WEIGHTS = ("default", "balanced")


#: Settings of earlier versions, read under their new names with a warning each.
RENAMED = {"head.loss": "head.loss_kind", "head.grid": "grid", "head.ranges": "ranges",
           "head.position_bound": "refine.position_bound"}

_SCREENED = "screened negative and removed on 2026-12-24, see docs/experiments.md"
#: Options that were removed (``quadtk.io.settings.drop_removed``): ``name: (off value, why)``.
#: Settings files and checkpoints written before that read as long as the option was off.
REMOVED = {
    "head.chamfer": (0.0, _SCREENED), "head.chamfer_points": (ANY, _SCREENED),
    "anchors.placed_inset": (0.0, _SCREENED), "anchors.placed_thickness": (0.0, _SCREENED),
    "anchors.init=prior": (None, _SCREENED),
}


def _read(d: dict) -> dict:
    """Settings of earlier versions made current: renamed keys moved, removed ones dropped."""
    return drop_removed(move_settings(d, RENAMED, "model", stacklevel=4), REMOVED, "model")


@dataclass(frozen=True)
class BackboneConfig:
    """The image trunk: a torchvision ResNet.

    Attributes:
        depth: 18, 34, 50 or 101.
        dcn_stages: stages (1-4) whose 3x3 convolutions are modulated deformable ones.
        frozen_stages: 0 = train everything; 1 = freeze the stem and stage 1; k = stem and 1..k.
        frozen_bn: batch norms with frozen statistics and affine parameters.
        weights: a weights file to start from (torchvision ResNet state dict, or an
            mmdet-style checkpoint with ``backbone.`` / ``img_backbone.`` prefixes); None: random.
        min_match: loading fails when fewer than this share of the trunk's tensors are found.
        lr_mult: learning-rate multiplier of the trunk (the training loop reads it).
    """

    depth: int = 101
    dcn_stages: tuple[int, ...] = (3, 4)
    frozen_stages: int = 1
    frozen_bn: bool = True
    weights: str | None = None
    min_match: float = 0.8
    lr_mult: float = 0.1

    def __post_init__(self) -> None:
        require(self.depth in RESNET_DEPTHS, f"backbone.depth must be one of {RESNET_DEPTHS}, got {self.depth}")
        require(all(s in (1, 2, 3, 4) for s in self.dcn_stages), f"backbone.dcn_stages must be in 1..4, got {self.dcn_stages}")
        require(0 <= self.frozen_stages <= 4, f"backbone.frozen_stages must be in 0..4, got {self.frozen_stages}")
        require(0.0 <= self.min_match <= 1.0, f"backbone.min_match must be in [0, 1], got {self.min_match}")
        require(self.lr_mult >= 0, f"backbone.lr_mult must be >= 0, got {self.lr_mult}")


@dataclass(frozen=True)
class NeckConfig:
    """Feature pyramid over C3-C5 (torchvision's FPN) plus ``extra_levels`` strided levels."""

    channels: int = 128
    extra_levels: int = 1

    def __post_init__(self) -> None:
        require(self.channels >= 1, f"neck.channels must be >= 1, got {self.channels}")
        require(0 <= self.extra_levels <= 3, f"neck.extra_levels must be in 0..3, got {self.extra_levels}")

    @property
    def levels(self) -> int:
        return 3 + self.extra_levels


@dataclass(frozen=True)
class AnchorConfig:
    """The learnable initial superquadrics.

    Attributes:
        num: number of primitives P (``init="file"``: the file is resampled to P; 0 = the file's P).
        init: ``uniform`` (positions uniform in the grid) or ``file`` (a primitives file).
        file: the primitives file for ``init="file"`` (e.g. ``quadtk fit`` output).
        scale: initial semi-axes in metres (uniform init).
        eps: initial exponents eps1 = eps2 (uniform init).
        opacity: initial opacity (uniform init).
        seed: seeds the positions and semantics of the uniform init.
        placed: ``(h, w)`` rays per camera from which anchors are **placed per frame** at the
            depth the ray head predicts (:class:`RayHeadConfig`; needs ``ray_head.enabled``):
            ``N x h x w`` anchors on top of the ``num`` learned ones, their instance features
            taken from the image features at the ray and their classes from the ray head's
            class prediction. ``(0, 0)``: none (the reference's anchors only).
        placed_scale: initial semi-axes of the placed anchors, metres.
        placed_select: which rays carry the ``N x h x w`` placed anchors. ``grid``: the centres
            of an ``(h, w)`` grid of cells over each image. ``evidence``: chosen per frame from
            every pixel of the ray head's level by what the head sees — the predicted surface
            points are thinned to one per ``placed_cell``-metre cell (the most confident ray of
            each cell), and the cells are taken in order of hit probability, rays whose first hit
            is not ground first (:func:`quadtk.model.rays.select_rays`).
        placed_cell: edge of the thinning cells of ``placed_select = "evidence"``, metres.
        placed_pull: weight of a primitive-level target for the placed anchors (0 = off): after
            every block, each placed anchor that still stands on its ray is pulled toward the
            point where that ray first meets the ground truth, and its class toward that voxel's
            (:func:`quadtk.model.rays.surface_loss`; design §10.9). The ground truth's own rays
            give every placed anchor a target, where the voxel loss gives a misplaced one only a
            reason to shrink.
    """

    num: int = 1600
    init: str = "uniform"
    file: str | None = None
    scale: float = 1.6
    eps: float = 1.05
    opacity: float = 0.5
    seed: int = 0
    placed: tuple[int, int] = (0, 0)
    placed_scale: float = 1.0
    placed_select: str = "grid"
    placed_cell: float = 2.0
    placed_pull: float = 0.0

    def __post_init__(self) -> None:
        require(self.placed_select in PLACED_SELECTS,
                f"anchors.placed_select must be one of {PLACED_SELECTS}, got {self.placed_select!r}")
        require(self.placed_cell > 0, f"anchors.placed_cell must be positive, got {self.placed_cell}")
        require(math.isfinite(self.placed_pull) and self.placed_pull >= 0,
                f"anchors.placed_pull must be a finite number >= 0, got {self.placed_pull}")
        require(len(self.placed) == 2 and min(self.placed) >= 0 and (min(self.placed) > 0 or max(self.placed) == 0),
                f"anchors.placed must be (h, w) rays per camera, both >= 1, or (0, 0) for none; got {self.placed}")
        require(self.placed_scale > 0, f"anchors.placed_scale must be positive, got {self.placed_scale}")
        require(self.init in ANCHOR_INITS, f"anchors.init must be one of {ANCHOR_INITS}, got {self.init!r}")
        require(self.init != "file" or self.file, "anchors.init = 'file' needs anchors.file")
        require(self.num >= 1 or (self.init == "file" and self.num == 0), f"anchors.num must be >= 1, got {self.num}")
        require(self.scale > 0 and self.eps > 0, "anchors.scale and anchors.eps must be positive")
        require(0 < self.opacity < 1, f"anchors.opacity must be in (0, 1), got {self.opacity}")

    @property
    def reads_file(self) -> bool:
        """Whether the learned anchors come from a primitives file."""
        return self.init == "file"


@dataclass(frozen=True)
class AttentionConfig:
    """Deformable cross-attention from primitives to the multi-view, multi-level features.

    Attributes:
        groups: channel groups with their own weights.
        fixed_scale: the 6 fixed key points sit at ``±fixed_scale * s`` on the local axes
            (plus the centre: 7 fixed points).
        learned_points: key points placed by the network within ``±learned_range * s``.
        learned_range: bound of the learned points, in units of the semi-axes.
        camera_embed: add an embedding of each camera's projection matrix to the weights' input.
        dropout: dropout on the output projection.
    """

    groups: int = 4
    fixed_scale: float = 0.45
    learned_points: int = 6
    learned_range: float = 3.0
    camera_embed: bool = True
    dropout: float = 0.0

    def __post_init__(self) -> None:
        require(self.groups >= 1 and self.learned_points >= 0, "attention.groups >= 1 and learned_points >= 0")
        require(self.fixed_scale >= 0 and self.learned_range >= 0, "attention scales must be >= 0")

    @property
    def num_points(self) -> int:
        return 7 + self.learned_points


@dataclass(frozen=True)
class SparseConvConfig:
    """Submanifold 3D convolution over the primitives' centres.

    Attributes:
        kernel: odd kernel size (cells).
        cell: cell size in metres; primitives in one cell are pooled (mean) first.
        impl: ``auto`` (spconv for CUDA tensors when installed, else the PyTorch one), ``torch``
            or ``spconv``; both read the same parameters.
    """

    kernel: int = 5
    cell: float = 1.0
    impl: str = "auto"

    def __post_init__(self) -> None:
        require(self.kernel >= 1 and self.kernel % 2 == 1, f"sparse_conv.kernel must be odd, got {self.kernel}")
        require(self.cell > 0, f"sparse_conv.cell must be positive, got {self.cell}")
        require(self.impl in SPARSE_IMPLS, f"sparse_conv.impl must be one of {SPARSE_IMPLS}, got {self.impl!r}")


@dataclass(frozen=True)
class RefineConfig:
    """The refine layer at the end of each block.

    Attributes:
        position_bound: bound of the per-block mean residual in metres (x, y, z). Files of
            earlier versions name it ``head.position_bound`` (read with a warning).
        residual: refine every attribute as a residual on the incoming superquadric's raw
            parameters (:func:`quadtk.core.deactivate`), with the output layer zero-initialised,
            so a new network's blocks pass the anchors through unchanged. Off (the reference):
            the mean moves by a residual, the other attributes are re-predicted outright.
    """

    position_bound: tuple[float, float, float] = (4.0, 4.0, 1.0)
    residual: bool = False

    def __post_init__(self) -> None:
        require(len(self.position_bound) == 3 and min(self.position_bound) > 0, "refine.position_bound must be 3 positive numbers")


@dataclass(frozen=True)
class PruneSplitConfig:
    """Pruning-and-splitting between the first ``blocks`` blocks and the ``extra_blocks``.

    Attributes:
        k: primitives pruned and split per scene, at most P // 2 (0 = off; the extra blocks still run).
        criterion: what "contributes least" means: ``volume`` (smallest superquadric volume)
            or ``opacity_volume`` (smallest opacity x volume).
        extra_blocks: blocks after the step.
    """

    k: int = 0
    criterion: str = "opacity_volume"
    extra_blocks: int = 2

    def __post_init__(self) -> None:
        require(self.k >= 0 and self.extra_blocks >= 0, "prune_split.k and extra_blocks must be >= 0")
        require(self.criterion in PRUNE_CRITERIA, f"prune_split.criterion must be one of {PRUNE_CRITERIA}, got {self.criterion!r}")


@dataclass(frozen=True)
class RayHeadConfig:
    """Dense supervision in the image plane: per camera pixel, the depth and class of the first
    occupied ground-truth voxel along its ray (:mod:`quadtk.data.rays`), predicted from one
    pyramid level by a light convolutional head (:mod:`quadtk.model.rays`).

    Attributes:
        enabled: build the head and add its losses to the training loss.
        level: the pyramid level it reads (0 = the finest); its pixels are the rays.
        bins: depth bins between ``depth_min`` and ``depth_max`` (plus one "no hit" bin).
        depth_min, depth_max: the depth range in metres (along the optical axis).
        spacing: ``increasing`` (bins widen linearly with depth) or ``uniform``.
        depth_weight, class_weight: weights of the depth cross-entropy (bins + no hit) and of the
            first-hit class cross-entropy (rays that hit, noise ignored).
        step: marching step of the targets, metres.
        offset: also predict, per bin, where in the bin the first hit lies (a fraction 0..1,
            sigmoid), trained by an L1 loss at the true bin of the rays that hit within
            ``depth_max``; anchors placed on the rays then sit at that depth, not at the bin's
            centre (GaussianFormer-2's lifter and BEVDepth-style heads regress such offsets).
        offset_weight: weight of that L1 loss (fractions of a bin).
        render: weight of the **rendering loss** (0 = off): the predicted occupancy of the last
            supervised block, marched along the same rays every ``render_step`` metres from
            ``depth_min`` to ``depth_max`` (trilinear samples of ``log(1 - p_occ)``), gives each
            ray the probability that its first hit lies in each depth bin or nowhere, scored
            by cross-entropy against the first hit's bin (:func:`quadtk.model.rays.render_hits`;
            RenderOcc / GaussRender supervise renderings of the prediction in the views).
            Unlike the voxel loss, it charges occupancy in front of a surface a camera sees
            and a ray that passes through the surface.
        render_step: the marching step of the rendering loss, metres (about a voxel: a sample
            counts ``render_step / voxel`` of its voxel's ``log(1 - p_occ)``).
        occupancy: weight of the **occupancy along the ray** (0 = off): the head also predicts,
            per depth bin, the share of the ray's samples in that bin that lie in occupied voxels
            (:func:`quadtk.core.rays.ray_occupancy`: behind the first hit too — what lies past the
            surface a camera sees), trained by a binary cross-entropy over the bins inside the
            grid (GaussianFormer-2's per-pixel occupancy distribution).
    """

    enabled: bool = False
    level: int = 0
    bins: int = 32
    depth_min: float = 1.0
    depth_max: float = 60.0
    spacing: str = "increasing"
    depth_weight: float = 1.0
    class_weight: float = 1.0
    step: float = 0.25
    offset: bool = False
    offset_weight: float = 1.0
    render: float = 0.0
    render_step: float = 0.5
    occupancy: float = 0.0

    def __post_init__(self) -> None:
        require(math.isfinite(self.occupancy) and self.occupancy >= 0,
                f"ray_head.occupancy must be a finite number >= 0, got {self.occupancy}")
        require(self.offset_weight >= 0, f"ray_head.offset_weight must be >= 0, got {self.offset_weight}")
        require(math.isfinite(self.render) and self.render >= 0, f"ray_head.render must be >= 0, got {self.render}")
        require(math.isfinite(self.render_step) and self.render_step > 0,
                f"ray_head.render_step must be positive, got {self.render_step}")
        require(self.level >= 0, f"ray_head.level must be >= 0, got {self.level}")
        require(self.bins >= 1, f"ray_head.bins must be >= 1, got {self.bins}")
        require(0 <= self.depth_min < self.depth_max, f"ray_head needs 0 <= depth_min < depth_max, got {self.depth_min}, {self.depth_max}")
        require(self.spacing in DEPTH_SPACINGS, f"ray_head.spacing must be one of {DEPTH_SPACINGS}, got {self.spacing!r}")
        require(self.depth_weight >= 0 and self.class_weight >= 0, "ray_head weights must be >= 0")
        require(self.step > 0, f"ray_head.step must be positive, got {self.step}")


@dataclass(frozen=True)
class HeadConfig:
    """The decoder: the mixture op on the model's grid (:attr:`ModelConfig.grid`), and the training loss.

    Attributes:
        threshold: the mixture's contribution threshold tau.
        backend: ``auto``, ``taichi`` or ``torch`` (:func:`quadtk.superquadric_mixture`).
        loss_kind: the loss kind (:data:`quadtk.losses.LOSS_KINDS`, as the fitter's
            ``loss.kind``): ``head`` (reference: 10 x weighted NLL + Lovász on occupied voxels)
            or ``fit``. Files of earlier versions name it ``loss`` (read with a warning).
        supervise_last: how many of the last blocks' outputs are supervised.
        class_weights: the NLL's weights per class: ``default`` (the loss kind's own: the
            reference network's table, close to uniform, for ``head``; uniform for ``fit``) or
            ``balanced`` (per scene, ``sqrt(median count / count)`` clipped to [1, 8] for the
            semantic classes present in its ground truth, as the fit loss's ``balanced``;
            :func:`quadtk.losses.balanced_class_weights`; empty 1).
        empty_weight: the empty class's NLL weight in that table, if set (the reference table
            has 0.5); lower makes a missed occupied voxel dearer against a false positive.
    """

    threshold: float = 0.01
    backend: str = "auto"
    loss_kind: str = "head"
    supervise_last: int = 2
    class_weights: str = "default"
    empty_weight: float | None = None

    def __post_init__(self) -> None:
        require(self.loss_kind in LOSS_KINDS, f"head.loss_kind must be one of {LOSS_KINDS}, got {self.loss_kind!r}")
        require(self.backend in BACKENDS, f"head.backend must be one of {BACKENDS}, got {self.backend!r}")
        require(self.supervise_last >= 1, f"head.supervise_last must be >= 1, got {self.supervise_last}")
        require(self.class_weights in HEAD_CLASS_WEIGHTS,
                f"head.class_weights must be one of {HEAD_CLASS_WEIGHTS}, got {self.class_weights!r}")
        require(self.empty_weight is None or (isinstance(self.empty_weight, (int, float))
                                               and math.isfinite(self.empty_weight) and self.empty_weight > 0),
                f"head.empty_weight must be a positive number, got {self.empty_weight!r}")


@dataclass(frozen=True)
class ModelConfig:
    """The whole network.

    Attributes:
        shape: ``superquadric``, or ``gaussian`` (eps1 = eps2 = 1: the GaussianFormer-style baseline).
        image_size: (height, width) the cameras' images are resized / cropped to.
        grid: the voxel grid of the scene (default SurroundOcc 200x200x16): where the anchors are
            placed, the embedding normalises the means, the sparse convolution bins them, the
            refine layer clamps them, and the head decodes; the frames must come on this grid.
        ranges: activation ranges of the primitives' scales and exponents (anchors, refine).
            Files of earlier versions name these two ``head.grid`` and ``head.ranges`` (read
            with a warning).
        dim: width of the instance features; ffn_dim: hidden width of the FFNs.
        blocks: encoder blocks before pruning-and-splitting (see :class:`PruneSplitConfig`).
    """

    shape: str = "superquadric"
    image_size: tuple[int, int] = (864, 1600)
    grid: GridSpec = field(default_factory=GridSpec.surroundocc)
    ranges: ParamRanges = field(default_factory=lambda: ParamRanges(0.01, 3.2, 0.1, 2.0))
    dim: int = 128
    ffn_dim: int = 512
    blocks: int = 4
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    neck: NeckConfig = field(default_factory=NeckConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    attention: AttentionConfig = field(default_factory=AttentionConfig)
    sparse_conv: SparseConvConfig = field(default_factory=SparseConvConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    prune_split: PruneSplitConfig = field(default_factory=PruneSplitConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    ray_head: RayHeadConfig = field(default_factory=RayHeadConfig)

    def __post_init__(self) -> None:
        require(self.shape in SHAPES, f"shape must be one of {SHAPES}, got {self.shape!r}")
        require(len(self.image_size) == 2 and min(self.image_size) >= 32, f"image_size must be (H, W) >= 32, got {self.image_size}")
        require(self.dim >= 1 and self.ffn_dim >= 1 and self.blocks >= 1, "dim, ffn_dim and blocks must be >= 1")
        require(self.dim % self.attention.groups == 0, f"dim {self.dim} must be divisible by attention.groups {self.attention.groups}")
        require(self.ray_head.level < self.neck.levels,
                f"ray_head.level {self.ray_head.level} must be below the neck's {self.neck.levels} levels")
        require(max(self.anchors.placed) == 0 or self.ray_head.enabled,
                "anchors.placed needs ray_head.enabled (the placed anchors sit at its predicted depths)")
        require(self.head.supervise_last <= self.num_blocks,
               f"head.supervise_last ({self.head.supervise_last}) exceeds the {self.num_blocks} blocks")
        if self.anchors.placed_select == "evidence" and max(self.anchors.placed) > 0:
            (h, w), (lh, lw) = self.anchors.placed, self.level_size(self.ray_head.level)
            require(h * w <= lh * lw, f"anchors.placed {h} x {w} asks for more anchors per camera than the ray head's "
                                      f"level {self.ray_head.level} has pixels ({lh} x {lw} at image_size {tuple(self.image_size)})")

    def level_size(self, level: int) -> tuple[int, int]:
        """``(h, w)`` of pyramid level ``level`` (stride 8 x 2**level): every stride-2 layer of the
        trunk and of the extra levels pads so that it halves rounding up."""
        size = tuple(self.image_size)
        for _ in range(3 + level):
            size = tuple(-(-n // 2) for n in size)
        return size

    @property
    def num_blocks(self) -> int:
        return self.blocks + self.prune_split.extra_blocks

    @property
    def num_primitives(self) -> int:
        return self.anchors.num

    def replace(self, **changes) -> "ModelConfig":
        return replace(self, **changes)

    # -- serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        return config_from_dict(cls, _read(d))

    def save(self, path, overwrite: bool = True):
        """Write as ``.json`` or ``.toml`` (a ``[model]`` table)."""
        return write_config_file(path, self.to_dict(), table="model", overwrite=overwrite)

    @classmethod
    def from_file(cls, path) -> "ModelConfig":
        """Read a ``.json`` / ``.toml`` file: a ``[model]`` table, or the settings at the top level.

        A ``preset = "name"`` key starts from that preset; the other keys override it.
        """
        d = read_config_file(path, table="model")
        try:
            return from_overrides(d)
        except ValueError as e:
            raise type(e)(f"{path}: {e}") from None


def _tiny_paper() -> ModelConfig:
    return ModelConfig(
        shape="superquadric",
        image_size=(112, 200),
        dim=64,
        ffn_dim=256,
        blocks=2,
        backbone=BackboneConfig(depth=18, dcn_stages=(), frozen_stages=0, frozen_bn=False, lr_mult=1.0),
        neck=NeckConfig(channels=64, extra_levels=0),
        anchors=AnchorConfig(num=600, scale=1.6),
        attention=AttentionConfig(groups=4, learned_points=6),
        sparse_conv=SparseConvConfig(kernel=5, cell=2.0),
        prune_split=PruneSplitConfig(k=100, extra_blocks=2),
        head=HeadConfig(supervise_last=2),
    )


def _tiny() -> ModelConfig:
    paper = _tiny_paper()
    return paper.replace(
        ray_head=RayHeadConfig(enabled=True),
        anchors=replace(paper.anchors, placed=(6, 12), placed_select="evidence"),
        refine=replace(paper.refine, residual=True),
        head=replace(paper.head, supervise_last=1),
    )


def _nuscenes(p: int) -> ModelConfig:
    scale_max = 2.5 if p >= 12800 else 3.2
    return ModelConfig(
        anchors=AnchorConfig(num=p),
        prune_split=PruneSplitConfig(k=p // 2, extra_blocks=2),
        ranges=ParamRanges(0.01, scale_max, 0.1, 2.0),
    )


PRESETS = {
    "tiny": _tiny,
    "tiny-paper": _tiny_paper,
    "nuscenes-1600": lambda: _nuscenes(1600),
    "nuscenes-6400": lambda: _nuscenes(6400),
    "nuscenes-12800": lambda: _nuscenes(12800),
}


def preset(name: str) -> ModelConfig:
    """The named preset (see the module docstring)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]()


def from_overrides(d: dict, base: ModelConfig | None = None) -> ModelConfig:
    """``base`` (or ``d["preset"]``, or the defaults) with the nested settings of ``d`` on top."""
    d = _read(d)
    name = d.pop("preset", None)
    if name is not None:
        base = preset(name)
    start = config_to_dict(base if base is not None else ModelConfig())
    return config_from_dict(ModelConfig, merge_settings(start, d))


__all__ = [
    "AnchorConfig", "AttentionConfig", "BackboneConfig", "HeadConfig", "ModelConfig", "NeckConfig",
    "PRESETS", "PruneSplitConfig", "RayHeadConfig", "RefineConfig", "SparseConvConfig", "from_overrides", "preset",
]
