"""Voxel grid specification: origin, voxel size and shape, used everywhere instead of sizes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class GridSpec:
    """An axis-aligned voxel grid indexed ``[x, y, z]``.

    Attributes:
        origin: minimum corner of the grid in metres (the corner of voxel (0, 0, 0)).
        voxel_size: edge length of a voxel along x, y, z in metres.
        shape: number of voxels along x, y, z.

    Voxel ``(i, j, k)`` has its centre at ``origin + (index + 0.5) * voxel_size``.

    Example:
        >>> g = GridSpec.surroundocc()
        >>> g.shape, g.num_voxels
        ((200, 200, 16), 640000)
    """

    origin: tuple[float, float, float]
    voxel_size: tuple[float, float, float]
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        def triple(value, name, cast):
            if isinstance(value, (int, float)):
                value = (value, value, value)
            try:
                value = tuple(cast(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"grid {name} must be three numbers, got {value!r}") from None
            if len(value) != 3:
                raise ValueError(f"grid {name} must have three entries, got {len(value)}")
            return value

        origin = triple(self.origin, "origin", float)
        voxel = triple(self.voxel_size, "voxel_size", float)
        shape_f = triple(self.shape, "shape", float)
        if not all(math.isfinite(v) for v in origin):
            raise ValueError(f"grid origin must be finite, got {origin}")
        if not all(math.isfinite(v) and v > 0 for v in voxel):
            raise ValueError(f"grid voxel_size must be positive and finite, got {voxel}")
        if not all(math.isfinite(v) and v == int(v) and v >= 1 for v in shape_f):
            raise ValueError(f"grid shape must be positive integers, got {self.shape}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "voxel_size", voxel)
        object.__setattr__(self, "shape", tuple(int(v) for v in shape_f))

    # -- presets -------------------------------------------------------------------------
    @classmethod
    def surroundocc(cls) -> "GridSpec":
        """nuScenes occupancy of SurroundOcc: x, y in [-50, 50] m, z in [-5, 3] m, 0.5 m voxels."""
        return cls((-50.0, -50.0, -5.0), (0.5, 0.5, 0.5), (200, 200, 16))

    @classmethod
    def occ3d(cls) -> "GridSpec":
        """Occ3D-nuScenes: x, y in [-40, 40] m, z in [-1, 5.4] m, 0.4 m voxels."""
        return cls((-40.0, -40.0, -1.0), (0.4, 0.4, 0.4), (200, 200, 16))

    @classmethod
    def from_bounds(cls, lower, upper, voxel_size) -> "GridSpec":
        """A grid covering ``[lower, upper]`` with the given voxel size (rounded to whole voxels)."""
        vs = (voxel_size,) * 3 if isinstance(voxel_size, (int, float)) else tuple(voxel_size)
        shape = tuple(max(1, round((u - lo) / v)) for lo, u, v in zip(lower, upper, vs))
        return cls(tuple(lower), vs, shape)

    # -- derived -------------------------------------------------------------------------
    @property
    def num_voxels(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def upper(self) -> tuple[float, float, float]:
        """Maximum corner of the grid in metres."""
        return tuple(o + n * v for o, n, v in zip(self.origin, self.shape, self.voxel_size))

    @property
    def extent(self) -> tuple[float, float, float]:
        return tuple(n * v for n, v in zip(self.shape, self.voxel_size))

    def centers(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """Voxel centres, shape ``(X, Y, Z, 3)``."""
        axes = [
            o + (torch.arange(n, device=device, dtype=dtype) + 0.5) * v
            for o, n, v in zip(self.origin, self.shape, self.voxel_size)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)

    def to_dict(self) -> dict:
        return {"origin": list(self.origin), "voxel_size": list(self.voxel_size), "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict) -> "GridSpec":
        try:
            return cls(tuple(d["origin"]), tuple(d["voxel_size"]), tuple(d["shape"]))
        except (KeyError, TypeError) as e:
            raise ValueError(f"grid spec needs origin, voxel_size and shape: {e}") from None

    def crop(self, lo: tuple[int, int, int], size: tuple[int, int, int]) -> "GridSpec":
        """Sub-grid starting at voxel index ``lo`` with ``size`` voxels per axis."""
        for a in range(3):
            if lo[a] < 0 or size[a] < 1 or lo[a] + size[a] > self.shape[a]:
                raise ValueError(f"crop {lo}+{size} is outside grid of shape {self.shape}")
        origin = tuple(o + i * v for o, i, v in zip(self.origin, lo, self.voxel_size))
        return GridSpec(origin, self.voxel_size, tuple(size))


def grid_bounds(grid: GridSpec, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The grid's minimum and maximum corners as ``(3,)`` tensors of ``like``'s dtype and device."""
    lo = torch.tensor(grid.origin, dtype=like.dtype, device=like.device)
    hi = torch.tensor(grid.upper, dtype=like.dtype, device=like.device)
    return lo, hi
