"""The ray head (depth and class per image ray) and the anchors it places per frame.

**Ray head** (:class:`RayHead`, settings :class:`~quadtk.model.config.RayHeadConfig`): on one
pyramid level, a 3x3 convolution, ReLU and a 1x1 convolution predict for every feature pixel —
one camera ray through the pixel's centre — a distribution over ``K`` depth bins plus a "no hit"
bin (:class:`quadtk.core.rays.DepthBins`), the class (0..16) of the first occupied voxel and, with
``ray_head.offset``, where in each bin the hit lies; with ``ray_head.occupancy``, the occupied
share of each bin along the ray (past the first hit too).
Its targets come from the ground-truth grid itself (:func:`quadtk.core.rays.first_hits`, marched
through the same views the network sees), so the trunk gets a dense, per-pixel signal from the
first step without LiDAR or extra labels; :func:`ray_loss` scores it (cross-entropy on the bins;
cross-entropy on the class where the ray hit something that is not noise; L1 on the in-bin
fraction at the true bin of the rays that hit within the bins).

**Rendering loss** (``ray_head.render``, :func:`render_loss`): the predicted occupancy is marched
along the same rays (:func:`render_hits`: where it puts each ray's first hit, over the same depth
bins) and scored against the same first hits, so occupancy in front of a surface a camera sees,
and a surface left empty, cost — what the voxel loss, scoring each voxel alone, lets a smeared
prediction get away with.

**Placed anchors** (:class:`PlacedAnchors`, ``anchors.placed = (h, w)``): ``N x h x w`` rays per
frame — with ``anchors.placed_select = "grid"`` the cell centres of an ``(h, w)`` grid per camera
(as :func:`quadtk.core.rays.ray_grid`; the head's outputs and the image features are sampled
bilinearly there), with ``"evidence"`` the pixels of the head's level chosen by
:func:`select_rays` from what the head predicts — and one superquadric is put on each ray at
its most likely depth bin — at the bin's centre, or at the predicted fraction of the bin with
``ray_head.offset`` — (the farthest bin's end where "no hit" is most likely),
clamped into the grid, with the predicted class distribution, semi-axes ``placed_scale``,
identity rotation and the anchors' exponents and opacity. Its instance feature is a linear map
of the image feature at the ray. The placement itself carries no gradient (the depth head learns
from its own loss, as GaussianFormer-2's lifter does); the features do, into the trunk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..core.classes import NOISE, NUM_SEMANTIC
from ..core.grid import GridSpec
from ..core.rays import DepthBins, first_hits, ray_grid, ray_occupancy
from ..core.superquadrics import Superquadrics
from ..core.views import Views
from .config import AnchorConfig, RayHeadConfig


def depth_bins(cfg: RayHeadConfig) -> DepthBins:
    return DepthBins(cfg.bins, cfg.depth_min, cfg.depth_max, cfg.spacing)


@dataclass
class RayPrediction:
    """What the ray head predicts for ``(h, w)`` rays per camera (through the centres of an
    ``(h, w)`` grid of cells over each image).

    Attributes:
        depth: ``(B, N, K + 1, h, w)`` logits over the depth bins and "no hit" (last).
        classes: ``(B, N, C, h, w)`` logits of the first hit's class.
        offset: ``(B, N, K, h, w)`` logits (sigmoid: the fraction of the bin, 0 = its near edge)
            of where in each bin the hit lies, or None without ``ray_head.offset``.
        occupancy: ``(B, N, K, h, w)`` logits (sigmoid) of the occupied share of each bin along
            the ray, or None without ``ray_head.occupancy``.
    """

    depth: torch.Tensor
    classes: torch.Tensor
    offset: torch.Tensor | None = None
    occupancy: torch.Tensor | None = None


class RayHead(nn.Module):
    """``(B, N, D, h, w)`` features of one level → :class:`RayPrediction` (module docstring)."""

    def __init__(self, dim: int, cfg: RayHeadConfig, num_classes: int = NUM_SEMANTIC):
        super().__init__()
        self.cfg, self.num_classes = cfg, num_classes
        extra = (cfg.bins if cfg.offset else 0) + (cfg.bins if cfg.occupancy > 0 else 0)
        self.net = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.ReLU(inplace=True),
                                 nn.Conv2d(dim, cfg.bins + 1 + num_classes + extra, 1))

    def forward(self, fmap: torch.Tensor) -> RayPrediction:
        """Channels: depth bins and "no hit", classes, then the offsets and the occupancy if on."""
        B, N = fmap.shape[:2]
        out = self.net(fmap.flatten(0, 1)).unflatten(0, (B, N))
        k, c, K = self.cfg.bins + 1, self.num_classes, self.cfg.bins
        at = k + c
        offset = occupancy = None
        if self.cfg.offset:
            offset, at = out[:, :, at:at + K], at + K
        if self.cfg.occupancy > 0:
            occupancy = out[:, :, at:at + K]
        return RayPrediction(out[:, :, :k], out[:, :, k:k + c], offset, occupancy)


def ray_loss(pred: RayPrediction, labels: torch.Tensor, grid: GridSpec, views: Views,
             cfg: RayHeadConfig, log_free: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """``{"depth", "class"}`` (and ``"offset"`` with ``ray_head.offset``, ``"occupancy"`` with
    ``ray_head.occupancy > 0``, ``"render"`` with ``ray_head.render > 0`` and ``log_free`` given)
    losses against the first hits (the occupancy: against the occupancy along the rays) in ``labels``.

    Args:
        pred: the head's output for the images of ``views``.
        labels: ``(B, X, Y, Z)`` ground truth on ``grid``.
        log_free: ``(B, X, Y, Z)`` ``log(1 - p_occ)`` of the prediction on ``grid``, for the
            rendering loss (:func:`render_hits`) on the same rays.
    """
    h, w = pred.depth.shape[-2:]
    bins = depth_bins(cfg)
    with torch.no_grad():
        hits = first_hits(labels, grid, views, (h, w), step=cfg.step)
        target_bin = bins.index(hits.depth)  # (B, N, h, w), K = no hit
    depth = F.cross_entropy(pred.depth.flatten(0, 1).float(), target_bin.flatten(0, 1))
    cls_target = torch.where(hits.hit & (hits.classes != NOISE), hits.classes, torch.full_like(hits.classes, -100))
    if (cls_target >= 0).any():
        cls = F.cross_entropy(pred.classes.flatten(0, 1).float(), cls_target.flatten(0, 1), ignore_index=-100)
    else:
        cls = pred.classes.sum() * 0.0
    out = {"depth": depth, "class": cls}
    if pred.offset is not None:
        out["offset"] = _offset_loss(pred.offset, hits.depth, target_bin, bins)
    if pred.occupancy is not None:
        with torch.no_grad():
            target, valid = ray_occupancy(labels, grid, views, (h, w), bins, step=cfg.step)
        logits = pred.occupancy.float().movedim(2, -1)  # (B, N, h, w, K)
        out["occupancy"] = F.binary_cross_entropy_with_logits(logits[valid], target[valid]) if valid.any() \
            else logits.sum() * 0.0
    if cfg.render > 0 and log_free is not None:
        out["render"] = render_loss(log_free, grid, views, (h, w), bins, target_bin, cfg.render_step)
    return out


#: Added to the probability that the true bin stops the ray before its log is taken.
RENDER_EPS = 1e-4


def _march_prediction(log_free: torch.Tensor, grid: GridSpec, views: Views, ray_hw: tuple[int, int], bins: DepthBins,
                      step: float) -> torch.Tensor:
    """``(B, N, h, w, K)`` per ray and depth bin: the sum of its samples' ``l_j step / v``
    (:func:`render_hits`), the log of the probability that the ray crosses the bin free."""
    B, N = views.lidar2img.shape[:2]
    h, w = ray_hw
    dev, dtype = log_free.device, log_free.dtype
    centres, dirs = ray_grid(views.to(dev), ray_hw)  # (B, N, 3), (B, N, h, w, 3)
    T = max(1, math.ceil((bins.max - bins.min) / step - 1e-9))
    depth = (bins.min + (torch.arange(T, device=dev, dtype=torch.float32) + 0.5) * step).clamp_max(bins.max)
    pts = centres[:, :, None, None, None, :] + depth[:, None] * dirs[:, :, :, :, None, :]  # (B, N, h, w, T, 3)
    lo = torch.tensor(grid.origin, dtype=torch.float32, device=dev)
    extent = torch.tensor(grid.shape, dtype=torch.float32, device=dev) * torch.tensor(grid.voxel_size, device=dev)
    coords = ((pts - lo) / extent * 2.0 - 1.0).flip(-1)  # grid_sample's (x, y, z) index (W, H, D) = our (Z, Y, X)
    lf = F.grid_sample(log_free[:, None], coords.reshape(B, 1, 1, -1, 3).to(dtype), mode="bilinear",
                       padding_mode="zeros", align_corners=False).reshape(B, N, h, w, T)
    lf = lf * (step / math.prod(grid.voxel_size) ** (1.0 / 3.0))
    return lf.new_zeros(B, N, h, w, bins.count).index_add(-1, bins.index(depth), lf)


def render_hits(log_free: torch.Tensor, grid: GridSpec, views: Views, ray_hw: tuple[int, int], bins: DepthBins,
                step: float = 0.5) -> torch.Tensor:
    """Where the predicted occupancy puts each ray's first hit: ``(B, N, K + 1, h, w)``
    probabilities over the depth bins and "no hit" (last), summing to 1 per ray.

    The rays are those of :func:`quadtk.core.rays.ray_grid` (the cell centres of an ``(h, w)``
    grid per camera), sampled at depths ``bins.min + (j + 1/2) step`` up to ``bins.max``.
    Sample j reads ``l_j = log(1 - p_occ)`` trilinearly at its point (0 outside the grid: empty)
    and stands for ``step`` metres of the ray, so it stops the ray with probability
    ``a_j = 1 - exp(l_j step / v)`` (``v`` the voxel's edge, the cube root of its volume); the
    first hit lies at sample j with probability ``a_j prod_{i<j} (1 - a_i)``, summed per bin,
    and nowhere with ``prod_j (1 - a_j)`` — the ground truth's first hit (first occupied voxel
    along the ray) read as a distribution. Differentiable in ``log_free``; the rays are not.

    Args:
        log_free: ``(B, X, Y, Z)`` ``log(1 - p_occ)`` (:attr:`quadtk.ops.MixtureOutput.log_free`).
        grid: its grid; views: the ``(B, N)`` cameras; ray_hw: rays per camera; bins: the depth
            bins; step: metres between samples.
    """
    free = _march_prediction(log_free, grid, views, ray_hw, bins, step)  # (B, N, h, w, K)
    before = torch.cumsum(free, -1) - free
    probs = torch.cat([torch.exp(before) * -torch.expm1(free), torch.exp(free.sum(-1, keepdim=True))], -1)
    return probs.permute(0, 1, 4, 2, 3)


def render_loss(log_free: torch.Tensor, grid: GridSpec, views: Views, ray_hw: tuple[int, int], bins: DepthBins,
                target_bin: torch.Tensor, step: float = 0.5) -> torch.Tensor:
    """Mean over the rays of ``-log P(true bin)`` under :func:`render_hits`, computed in parts
    so that it keeps a gradient however wrong the prediction: ``P(k) = F_k (1 - G_k)`` with
    ``F_k`` the probability of crossing bins ``0..k-1`` free and ``G_k`` that of crossing bin k
    free, so the loss is ``-log F_k`` (linear in the samples' ``log(1 - p_occ)``: occupancy in
    front of the true hit always costs) plus ``-log(1 - G_k + 1e-4)`` (occupancy missing at the
    hit; bounded where the prediction has none); a ray that hits nothing (``k = K``) pays
    ``-log F_K``, all the occupancy along it.

    Args:
        target_bin: ``(B, N, h, w)`` int64 bins 0..K (K = no hit), e.g. ``bins.index`` of
            :func:`quadtk.core.rays.first_hits`' depths; the rest as :func:`render_hits`.
    """
    free = _march_prediction(log_free, grid, views, ray_hw, bins, step)  # (B, N, h, w, K)
    crossed = F.pad(torch.cumsum(free, -1), (1, 0))  # (B, N, h, w, K + 1): log F_k, k = 0..K
    k = target_bin[..., None]
    front = -crossed.gather(-1, k)[..., 0]
    inside = F.pad(free, (0, 1)).gather(-1, k)[..., 0]  # log G_k (0 for "no hit")
    surface = -torch.log(-torch.expm1(inside) + RENDER_EPS)
    surface = torch.where(target_bin < bins.count, surface, torch.zeros_like(surface))
    return (front + surface).mean()


def _offset_loss(offset: torch.Tensor, depth: torch.Tensor, target_bin: torch.Tensor, bins: DepthBins) -> torch.Tensor:
    """Mean L1 between the predicted and the true fraction of the true bin, over the rays whose
    first hit lies in a bin (``offset`` ``(B, N, K, h, w)`` logits; the rest ``(B, N, h, w)``)."""
    inside = target_bin < bins.count
    if not inside.any():
        return offset.sum() * 0.0
    e = bins.edges(depth.device)
    k = target_bin[inside]
    frac = ((depth[inside].float() - e[k]) / (e[k + 1] - e[k])).clamp(0, 1)
    pred = torch.sigmoid(offset.float().movedim(2, -1)[inside].gather(1, k[:, None])[:, 0])
    return (pred - frac).abs().mean()


def predicted_depth(depth_logits: torch.Tensor, offset_logits: torch.Tensor | None, bins: DepthBins) -> torch.Tensor:
    """The depth ``(B, N, h, w)`` of each ray's most likely bin: the bin's centre, or with offsets
    its near edge plus the predicted fraction of its width; ``bins.max`` where "no hit" wins."""
    k = depth_logits.argmax(2)  # (B, N, h, w), K = no hit
    e = bins.edges(depth_logits.device)
    kb = k.clamp_max(bins.count - 1)
    if offset_logits is None:
        d = bins.centres(depth_logits.device)[kb]
    else:
        frac = torch.sigmoid(offset_logits.float().gather(2, kb[:, :, None])[:, :, 0])
        d = e[kb] + frac * (e[kb + 1] - e[kb])
    return torch.where(k == bins.count, e[-1].expand_as(d), d)


def _sample(maps: torch.Tensor, ray_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples ``(B, N, C, h, w)`` of ``(B, N, C, h_l, w_l)`` maps at the centres of an
    ``(h, w)`` grid of image cells (``align_corners=False`` keeps centres on centres)."""
    B, N, C = maps.shape[:3]
    h, w = ray_hw
    ys = (torch.arange(h, device=maps.device, dtype=maps.dtype) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, device=maps.device, dtype=maps.dtype) + 0.5) / w * 2 - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    g = torch.stack([gx, gy], -1).expand(B * N, h, w, 2)
    return F.grid_sample(maps.flatten(0, 1), g, mode="bilinear", padding_mode="border",
                         align_corners=False).unflatten(0, (B, N))


#: Classes 11-14 (driveable surface, other flat, sidewalk, terrain): the ground.
GROUND_CLASSES = (11, 12, 13, 14)
#: How much a ray whose first hit is ground counts against one that is not, when the placed
#: anchors' rays are chosen by evidence.
GROUND_PRIORITY = 0.25


def select_rays(score: torch.Tensor, points: torch.Tensor, grid: GridSpec, cell: float, count: int) -> torch.Tensor:
    """Indices ``(B, count)`` of the rays that carry placed anchors, per scene.

    The rays' predicted surface points are thinned to one per cubic cell of edge ``cell``
    (the highest-scoring ray of each cell, so that many pixels on one nearby surface give one
    anchor and the far field gets its share), and the cells' rays are taken by decreasing
    ``score``; when fewer cells than ``count`` are occupied, the remaining slots take the
    best-scoring of the other rays.

    Args:
        score: ``(B, R)`` per ray (higher first); points: ``(B, R, 3)`` its predicted surface point.
    """
    B, R = score.shape
    if count > R:
        raise ValueError(f"cannot place {count} anchors on {R} rays")
    lo = torch.tensor(grid.origin, device=points.device, dtype=points.dtype)
    hi = torch.tensor(grid.upper, device=points.device, dtype=points.dtype)
    dims = torch.ceil((hi - lo) / cell).long() + 1
    cells = torch.floor((points - lo) / cell).long().clamp_min(0)
    cells = torch.minimum(cells, dims - 1)
    keys = (cells[..., 0] * dims[1] + cells[..., 1]) * dims[2] + cells[..., 2]  # (B, R)
    out = []
    for b in range(B):
        order = torch.argsort(score[b], descending=True, stable=True)
        k = keys[b, order]
        _, inverse = torch.unique(k, return_inverse=True)
        rank = torch.arange(R, device=k.device)
        first = torch.full((int(inverse.max()) + 1,), R, device=k.device, dtype=torch.long)
        first = first.scatter_reduce(0, inverse, rank, reduce="amin")  # best ray of each cell
        lead = torch.zeros(R, dtype=torch.bool, device=k.device)
        lead[first] = True
        ranked = torch.cat([rank[lead], rank[~lead]])  # the cells' rays by score, then the others
        out.append(order[ranked[:count]])
    return torch.stack(out)


class PlacedAnchors(nn.Module):
    """Anchors placed per frame on camera rays at the predicted depths (module docstring)."""

    def __init__(self, dim: int, anchors: AnchorConfig, ray_cfg: RayHeadConfig, grid: GridSpec, gaussian: bool):
        super().__init__()
        self.cfg, self.grid, self.gaussian = anchors, grid, gaussian
        self.bins = depth_bins(ray_cfg)
        self.feature = nn.Linear(dim, dim)

    def count(self, cams: int) -> int:
        return cams * self.cfg.placed[0] * self.cfg.placed[1]

    def forward(self, pred: RayPrediction, fmap: torch.Tensor, views: Views
                ) -> tuple[Superquadrics, torch.Tensor, "PlacedRays"]:
        """``(Superquadrics (B, M), features (B, M, D), their rays)`` with ``M = N h w``, from the
        ray head's prediction for ``views`` and the ``(B, N, D, h_l, w_l)`` features it was made from."""
        B, N = views.batch_size, views.cams
        evidence = self.cfg.placed_select == "evidence"
        hw = tuple(fmap.shape[-2:]) if evidence else tuple(self.cfg.placed)
        with torch.no_grad():
            depth_p = torch.softmax(pred.depth.float() if evidence else _sample(pred.depth.float(), hw), dim=2)
            cls_p = torch.softmax(pred.classes.float() if evidence else _sample(pred.classes.float(), hw), dim=2)
            offset = pred.offset
            if offset is not None and not evidence:
                offset = _sample(offset.float(), hw)
            depth = predicted_depth(depth_p, offset, self.bins)  # (B, N, h, w)
            origin, dirs = ray_grid(views, hw)
            means = origin[:, :, None, None, :] + depth[..., None] * dirs  # (B, N, h, w, 3)
            lo = torch.tensor(self.grid.origin, device=means.device)
            hi = torch.tensor(self.grid.upper, device=means.device)
            means = torch.maximum(torch.minimum(means, hi - 1e-3), lo + 1e-3).reshape(B, -1, 3)
            sem = cls_p.permute(0, 1, 3, 4, 2).reshape(B, means.shape[1], -1)
            pick = None
            if evidence:
                hit = 1 - depth_p[:, :, -1].reshape(B, -1)
                ground = sem[..., list(GROUND_CLASSES)].sum(-1)
                score = hit * (1 - (1 - GROUND_PRIORITY) * ground)
                pick = select_rays(score, means, self.grid, self.cfg.placed_cell, self.count(N))
                means = torch.gather(means, 1, pick[..., None].expand(-1, -1, 3))
                sem = torch.gather(sem, 1, pick[..., None].expand(-1, -1, sem.shape[-1]))
        feats = (fmap if evidence else _sample(fmap, hw)).permute(0, 1, 3, 4, 2).reshape(B, N * hw[0] * hw[1], -1)
        if pick is not None:
            feats = torch.gather(feats, 1, pick[..., None].expand(-1, -1, feats.shape[-1]))
        M, dt = means.shape[1], fmap.dtype
        ones = torch.ones(B, M, dtype=dt, device=means.device)
        scales = torch.full((B, M, 3), self.cfg.placed_scale, dtype=dt, device=means.device)
        quats = torch.zeros(B, M, 4, dtype=dt, device=means.device)
        quats[..., 0] = 1
        eps = 1.0 if self.gaussian else self.cfg.eps
        sq = Superquadrics(means=means.to(dt), scales=scales, quats=quats, eps1=ones * eps, eps2=ones * eps,
                           opacity=ones * self.cfg.opacity, semantics=sem.to(dt))
        index = pick if pick is not None else torch.arange(M, device=means.device).expand(B, M)
        return sq, self.feature(feats), PlacedRays(hw, index)


@dataclass
class PlacedRays:
    """Which ray each placed anchor was put on: ``index (B, M)`` into the ``N x h x w`` rays of an
    ``(h, w)`` grid per camera (:func:`quadtk.core.rays.ray_grid`, flattened camera-major)."""

    hw: tuple[int, int]
    index: torch.Tensor


def surface_targets(labels: torch.Tensor, grid: GridSpec, views: Views, rays: PlacedRays, step: float = 0.25):
    """The ground truth's first hit on each placed anchor's ray: ``(points (B, M, 3), classes
    (B, M), hit (B, M) bool)`` — the point where the ray first meets an occupied voxel (noise
    excluded) and that voxel's class."""
    hits = first_hits(labels, grid, views, rays.hw, step=step)
    origin, dirs = ray_grid(views.to(labels.device), rays.hw)
    B = labels.shape[0]
    depth = hits.depth.reshape(B, -1).gather(1, rays.index)
    cls = hits.classes.reshape(B, -1).gather(1, rays.index)
    d = dirs.reshape(B, -1, 3).gather(1, rays.index[..., None].expand(-1, -1, 3))
    o = origin[:, :, None, None, :].expand(*dirs.shape).reshape(B, -1, 3).gather(1, rays.index[..., None].expand(-1, -1, 3))
    hit = torch.isfinite(depth) & (cls >= 0) & (cls != NOISE)
    points = o + torch.where(hit, depth, torch.zeros_like(depth))[..., None] * d
    return points, cls.clamp_min(0), hit


def surface_loss(means: torch.Tensor, semantics: torch.Tensor, targets, valid: torch.Tensor) -> torch.Tensor:
    """The pull of placed anchors toward their rays' ground-truth first hits (``anchors.placed_pull``):
    the mean over the valid anchors of a smooth-L1 distance in metres (quadratic within 1 m, so a
    far anchor is pulled at a bounded rate) plus the cross-entropy of their class distribution
    against the hit's class; 0 (with a gradient of 0) when no anchor is valid.

    Args:
        means: ``(B, M, 3)``; semantics: ``(B, M, C)`` class probabilities; targets: what
            :func:`surface_targets` returns; valid: ``(B, M)`` bool, the anchors that still stand
            on their ray (not split, not pruned) and whose ray hits something.
    """
    points, cls, _ = targets
    if not bool(valid.any()):
        return means.sum() * 0.0
    dist = F.smooth_l1_loss(means[valid].float(), points[valid].float(), beta=1.0, reduction="none").sum(-1)
    nll = -torch.log(semantics[valid].float().gather(1, cls[valid][:, None])[:, 0].clamp_min(1e-6))
    return (dist + nll).mean()


__all__ = ["GROUND_CLASSES", "PlacedAnchors", "PlacedRays", "RayHead", "RayPrediction", "depth_bins", "ray_loss",
           "select_rays", "surface_loss", "surface_targets"]
