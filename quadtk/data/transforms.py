"""Image-space geometry of camera images and the multi-view augmentation that keeps it exact.

An image transform (resize, crop, horizontal flip) is an affine map ``A`` of continuous pixel
coordinates (the convention of :mod:`quadtk.data.cameras`: pixel ``(i, j)`` covers
``u in [j, j + 1)``, ``v in [i, i + 1)``), so a camera's projections follow it exactly:
``K' = A K`` and ``lidar2img' = diag(A, 1) lidar2img`` (:func:`apply_image_affine`).
:class:`MultiViewTransform` draws and applies one such map per camera of a frame (plus optional
photometric jitter and normalisation), configured by :class:`ImageAugConfig`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..io.infos import DatasetError

CROP_ANCHORS: tuple[str, ...] = ("top", "center", "bottom")
#: ImageNet mean / std (RGB, [0, 1] scale), for ``ImageAugConfig(normalize=IMAGENET)``.
IMAGENET: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))


def apply_image_affine(affine, intrinsics=None, lidar2img=None):
    """Update projection matrices for an image-space affine map ``x' = A x``.

    ``A`` acts on homogeneous pixel coordinates ``(u, v, 1)`` (continuous convention of
    :mod:`quadtk.data.cameras`) and has last row ``(0, 0, 1)``: resizes, crops and flips.

    Args:
        affine: ``(..., 3, 3)`` tensor or array.
        intrinsics: ``(..., 3, 3)`` K, or None.
        lidar2img: ``(..., 4, 4)`` projections, or None.

    Returns:
        ``(A @ K, A4 @ lidar2img)`` with ``A4 = diag(A, 1)`` (entries None where the input was),
        as float tensors of the promoted dtype.
    """
    A = torch.as_tensor(affine)
    K_out = L_out = None
    if intrinsics is not None:
        K = torch.as_tensor(intrinsics)
        dt = torch.promote_types(A.dtype, K.dtype)
        K_out = A.to(dt) @ K.to(dt)
    if lidar2img is not None:
        L = torch.as_tensor(lidar2img)
        dt = torch.promote_types(A.dtype, L.dtype)
        A4 = torch.zeros(A.shape[:-2] + (4, 4), dtype=dt)
        A4[..., :3, :3] = A.to(dt)
        A4[..., 3, 3] = 1.0
        L_out = A4 @ L.to(dt)
    return K_out, L_out


def resize_crop_flip_affine(scale: tuple[float, float], top: int, left: int, flip: bool, out_width: int) -> np.ndarray:
    """``float64 (3, 3)``: scale by ``(sx, sy)``, crop at ``(top, left)``, then mirror ``u -> W - u``."""
    sx, sy = scale
    A = np.array([[sx, 0.0, -left], [0.0, sy, -top], [0.0, 0.0, 1.0]])
    if flip:
        A = np.array([[-1.0, 0.0, out_width], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A
    return A


def crop_pad(image: torch.Tensor, top: int, left: int, height: int, width: int) -> torch.Tensor:
    """Window ``[top, top + height) x [left, left + width)`` of ``(C, H, W)``, zero outside."""
    C, H, W = image.shape
    out = image.new_zeros((C, height, width))
    y0, y1 = max(top, 0), min(top + height, H)
    x0, x1 = max(left, 0), min(left + width, W)
    if y1 > y0 and x1 > x0:
        out[:, y0 - top : y1 - top, x0 - left : x1 - left] = image[:, y0:y1, x0:x1]
    return out


@dataclass(frozen=True)
class ImageAugConfig:
    """Image transform of :class:`MultiViewTransform`.

    Attributes:
        size: output ``(height, width)``; None keeps each input's size.
        scale_range: training only: the resize factor is ``s0 * U(lo, hi)`` where ``s0`` is the
            smallest scale at which the image covers ``size``; evaluation uses ``s0``.
        crop_anchor: evaluation crop: keep the "top", "center" or "bottom" rows (the column
            window is centred); training draws the window uniformly.
        flip_prob: training only: probability of a horizontal flip per camera.
        color_jitter: training only: ``(brightness, contrast, saturation, hue)`` of
            ``torchvision.transforms.v2.ColorJitter`` per camera (global torch RNG), or None.
        normalize: ``(mean, std)`` per RGB channel applied last, or None (keep [0, 1]).
    """

    size: tuple[int, int] | None = None
    scale_range: tuple[float, float] = (1.0, 1.0)
    crop_anchor: str = "bottom"
    flip_prob: float = 0.0
    color_jitter: tuple[float, float, float, float] | None = None
    normalize: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def __post_init__(self) -> None:
        if self.size is not None and (len(self.size) != 2 or min(self.size) < 1):
            raise ValueError(f"ImageAugConfig.size must be (height, width) >= 1, got {self.size}")
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"ImageAugConfig.scale_range must satisfy 0 < lo <= hi, got {self.scale_range}")
        if self.crop_anchor not in CROP_ANCHORS:
            raise ValueError(f"ImageAugConfig.crop_anchor must be one of {CROP_ANCHORS}, got {self.crop_anchor!r}")
        if not 0.0 <= self.flip_prob <= 1.0:
            raise ValueError(f"ImageAugConfig.flip_prob must be in [0, 1], got {self.flip_prob}")

    @classmethod
    def train(cls, size: tuple[int, int] | None = None) -> "ImageAugConfig":
        """A training preset: resize 0.94-1.10, random crop, flips, mild colour jitter."""
        return cls(size=size, scale_range=(0.94, 1.10), flip_prob=0.5, color_jitter=(0.3, 0.3, 0.3, 0.03))


class MultiViewTransform:
    """Resize / crop / flip (+ photometric jitter) of each camera image, with its projections.

    ``train=False`` is deterministic: scale ``s0``, crop at ``crop_anchor``, no flip, no jitter.

    Args:
        config: the transform settings.
        train: draw random scale, crop, flip and jitter.
        generator: ``torch.Generator`` for the geometric draws (default: the global RNG).
    """

    def __init__(self, config: ImageAugConfig | None = None, train: bool = False, generator: torch.Generator | None = None):
        self.config = ImageAugConfig() if config is None else config
        self.train = bool(train)
        self.generator = generator
        self._jitter = None
        if self.train and self.config.color_jitter is not None:
            from torchvision.transforms import v2

            b, c, s, h = self.config.color_jitter
            self._jitter = v2.ColorJitter(brightness=b, contrast=c, saturation=s, hue=h)

    def _rand(self) -> float:
        return float(torch.rand((), generator=self.generator))

    def plan(self, height: int, width: int) -> tuple[np.ndarray, tuple[int, int], tuple[int, int], tuple[int, int], bool]:
        """Draw the geometry for one ``height x width`` image.

        Returns:
            ``(affine (3, 3), resized (rh, rw), crop (top, left), out (h, w), flip)``.
        """
        cfg = self.config
        h, w = cfg.size if cfg.size is not None else (height, width)
        s = max(h / height, w / width)
        if self.train:
            lo, hi = cfg.scale_range
            s *= lo + (hi - lo) * self._rand()
        rh, rw = max(1, round(height * s)), max(1, round(width * s))
        if self.train:
            top = min(0, rh - h) + int(math.floor(self._rand() * (abs(rh - h) + 1)))
            left = min(0, rw - w) + int(math.floor(self._rand() * (abs(rw - w) + 1)))
            flip = self._rand() < cfg.flip_prob
        else:
            top = {"top": 0, "center": (rh - h) // 2, "bottom": rh - h}[cfg.crop_anchor]
            left = (rw - w) // 2
            flip = False
        A = resize_crop_flip_affine((rw / width, rh / height), top, left, flip, w)
        return A, (rh, rw), (top, left), (h, w), flip

    def __call__(self, images: Sequence[torch.Tensor], intrinsics, lidar2img):
        """Transform the images of one frame.

        Args:
            images: N float tensors ``(3, H_i, W_i)`` in [0, 1].
            intrinsics: ``(N, 3, 3)``.
            lidar2img: ``(N, 4, 4)``.

        Returns:
            ``(images (N, 3, h, w), intrinsics (N, 3, 3), lidar2img (N, 4, 4), affine (N, 3, 3))``
            (matrices in float64).
        """
        outs, affs = [], []
        for img in images:
            _, H, W = img.shape
            A, (rh, rw), (top, left), (h, w), flip = self.plan(H, W)
            x = img
            if (rh, rw) != (H, W):
                x = F.interpolate(x[None], size=(rh, rw), mode="bilinear", align_corners=False,
                                  antialias=rh < H or rw < W)[0].clamp_(0.0, 1.0)
            if (top, left, h, w) != (0, 0, rh, rw):
                x = crop_pad(x, top, left, h, w)
            if flip:
                x = torch.flip(x, dims=(-1,))
            if self._jitter is not None:
                x = self._jitter(x)
            outs.append(x)
            affs.append(A)
        if len({tuple(o.shape) for o in outs}) > 1:
            raise DatasetError(f"camera images have different sizes {[tuple(o.shape[1:]) for o in outs]}; "
                               "set ImageAugConfig.size")
        out = torch.stack(outs)
        if self.config.normalize is not None:
            mean, std = (torch.tensor(v, dtype=out.dtype).view(1, 3, 1, 1) for v in self.config.normalize)
            out = (out - mean) / std
        A = torch.from_numpy(np.stack(affs))
        K, L = apply_image_affine(A, torch.as_tensor(np.asarray(intrinsics), dtype=torch.float64),
                                  torch.as_tensor(np.asarray(lidar2img), dtype=torch.float64))
        return out, K, L, A


__all__ = [
    "CROP_ANCHORS", "IMAGENET", "ImageAugConfig", "MultiViewTransform", "apply_image_affine", "crop_pad",
    "resize_crop_flip_affine",
]
