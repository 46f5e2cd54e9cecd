"""Camera rays through a voxel ground truth: first-hit depth and class, occupancy along the rays
per depth bin, and camera visibility.

Everything here works on torch tensors on any device, batched, from the camera views the
network sees (:class:`~quadtk.core.views.Views`: ``lidar2img`` after resizing and cropping,
:mod:`quadtk.data.cameras`, and the image size), so the same code serves the training step
(targets of augmented images), evaluation and tests.

**Rays.** The ray of the image point ``(u, v)`` is ``p(d) = c + d r`` with ``c`` the camera
centre and ``r = M^-1 [u, v, 1, 0]`` (``M = lidar2img``): ``d`` is the depth along the optical
axis, the ``d`` of the homogeneous pixel ``[u d, v d, d, 1]``. A ray grid of ``(h, w)`` cells
over an ``(H, W)`` image takes each cell's centre, ``u = (j + 0.5) W / w``, the pixel-centre
convention of the rest of quadtk (a feature map of stride s has one ray per feature pixel).

**Marching.** A ray is sampled at depths ``step, 2 step, ...`` (``step`` = 0.25 m by default,
half a SurroundOcc voxel; a sample lands in the voxel that holds it) from where it enters the
grid's box to where it leaves it. Its first hit is the first sample whose voxel is not empty (17) — noise (0) counts as
occupied, as it is for the metric's binary IoU. Samples outside the grid read as empty. A ray
can thus miss a voxel it only clips by less than a step; the depth of a hit is that of its
first sample inside the voxel (within one step of the exact entry depth).

**Visibility.** A voxel is visible when some camera ray passes through it at or before that
ray's first hit (the hit voxel itself included): what a camera can see. Voxels behind the first
surface of every ray, or outside every image, are not. Occ3D ships such a mask
(``mask_camera``); :func:`visibility_mask` gives one for any dataset, SurroundOcc included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .classes import EMPTY
from .grid import GridSpec
from .views import Views

#: How :class:`DepthBins` space their edges.
DEPTH_SPACINGS = ("uniform", "increasing")


@dataclass(frozen=True)
class DepthBins:
    """Depth bins along camera rays, for a per-pixel depth distribution.

    Attributes:
        count: bins K between ``min`` and ``max`` metres; index K means "no hit" (the ray
            leaves the grid empty, or its first hit lies beyond ``max``).
        min, max: the depth range in metres (depth along the optical axis).
        spacing: ``uniform``, or ``increasing`` (bin widths growing linearly with depth, as in
            the LID discretisation of depth estimation: finer near the cameras).

    Example:
        >>> b = DepthBins(4, 0.0, 10.0)
        >>> b.edges().tolist()
        [0.0, 2.5, 5.0, 7.5, 10.0]
    """

    count: int = 32
    min: float = 1.0
    max: float = 60.0
    spacing: str = "increasing"

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"depth bins: count must be >= 1, got {self.count}")
        if not (math.isfinite(self.min) and math.isfinite(self.max) and 0 <= self.min < self.max):
            raise ValueError(f"depth bins: need 0 <= min < max, got {self.min}, {self.max}")
        if self.spacing not in DEPTH_SPACINGS:
            raise ValueError(f"depth bins: spacing must be one of {DEPTH_SPACINGS}, got {self.spacing!r}")

    def edges(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """``(K + 1,)`` bin edges in metres, from ``min`` to ``max``."""
        i = torch.arange(self.count + 1, device=device, dtype=torch.float64)
        if self.spacing == "uniform":
            t = i / self.count
        else:
            t = i * (i + 1) / (self.count * (self.count + 1))
        return (self.min + (self.max - self.min) * t).to(dtype)

    def centres(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """``(K,)`` the middle of each bin."""
        e = self.edges(device, dtype)
        return 0.5 * (e[1:] + e[:-1])

    def index(self, depth: torch.Tensor) -> torch.Tensor:
        """Bin of each depth (``int64``, same shape): 0..K-1, or K for ``inf`` / beyond ``max``
        (depths below ``min`` go to bin 0)."""
        e = self.edges(depth.device, torch.float32)
        idx = torch.bucketize(depth.float().contiguous(), e[1:-1].contiguous(), right=True)
        return torch.where(torch.isfinite(depth) & (depth <= self.max), idx, torch.full_like(idx, self.count))


@dataclass
class RayHits:
    """First hits of a grid of rays per camera.

    Attributes:
        depth: ``(B, N, h, w)`` float depth of the first hit along the optical axis, ``inf``
            where the ray hit nothing.
        classes: ``(B, N, h, w)`` int64 label (0..16) of the voxel first hit, -1 where none.
    """

    depth: torch.Tensor
    classes: torch.Tensor

    @property
    def hit(self) -> torch.Tensor:
        return self.classes >= 0


def ray_grid(views: Views, ray_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera centres and ray directions for ``(h, w)`` ray cells over the views' ``(H, W)`` images.

    Args:
        views: the ``(B, N)`` cameras and their image size; ray_hw: ``(h, w)`` rays per camera.
    Returns:
        ``centres (B, N, 3)`` and ``dirs (B, N, h, w, 3)`` in the grid (LiDAR) frame, in float32;
        ``centres + d * dirs`` is the point at depth ``d`` (module docstring).
    """
    H, W = views.image_hw
    h, w = ray_hw
    inv = torch.linalg.inv(views.lidar2img.double())
    dev = views.lidar2img.device
    u = (torch.arange(w, device=dev, dtype=torch.float64) + 0.5) * (W / w)
    v = (torch.arange(h, device=dev, dtype=torch.float64) + 0.5) * (H / h)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu), torch.zeros_like(uu)], -1)  # (h, w, 4)
    dirs = torch.einsum("bnij,hwj->bnhwi", inv, pix)[..., :3]
    centres = inv[..., :3, 3] / inv[..., 3:4, 3]
    return centres.float(), dirs.float()


def _slab(centres: torch.Tensor, dirs: torch.Tensor, grid: GridSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths ``(R,)`` at which rays ``c + d r`` enter and leave the grid's box (enter >= 0;
    leave < enter for a ray that misses it)."""
    lo = torch.tensor(grid.origin, dtype=dirs.dtype, device=dirs.device)
    hi = torch.tensor(grid.upper, dtype=dirs.dtype, device=dirs.device)
    safe = torch.where(dirs.abs() > 1e-12, dirs, torch.full_like(dirs, 1e-12))
    ta, tb = (lo - centres) / safe, (hi - centres) / safe
    flat = dirs.abs() <= 1e-12
    inside = (centres >= lo) & (centres < hi)
    near = torch.where(flat, torch.where(inside, -math.inf, math.inf), torch.minimum(ta, tb))
    far = torch.where(flat, torch.where(inside, math.inf, -math.inf), torch.maximum(ta, tb))
    return near.amax(-1).clamp_min(0.0), far.amin(-1)


def _march(labels: torch.Tensor, grid: GridSpec, centres: torch.Tensor, dirs: torch.Tensor, step: float,
           visible: torch.Tensor | None) -> RayHits:
    """Shared marcher of :func:`first_hits` and :func:`visibility_mask` (module docstring).

    Each ray is sampled from where it enters the grid's box to where it leaves it, in blocks of
    samples; a ray drops out of the work once it has hit or left the box."""
    B, N, h, w, _ = dirs.shape
    X, Y, Z = grid.shape
    dev = labels.device
    flat_labels = labels.reshape(-1)
    lo = torch.tensor(grid.origin, dtype=torch.float32, device=dev)
    vox = torch.tensor(grid.voxel_size, dtype=torch.float32, device=dev)
    dims = torch.tensor([X, Y, Z], device=dev)
    rays_c = centres[:, :, None, :].expand(B, N, h * w, 3).reshape(B, -1, 3)
    rays_d = dirs.reshape(B, -1, 3)
    R = rays_d.shape[1]
    hit_depth = torch.full((B, R), math.inf, device=dev)
    hit_class = torch.full((B, R), -1, dtype=torch.int64, device=dev)
    block = 32
    offsets = torch.arange(block, device=dev)
    for b in range(B):
        base = b * X * Y * Z
        near, far = _slab(rays_c[b], rays_d[b], grid)
        first_k = torch.floor(near / step).long() + 1  # the first sample index k (depth k * step) in the box
        last_k = torch.ceil(far / step).long()
        active = torch.nonzero(first_k <= last_k).squeeze(1)
        j = 0
        while active.numel():
            k = first_k[active, None] + j + offsets  # (r, block)
            d = k.float() * step
            pts = rays_c[b, active, None, :] + d[..., None] * rays_d[b, active, None, :]
            idx = torch.floor((pts - lo) / vox).long()
            inside = ((idx >= 0) & (idx < dims)).all(-1) & (k <= last_k[active, None])
            idx = idx.clamp_min(0).minimum(dims - 1)
            lin = (idx[..., 0] * Y + idx[..., 1]) * Z + idx[..., 2]
            lab = torch.where(inside, flat_labels[base + lin], torch.full_like(lin, EMPTY))
            occ = lab != EMPTY
            any_hit = occ.any(1)
            first = occ.to(torch.uint8).argmax(1)
            if visible is not None:
                upto = torch.where(any_hit, first, torch.full_like(first, block - 1))
                seen = inside & (offsets[None, :] <= upto[:, None])
                visible[b].view(-1)[lin[seen]] = True
            hit_rows = torch.nonzero(any_hit).squeeze(1)
            if hit_rows.numel():
                who = active[hit_rows]
                fk = first[hit_rows]
                hit_depth[b, who] = d[hit_rows, fk]
                hit_class[b, who] = lab[hit_rows, fk]
            j += block
            keep = (~any_hit) & (first_k[active] + j <= last_k[active])
            active = active[keep]
    return RayHits(hit_depth.reshape(B, N, h, w), hit_class.reshape(B, N, h, w))


def _check(labels: torch.Tensor, grid: GridSpec, views: Views) -> None:
    if labels.dim() != 4 or tuple(labels.shape[1:]) != grid.shape:
        raise ValueError(f"labels must be (B, {', '.join(map(str, grid.shape))}), got {tuple(labels.shape)}")
    if views.batch_size != labels.shape[0]:
        raise ValueError(f"views of {views.batch_size} scenes for labels of {labels.shape[0]}")


def first_hits(labels: torch.Tensor, grid: GridSpec, views: Views, ray_hw: tuple[int, int],
               step: float = 0.25) -> RayHits:
    """Depth and class of the first occupied voxel along each ray of a ``(h, w)`` grid per camera.

    Args:
        labels: ``(B, X, Y, Z)`` int labels (17 = empty) on ``grid``.
        views: the scenes' ``(B, N)`` cameras and image size; ray_hw: rays per camera.
        step: sampling step along the optical axis, metres.
    Returns:
        :class:`RayHits` with ``(B, N, h, w)`` tensors.

    Example:
        >>> views = Views(batch["lidar2img"], (112, 200))  # doctest: +SKIP
        >>> hits = first_hits(batch["labels"], grid, views, (14, 25))  # doctest: +SKIP
    """
    _check(labels, grid, views)
    centres, dirs = ray_grid(views.to(labels.device), ray_hw)
    return _march(labels, grid, centres, dirs, step, None)


def ray_occupancy(labels: torch.Tensor, grid: GridSpec, views: Views, ray_hw: tuple[int, int], bins: DepthBins,
                  step: float = 0.25) -> tuple[torch.Tensor, torch.Tensor]:
    """The ground truth's occupancy along each ray, per depth bin (GaussianFormer-2 supervises such
    a per-pixel distribution): behind a first hit too, what lies past the surface a camera sees.

    Each ray is sampled every ``step`` metres of depth from ``bins.min`` to ``bins.max``
    (``bins.min + (t + 1/2) step``); a sample is occupied when its voxel is not empty (noise
    counts, as for :func:`first_hits`), and a bin's value is the occupied share of its samples
    that lie inside the grid.

    Args:
        labels, grid, views, ray_hw, step: as :func:`first_hits`; bins: the depth bins.
    Returns:
        ``occupancy (B, N, h, w, K)`` float in [0, 1] and ``valid (B, N, h, w, K)`` bool — bins
        with at least one sample inside the grid (the others say nothing and are 0).
    """
    _check(labels, grid, views)
    dev = labels.device
    centres, dirs = ray_grid(views.to(dev), ray_hw)
    B, N, h, w, _ = dirs.shape
    T = max(1, math.ceil((bins.max - bins.min) / step - 1e-9))
    depth = (bins.min + (torch.arange(T, device=dev, dtype=torch.float32) + 0.5) * step).clamp_max(bins.max)
    which = bins.index(depth).clamp_max(bins.count - 1)  # (T,) each sample's bin
    lo = torch.tensor(grid.origin, dtype=torch.float32, device=dev)
    vox = torch.tensor(grid.voxel_size, dtype=torch.float32, device=dev)
    dims = torch.tensor(grid.shape, device=dev)
    X, Y, Z = grid.shape
    occ = torch.zeros(B, N, h, w, bins.count, device=dev)
    count = torch.zeros_like(occ)
    for b in range(B):  # one scene at a time bounds the samples held at once
        pts = centres[b, :, None, None, None, :] + depth[:, None] * dirs[b, :, :, :, None, :]  # (N, h, w, T, 3)
        idx = torch.floor((pts - lo) / vox).long()
        inside = ((idx >= 0) & (idx < dims)).all(-1)
        idx = idx.clamp_min(0).minimum(dims - 1)
        lab = labels[b].reshape(-1)[(idx[..., 0] * Y + idx[..., 1]) * Z + idx[..., 2]]
        hit = (inside & (lab != EMPTY)).float()
        occ[b] = occ[b].index_add(-1, which, hit)
        count[b] = count[b].index_add(-1, which, inside.float())
    valid = count > 0
    return torch.where(valid, occ / count.clamp_min(1.0), torch.zeros_like(occ)), valid


def visibility_mask(labels: torch.Tensor, grid: GridSpec, views: Views, ray_hw: tuple[int, int] | None = None,
                    step: float = 0.25) -> torch.Tensor:
    """``(B, X, Y, Z)`` bool: the voxels some camera ray reaches at or before its first hit.

    Args:
        labels, grid, views, step: as :func:`first_hits`.
        ray_hw: rays per camera; default one per pixel of the views' images.
    """
    _check(labels, grid, views)
    centres, dirs = ray_grid(views.to(labels.device), ray_hw or views.image_hw)
    visible = torch.zeros(labels.shape, dtype=torch.bool, device=labels.device)
    _march(labels, grid, centres, dirs, step, visible)
    return visible


__all__ = ["DEPTH_SPACINGS", "DepthBins", "RayHits", "first_hits", "ray_grid", "ray_occupancy", "visibility_mask"]
