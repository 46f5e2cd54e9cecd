"""QuadricFormer: six camera images in, semantic superquadrics out, decoded by the mixture op.

Pipeline (shapes for B scenes, N cameras, P primitives, D channels)::

    images (B, N, 3, H, W) ─ ResNetBackbone ─ Neck ─> L maps (B, N, D, H/s, W/s)
    Anchors ─> sq (B, P), x (B, P, D)
    blocks 1..n:      (sq, x) = EncoderBlock(sq, x, maps, views)
    prune_and_split   (k > 0: the k least contributing replaced by halves of the k largest)
    blocks n+1..n+m:  (sq, x) = EncoderBlock(...)
    OccupancyHead:    superquadric_mixture(sq, grid) -> P18 (B, 18, X, Y, Z)

Images are expected normalised with the ImageNet mean and std, ``lidar2img`` for the images as
given (after any resize / crop, as :class:`quadtk.data.OccupancyDataset` provides it); inside the
network the projections and the images' size travel as one :class:`~quadtk.core.views.Views`. The last
``head.supervise_last`` block outputs are supervised (:meth:`QuadricFormer.loss`).

Example:
    >>> from quadtk.model import QuadricFormer, preset
    >>> model = QuadricFormer(preset("tiny"))                      # doctest: +SKIP
    >>> out = model(batch["images"], batch["lidar2img"])           # doctest: +SKIP
    >>> loss = model.loss(out, batch["labels"], batch["mask"])     # doctest: +SKIP
    >>> sq, occ = model.predict(batch["images"], batch["lidar2img"])  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from ..core.classes import NUM_SEMANTIC
from ..core.superquadrics import Superquadrics
from ..core.views import Views
from ..ops import MixtureOutput
from .anchors import Anchors
from .backbone import Neck, ResNetBackbone, load_backbone_weights
from .blocks import EncoderBlock
from .config import ModelConfig
from .head import OccupancyHead
from .prune_split import prune_and_split
from .rays import PlacedAnchors, PlacedRays, RayHead, RayPrediction, ray_loss, surface_loss, surface_targets


@dataclass
class ModelOutput:
    """What :meth:`QuadricFormer.forward` returns.

    Attributes:
        layers: every block's superquadrics ``(B, P)``, in order (the last is the prediction).
        prune_split: ``(source, side)`` of the pruning-and-splitting step (``(B, P)`` each), or None.
        rays: the ray head's prediction (``ray_head.enabled``), else None.
        views: the cameras and image size the output was computed for (the ray loss marches them).
        placed: the rays of the placed anchors (:class:`~quadtk.model.rays.PlacedRays`), which
            sit in the slots after the learned ones, or None.
    """

    layers: list[Superquadrics]
    prune_split: tuple[torch.Tensor, torch.Tensor] | None = None
    rays: RayPrediction | None = None
    views: Views | None = None
    placed: PlacedRays | None = None

    @property
    def final(self) -> Superquadrics:
        return self.layers[-1]


#: Cameras per scene (the nuScenes rig).
CAMS = 6


class QuadricFormer(nn.Module):
    """The network (module docstring), for :data:`CAMS` cameras per scene and primitives with
    ``NUM_SEMANTIC`` (17) semantic channels, classes 0..16.

    Args:
        cfg: the configuration (:func:`quadtk.model.preset` gives the named ones).
        pretrained: read ``cfg.backbone.weights`` and the anchors' primitives file. A model that
            will receive a state dict (a checkpoint) is built with ``pretrained=False``: the
            trunk stays random and the anchors uniform (``cfg.anchors.num`` of them) until loaded.
    """

    def __init__(self, cfg: ModelConfig, pretrained: bool = True):
        super().__init__()
        self.cfg, self.cams, self.num_classes = cfg, CAMS, NUM_SEMANTIC
        self.backbone = ResNetBackbone(cfg.backbone)
        self.neck = Neck(self.backbone.out_channels, cfg.neck)
        self.proj = nn.Conv2d(cfg.neck.channels, cfg.dim, 1) if cfg.neck.channels != cfg.dim else nn.Identity()
        anchor_cfg = cfg.anchors
        if not pretrained and anchor_cfg.reads_file:
            anchor_cfg = type(anchor_cfg)(num=max(anchor_cfg.num, 1), seed=anchor_cfg.seed)
        self.anchors = Anchors(anchor_cfg, cfg.grid, cfg.ranges, cfg.dim, cfg.shape == "gaussian", NUM_SEMANTIC)
        self.blocks = nn.ModuleList(EncoderBlock(cfg, NUM_SEMANTIC, CAMS) for _ in range(cfg.num_blocks))
        self.head = OccupancyHead(cfg.head, cfg.grid)
        self.ray_head = RayHead(cfg.dim, cfg.ray_head, NUM_SEMANTIC) if cfg.ray_head.enabled else None
        self.placed = (PlacedAnchors(cfg.dim, cfg.anchors, cfg.ray_head, cfg.grid, cfg.shape == "gaussian")
                       if max(cfg.anchors.placed) > 0 else None)
        self.weights_report = None
        if pretrained and cfg.backbone.weights:
            self.weights_report = load_backbone_weights(self.backbone, cfg.backbone.weights)

    # -- parts ------------------------------------------------------------------------------
    @property
    def num_primitives(self) -> int:
        """P: the learned anchors plus those placed per frame on camera rays."""
        return self.anchors.num + (self.placed.count(self.cams) if self.placed is not None else 0)

    def image_features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """``(B, N, 3, H, W)`` → L maps ``(B, N, D, h_l, w_l)``."""
        B, N = images.shape[:2]
        maps = self.neck(self.backbone(images.flatten(0, 1)))
        return [self.proj(m).unflatten(0, (B, N)) for m in maps]

    def forward(self, images: torch.Tensor, lidar2img: torch.Tensor) -> ModelOutput:
        """Superquadrics of every block.

        Args:
            images: ``(B, N, 3, H, W)`` normalised; lidar2img: ``(B, N, 4, 4)`` for those images.
        """
        if images.dim() != 5 or lidar2img.shape[:2] != images.shape[:2] or lidar2img.shape[-2:] != (4, 4):
            raise ValueError(f"need images (B, N, 3, H, W) and lidar2img (B, N, 4, 4), got "
                             f"{tuple(images.shape)} and {tuple(lidar2img.shape)}")
        if images.shape[1] != self.cams:
            raise ValueError(f"the model was built for {self.cams} cameras, got {images.shape[1]}")
        maps = self.image_features(images)
        views = Views.of_images(images, lidar2img)
        sq, x = self.anchors(images.shape[0])
        rays = placed = None
        if self.ray_head is not None:
            level = maps[self.cfg.ray_head.level]
            rays = self.ray_head(level)
            if self.placed is not None:
                placed_sq, placed_x, placed = self.placed(rays, level, views)
                sq = Superquadrics(**{k: torch.cat([v, placed_sq.tensors()[k].to(v.dtype)], 1) for k, v in sq.tensors().items()})
                x = torch.cat([x, placed_x], 1)
        layers, plan = [], None
        for i, block in enumerate(self.blocks):
            if i == self.cfg.blocks and self.cfg.prune_split.k > 0:
                sq, x, plan = prune_and_split(sq, x, self.cfg.prune_split.k, self.cfg.prune_split.criterion)
            sq, x = block(sq, x, maps, views)
            layers.append(sq)
        return ModelOutput(layers=layers, prune_split=plan, rays=rays, views=views, placed=placed)

    def supervised(self, out: ModelOutput) -> list[Superquadrics]:
        return out.layers[-self.cfg.head.supervise_last:]

    def loss(self, out: ModelOutput, labels: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
        """``{"loss": total, "layers": [per supervised block], "occupancy": last MixtureOutput,
        "rays": {"depth", "class"(, "offset", "occupancy", "render", "pull")} or None}``; the total adds
        the ray head's weighted terms (the rendering loss on the last supervised block's occupancy)
        and, with ``anchors.placed_pull``, the placed anchors' pull toward their rays' first hits
        (:meth:`placed_pull`)."""
        terms, occ = [], None
        for sq in self.supervised(out):
            occ = self.head(sq)
            terms.append(self.head.loss(occ, labels, mask))
        total, rays = torch.stack(terms).sum(), None
        if out.rays is not None:
            c = self.cfg.ray_head
            r = ray_loss(out.rays, labels, self.cfg.grid, out.views, c, log_free=occ.log_free)
            total = total + c.depth_weight * r["depth"] + c.class_weight * r["class"]
            if "offset" in r:
                total = total + c.offset_weight * r["offset"]
            if "occupancy" in r:
                total = total + c.occupancy * r["occupancy"]
            if "render" in r:
                total = total + c.render * r["render"]
            if self.cfg.anchors.placed_pull > 0 and out.placed is not None:
                r["pull"] = self.placed_pull(out, labels)
                total = total + self.cfg.anchors.placed_pull * r["pull"]
            rays = {k: v.detach() for k, v in r.items()}
        return {"loss": total, "layers": [t.detach() for t in terms], "occupancy": occ, "rays": rays}

    def placed_pull(self, out: ModelOutput, labels: torch.Tensor) -> torch.Tensor:
        """The placed anchors' pull toward the ground truth's first hit on their rays
        (:func:`quadtk.model.rays.surface_loss`), averaged over every block's output: the anchors
        in the slots after the learned ones, those whose ray hits something, and after
        pruning-and-splitting only those the step left in place."""
        targets = surface_targets(labels, self.cfg.grid, out.views, out.placed, step=self.cfg.ray_head.step)
        hit = targets[2]
        L, M = self.anchors.num, out.placed.index.shape[1]
        terms = []
        for i, sq in enumerate(out.layers):
            valid = hit
            if out.prune_split is not None and i >= self.cfg.blocks:  # after the step: unchanged slots only
                valid = valid & (out.prune_split[1][:, L:L + M] == 0)
            terms.append(surface_loss(sq.means[:, L:L + M], sq.semantics[:, L:L + M], targets, valid))
        return torch.stack(terms).mean()

    @torch.no_grad()
    def predict(self, images: torch.Tensor, lidar2img: torch.Tensor) -> tuple[Superquadrics, MixtureOutput]:
        """Inference: the final superquadrics and their occupancy (no gradients)."""
        out = self.forward(images, lidar2img)
        return out.final, self.head(out.final)

    # -- bookkeeping ---------------------------------------------------------------------------
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by group: the trunk (``backbone``), the learned ``anchors``, the
        blocks' ``refine`` layers, the ``heads`` (ray head, placed anchors' features) and
        everything else (``other``: neck, attention, FFNs, sparse convolution, norms, embeddings)."""
        owner = {}
        parts = {"backbone": [self.backbone], "anchors": [self.anchors], "refine": [b.refine for b in self.blocks],
                 "heads": [m for m in (self.ray_head, self.placed) if m is not None]}
        for group, modules in parts.items():
            for m in modules:
                for p in m.parameters():
                    owner[id(p)] = group
        groups = {"backbone": [], "anchors": [], "refine": [], "heads": [], "other": []}
        for p in self.parameters():
            if p.requires_grad:
                groups[owner.get(id(p), "other")].append(p)
        return groups

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part: backbone, neck, anchors, encoder (all blocks)."""
        count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
        return {"backbone": count(self.backbone), "neck": count(self.neck) + count(self.proj),
                "anchors": count(self.anchors), "encoder": count(self.blocks)}
