"""QuadricFormer: six camera images in, semantic superquadrics out, decoded by the mixture op.

Pipeline (shapes for B scenes, N cameras, P primitives, D channels)::

    images (B, N, 3, H, W) ─ ResNetBackbone ─ Neck ─> L maps (B, N, D, H/s, W/s)
    Anchors ─> sq (B, P), x (B, P, D)
    blocks 1..n:      (sq, x) = EncoderBlock(sq, x, maps, lidar2img)
    prune_and_split   (k > 0: the k least contributing replaced by halves of the k largest)
    blocks n+1..n+m:  (sq, x) = EncoderBlock(...)
    OccupancyHead:    superquadric_mixture(sq, grid) -> P18 (B, 18, X, Y, Z)

Images are expected normalised with the ImageNet mean and std, ``lidar2img`` for the images as
given (after any resize / crop, as :class:`quadtk.data.OccupancyDataset` provides it). The last
``head.supervise_last`` block outputs are supervised (:meth:`QuadricFormer.loss`).

Example:
    >>> from quadtk.model import QuadricFormer, preset
    >>> model = QuadricFormer(preset("tiny"))                      # doctest: +SKIP
    >>> out = model(batch["images"], batch["lidar2img"])           # doctest: +SKIP
    >>> loss = model.loss(out, batch["labels"], batch["mask"])     # doctest: +SKIP
    >>> sq, occ = model.predict(batch["images"], batch["lidar2img"])  # doctest: +SKIP
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
import torch.nn as nn

from ..core.classes import NUM_SEMANTIC
from ..core.superquadrics import Superquadrics
from ..ops import MixtureOutput
from .anchors import Anchors
from .backbone import Neck, ResNetBackbone, load_backbone_weights
from .blocks import EncoderBlock
from .config import ModelConfig
from .head import OccupancyHead
from .prune_split import prune_and_split


@dataclass
class ModelOutput:
    """What :meth:`QuadricFormer.forward` returns.

    Attributes:
        layers: every block's superquadrics ``(B, P)``, in order (the last is the prediction).
        prune_split: ``(source, side)`` of the pruning-and-splitting step (``(B, P)`` each), or None.
        timings: seconds spent in ``backbone`` (trunk + neck) and ``encoder`` when timing was asked for.
    """

    layers: list[Superquadrics]
    prune_split: tuple[torch.Tensor, torch.Tensor] | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def final(self) -> Superquadrics:
        return self.layers[-1]


class QuadricFormer(nn.Module):
    """The network (module docstring).

    Args:
        cfg: the configuration (:func:`quadtk.model.preset` gives the named ones).
        cams: cameras per scene.
        pretrained: read ``cfg.backbone.weights`` and the anchors' primitives file. A model that
            will receive a state dict (a checkpoint) is built with ``pretrained=False``: the
            trunk stays random and the anchors uniform (``cfg.anchors.num`` of them) until loaded.
        num_classes: semantic channels of a primitive (17: classes 0..16).
    """

    def __init__(self, cfg: ModelConfig, cams: int = 6, pretrained: bool = True, num_classes: int = NUM_SEMANTIC):
        super().__init__()
        self.cfg, self.cams, self.num_classes = cfg, cams, num_classes
        self.backbone = ResNetBackbone(cfg.backbone)
        self.neck = Neck(self.backbone.out_channels, cfg.neck)
        self.proj = nn.Conv2d(cfg.neck.channels, cfg.dim, 1) if cfg.neck.channels != cfg.dim else nn.Identity()
        anchor_cfg = cfg.anchors
        if not pretrained and anchor_cfg.init == "file":
            anchor_cfg = type(anchor_cfg)(num=max(anchor_cfg.num, 1), seed=anchor_cfg.seed)
        self.anchors = Anchors(anchor_cfg, cfg.head.grid, cfg.head.ranges, cfg.dim, cfg.shape == "gaussian", num_classes)
        self.blocks = nn.ModuleList(EncoderBlock(cfg, num_classes, cams) for _ in range(cfg.num_blocks))
        self.head = OccupancyHead(cfg.head)
        self.weights_report = None
        if pretrained and cfg.backbone.weights:
            self.weights_report = load_backbone_weights(self.backbone, cfg.backbone.weights)

    # -- parts ------------------------------------------------------------------------------
    @property
    def num_primitives(self) -> int:
        return self.anchors.num

    def image_features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """``(B, N, 3, H, W)`` → L maps ``(B, N, D, h_l, w_l)``."""
        B, N = images.shape[:2]
        maps = self.neck(self.backbone(images.flatten(0, 1)))
        return [self.proj(m).unflatten(0, (B, N)) for m in maps]

    def forward(self, images: torch.Tensor, lidar2img: torch.Tensor, timed: bool = False) -> ModelOutput:
        """Superquadrics of every block.

        Args:
            images: ``(B, N, 3, H, W)`` normalised; lidar2img: ``(B, N, 4, 4)`` for those images.
            timed: record the seconds of the trunk and the encoder in ``timings`` (on a GPU each
                time point waits for the GPU's queued work).
        """
        if images.dim() != 5 or lidar2img.shape[:2] != images.shape[:2] or lidar2img.shape[-2:] != (4, 4):
            raise ValueError(f"need images (B, N, 3, H, W) and lidar2img (B, N, 4, 4), got "
                             f"{tuple(images.shape)} and {tuple(lidar2img.shape)}")
        if images.shape[1] != self.cams:
            raise ValueError(f"the model was built for {self.cams} cameras, got {images.shape[1]}")
        sync = torch.cuda.synchronize if timed and images.is_cuda else (lambda: None)
        sync()
        t0 = time.perf_counter()
        maps = self.image_features(images)
        sync()
        t1 = time.perf_counter()
        hw = tuple(images.shape[-2:])
        sq, x = self.anchors(images.shape[0])
        layers, plan = [], None
        for i, block in enumerate(self.blocks):
            if i == self.cfg.blocks and self.cfg.prune_split.k > 0:
                sq, x, plan = prune_and_split(sq, x, self.cfg.prune_split.k, self.cfg.prune_split.criterion)
            sq, x = block(sq, x, maps, lidar2img, hw)
            layers.append(sq)
        sync()
        timings = {"backbone": t1 - t0, "encoder": time.perf_counter() - t1} if timed else {}
        return ModelOutput(layers=layers, prune_split=plan, timings=timings)

    def supervised(self, out: ModelOutput) -> list[Superquadrics]:
        return out.layers[-self.cfg.head.supervise_last:]

    def loss(self, out: ModelOutput, labels: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
        """``{"loss": total, "layers": [per supervised block], "occupancy": last MixtureOutput}``."""
        terms, occ = [], None
        for sq in self.supervised(out):
            occ = self.head(sq)
            terms.append(self.head.loss(occ, labels, mask))
        return {"loss": torch.stack(terms).sum(), "layers": [t.detach() for t in terms], "occupancy": occ}

    @torch.no_grad()
    def predict(self, images: torch.Tensor, lidar2img: torch.Tensor) -> tuple[Superquadrics, MixtureOutput]:
        """Inference: the final superquadrics and their occupancy (no gradients)."""
        out = self.forward(images, lidar2img)
        return out.final, self.head(out.final)

    # -- bookkeeping ---------------------------------------------------------------------------
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters of the trunk (``backbone``) and of everything else (``other``)."""
        trunk = {id(p) for p in self.backbone.parameters()}
        groups = {"backbone": [], "other": []}
        for p in self.parameters():
            if p.requires_grad:
                groups["backbone" if id(p) in trunk else "other"].append(p)
        return groups

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part: backbone, neck, anchors, encoder (all blocks)."""
        count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
        return {"backbone": count(self.backbone), "neck": count(self.neck) + count(self.proj),
                "anchors": count(self.anchors), "encoder": count(self.blocks)}
