"""The cameras of a batch of scenes: their projections and the size of the images they are for.

A projection alone does not say where a pixel lies in its image, and an image size alone says
nothing of the cameras, so the two travel together as one :class:`Views`: the network's
attention, the ray head and its placed anchors, the ray marcher and the visibility mask all take
one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True, eq=False)
class Views:
    """``N`` camera views of each of ``B`` scenes.

    Attributes:
        lidar2img: ``(B, N, 4, 4)`` projections from the grid's frame to homogeneous pixels
            ``[u d, v d, d, 1]`` (``d`` the depth along the optical axis) of the images as given,
            after any resize, crop or flip (:mod:`quadtk.data.cameras`).
        image_hw: ``(H, W)`` of those images, in pixels.

    Example:
        >>> v = Views(torch.eye(4).expand(2, 6, 4, 4), (112, 200))
        >>> v.batch_size, v.cams, v.image_hw
        (2, 6, (112, 200))
    """

    lidar2img: torch.Tensor
    image_hw: tuple[int, int]

    def __post_init__(self) -> None:
        L = self.lidar2img
        if not isinstance(L, torch.Tensor) or L.dim() != 4 or tuple(L.shape[-2:]) != (4, 4):
            got = tuple(L.shape) if hasattr(L, "shape") else type(L).__name__
            raise ValueError(f"lidar2img must be a (B, N, 4, 4) tensor, got {got}")
        hw = tuple(int(v) for v in self.image_hw)
        if len(hw) != 2 or min(hw) < 1:
            raise ValueError(f"image_hw must be (H, W) in pixels, got {self.image_hw}")
        object.__setattr__(self, "image_hw", hw)

    @classmethod
    def of_images(cls, images: torch.Tensor, lidar2img: torch.Tensor) -> "Views":
        """The views of ``images (..., H, W)`` through their projections ``(B, N, 4, 4)``."""
        return cls(lidar2img, tuple(images.shape[-2:]))

    @property
    def batch_size(self) -> int:
        """B, the scenes."""
        return self.lidar2img.shape[0]

    @property
    def cams(self) -> int:
        """N, the cameras per scene."""
        return self.lidar2img.shape[1]

    def to(self, device) -> "Views":
        """The same views with the projections on ``device``."""
        return Views(self.lidar2img.to(device), self.image_hw)


__all__ = ["Views"]
