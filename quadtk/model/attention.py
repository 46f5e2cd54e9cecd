"""Deformable cross-attention from superquadrics to multi-view, multi-scale image features.

For each primitive, ``7 + n`` **key points** are placed in its own frame and scaled by its
semi-axes: the centre and ``±fixed_scale`` on each local axis (fixed), and ``n`` points that the
network places from the instance feature within ``±learned_range`` (tanh-bounded); they are
turned into the world by the primitive's rotation and mean. Every key point is **projected**
into every camera of the :class:`~quadtk.core.views.Views` with its ``lidar2img`` (homogeneous
pixel ``[u d, v d, d, 1]``): a point with depth ``d <= 1e-5`` (behind the camera) or outside the
image is invalid.

**Weights** come from a linear layer on the instance feature plus the anchor embedding (plus,
with ``camera_embed``, an embedding of each camera's projection matrix, normalised to the image
size), one per (camera, level, key point, group). Invalid points get ``-inf`` before a softmax
over cameras x levels x key points (per group), so their weight is exactly zero; a primitive
seen by no camera gets all-zero weights, not NaN: its sampled sum is zero, so its output is the
output projection's bias (zero at initialisation, learned afterwards).

**Sampling** is bilinear with ``grid_sample`` (``align_corners=False``: pixel ``(u, v)`` in the
continuous convention of :mod:`quadtk.data.cameras` maps to ``2 u / W - 1``; zero padding), and
only at the valid points (:func:`sample_seen`): their weights are the only non-zero ones, and a
point is seen by about one camera in six. The sampled features, weighted per channel group, are
summed, projected by a linear layer and passed through dropout.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..core.superquadrics import Superquadrics, quat_to_matrix
from ..core.views import Views
from .config import AttentionConfig

DEPTH_EPS = 1e-5


def fixed_key_points(scale: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """``(7, 3)`` unit-frame offsets: the centre and ``±scale`` on each local axis."""
    pts = torch.zeros(7, 3, dtype=dtype, device=device)
    for a in range(3):
        pts[1 + 2 * a, a] = scale
        pts[2 + 2 * a, a] = -scale
    return pts


def key_points_world(sq: Superquadrics, unit: torch.Tensor) -> torch.Tensor:
    """World positions ``(B, P, K, 3)`` of key points given in units of the semi-axes.

    Args:
        sq: ``(B, P)`` primitives; unit: ``(B, P, K, 3)`` or ``(K, 3)`` offsets in the
            primitive's frame, in units of its semi-axes.
    """
    local = unit * sq.scales[:, :, None, :]
    rot = quat_to_matrix(sq.quats)  # local -> world
    return sq.means[:, :, None, :] + torch.einsum("bpij,bpkj->bpki", rot, local.expand(*sq.means.shape[:2], *local.shape[-2:]))


def project(points: torch.Tensor, views: Views):
    """Project world points into every camera.

    Args:
        points: ``(B, P, K, 3)``; views: the ``(B, N)`` cameras and their ``(H, W)`` images.
    Returns:
        ``uv (B, N, P, K, 2)`` normalised to ``[0, 1]`` over the image (``u / W, v / H``) and
        ``valid (B, N, P, K)`` bool: in front of the camera and inside the image.
    """
    H, W = views.image_hw
    hom = torch.cat([points, torch.ones_like(points[..., :1])], -1)  # (B, P, K, 4)
    cam = torch.einsum("bnij,bpkj->bnpki", views.lidar2img.to(points.dtype), hom)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp_min(DEPTH_EPS)[..., None]
    uv = uv / torch.tensor([W, H], dtype=uv.dtype, device=uv.device)
    valid = (depth > DEPTH_EPS) & (uv > 0).all(-1) & (uv < 1).all(-1)
    return uv, valid


def normalized_projection(views: Views) -> torch.Tensor:
    """``(B, N, 12)``: the top 3x4 of each projection with its pixel rows divided by W and H."""
    H, W = views.image_hw
    lidar2img = views.lidar2img
    scale = torch.tensor([1.0 / W, 1.0 / H, 1.0], dtype=lidar2img.dtype, device=lidar2img.device)
    return (lidar2img[..., :3, :4] * scale[:, None]).flatten(-2)


def _mlp(d_in: int, dim: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    for i in range(layers):
        mods += [nn.Linear(d_in if i == 0 else dim, dim), nn.ReLU(inplace=True), nn.LayerNorm(dim)]
    return nn.Sequential(*mods)


class DeformableCrossAttention(nn.Module):
    """Primitive features ``(B, P, D)`` attend to image features (module docstring).

    Args:
        dim: feature width D (the image features have D channels too); levels: pyramid levels;
        cams: cameras N (the weights layer has one set per camera unless ``camera_embed``).
    """

    def __init__(self, dim: int, levels: int, cams: int, cfg: AttentionConfig):
        super().__init__()
        self.dim, self.levels, self.cams, self.cfg = dim, levels, cams, cfg
        self.groups = cfg.groups
        self.num_points = cfg.num_points
        self.register_buffer("fixed", fixed_key_points(cfg.fixed_scale), persistent=False)
        self.learned = nn.Linear(dim, cfg.learned_points * 3) if cfg.learned_points else None
        n_cam = 1 if cfg.camera_embed else cams
        self.camera_encoder = _mlp(12, dim) if cfg.camera_embed else None
        self.weights = nn.Linear(dim, n_cam * levels * self.num_points * self.groups)
        self.output = nn.Linear(dim, dim)
        self.drop = nn.Dropout(cfg.dropout)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        nn.init.xavier_uniform_(self.output.weight)
        nn.init.zeros_(self.output.bias)
        if self.learned is not None:
            nn.init.xavier_uniform_(self.learned.weight)
            nn.init.zeros_(self.learned.bias)

    def key_points(self, sq: Superquadrics, feat: torch.Tensor) -> torch.Tensor:
        """``(B, P, K, 3)`` world key points of every primitive."""
        B, P = feat.shape[:2]
        unit = self.fixed.to(feat.dtype).expand(B, P, 7, 3)
        if self.learned is not None:
            learned = torch.tanh(self.learned(feat)).reshape(B, P, -1, 3) * self.cfg.learned_range
            unit = torch.cat([unit, learned], dim=2)
        return key_points_world(sq, unit)

    def attention_weights(self, feat: torch.Tensor, embed: torch.Tensor, views: Views,
                          valid: torch.Tensor) -> torch.Tensor:
        """``(B, P, N, L, K, G)`` weights, zero exactly where ``valid (B, N, P, K)`` is False."""
        B, P = feat.shape[:2]
        N, L, K, G = views.cams, self.levels, self.num_points, self.groups
        x = feat + embed
        if self.camera_encoder is not None:
            cam = self.camera_encoder(normalized_projection(views).to(x.dtype))  # (B, N, D)
            logits = self.weights(x[:, :, None] + cam[:, None]).reshape(B, P, N, L, K, G)
        else:
            logits = self.weights(x).reshape(B, P, N, L, K, G)
        mask = valid.permute(0, 2, 1, 3)[:, :, :, None, :, None].expand_as(logits)  # (B, P, N, L, K, G)
        logits = logits.masked_fill(~mask, float("-inf"))
        flat = logits.permute(0, 1, 5, 2, 3, 4).reshape(B, P, G, N * L * K)
        any_valid = mask.any(dim=(2, 3, 4))  # (B, P, G)
        flat = torch.where(any_valid[..., None], flat, torch.zeros_like(flat))
        w = torch.softmax(flat, dim=-1) * any_valid[..., None].to(flat.dtype)
        return w.reshape(B, P, G, N, L, K).permute(0, 1, 3, 4, 5, 2)

    def forward(self, sq: Superquadrics, feat: torch.Tensor, embed: torch.Tensor, features: list[torch.Tensor],
                views: Views) -> torch.Tensor:
        """Attend.

        Args:
            sq: ``(B, P)`` current primitives; feat, embed: ``(B, P, D)`` instance features and
            anchor embedding; features: L maps ``(B, N, D, h_l, w_l)`` of the ``(B, N)`` cameras
            of ``views``.
        Returns:
            ``(B, P, D)``.
        """
        B, P, D = feat.shape
        G = self.groups
        pts = self.key_points(sq, feat)  # (B, P, K, 3)
        uv, valid = project(pts, views)  # (B, N, P, K, 2), (B, N, P, K)
        w = self.attention_weights(feat, embed, views, valid)  # (B, P, N, L, K, G)
        out = feat.new_zeros(B * P, G, D // G)
        seen = sample_seen(features, uv, valid)  # (M, L, D) at the M seen (b, p, n, k)
        if seen is not None:
            values, (b, p, n, k) = seen
            w_seen = w[b, p, n, :, k]  # (M, L, G)
            # an elementwise product and sum: einsum would make it M x G matrix products of 1 x L
            mixed = (values.unflatten(-1, (G, D // G)) * w_seen[..., None]).sum(1)
            out = out.index_add(0, b * P + p, mixed)
        return self.drop(self.output(out.reshape(B, P, D)))


def sample_seen(features: list[torch.Tensor], uv: torch.Tensor, valid: torch.Tensor):
    """Bilinear samples of every level at the key points a camera sees, and only there.

    Invalid points have weight exactly zero (:meth:`DeformableCrossAttention.attention_weights`),
    so only the ``M`` valid ``(scene, primitive, camera, point)`` pairs are sampled — a camera of
    the nuScenes rig sees about one key point in six. Per scene and level, the cameras' maps are
    stacked into one image, every map framed by a row of zeros above and below, so that one
    ``grid_sample`` call (``align_corners=False``, zero padding) gives what sampling each camera's
    map on its own would: a footprint that reaches past a map's edge reads zeros, not the next
    camera. Scenes are sampled one at a time, so a scene's result does not depend on the batch
    it came in.

    Args:
        features: L maps ``(B, N, D, h_l, w_l)``; uv: ``(B, N, P, K, 2)`` in ``[0, 1]`` of the
            image; valid: ``(B, N, P, K)`` bool.
    Returns:
        ``(values (M, L, D), (b, p, n, k))`` with the pairs' index tensors ``(M,)`` ordered by
        scene, primitive, camera, point; ``None`` when no point is seen.
    """
    B, N = valid.shape[:2]
    values, index = [], []
    for b in range(B):
        p, n, k = valid[b].permute(1, 0, 2).nonzero(as_tuple=True)
        if p.numel() == 0:
            continue
        u, v = uv[b, n, p, k].unbind(-1)  # (M_b,)
        levels = []
        for fmap in features:
            D, h, wd = fmap.shape[2:]
            rows = N * (h + 2)
            stacked = F.pad(fmap[b], (0, 0, 1, 1)).transpose(0, 1).reshape(1, D, rows, wd)
            y = (n.to(uv.dtype) * (h + 2) + 1 + v * h) * (2.0 / rows) - 1.0
            grid = torch.stack([u * 2.0 - 1.0, y], -1).to(fmap.dtype)[None, None]  # (1, 1, M_b, 2)
            s = F.grid_sample(stacked, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            levels.append(s[0, :, 0].t())  # (M_b, D)
        values.append(torch.stack(levels, 1))
        index.append((torch.full_like(p, b), p, n, k))
    if not values:
        return None
    return torch.cat(values), tuple(torch.cat(t) for t in zip(*index))
