"""Seeded random superquadric scenes for tests, benchmarks and examples."""

from __future__ import annotations

import torch

from .classes import NUM_SEMANTIC
from .grid import GridSpec
from .superquadrics import Superquadrics


def random_superquadrics(
    num_primitives: int,
    grid: GridSpec,
    *,
    batch_size: int = 1,
    seed: int = 0,
    scale_range: tuple[float, float] = (0.5, 3.0),
    eps_range: tuple[float, float] = (0.25, 1.5),
    opacity_range: tuple[float, float] = (0.2, 1.0),
    num_classes: int = NUM_SEMANTIC,
    dtype: torch.dtype = torch.float32,
    device=None,
    margin: float = 0.0,
) -> Superquadrics:
    """``batch_size`` scenes of ``num_primitives`` random superquadrics inside ``grid``.

    Means are uniform in the grid (shrunk by ``margin`` metres on every side), scales and
    exponents uniform in their ranges, rotations uniform (normalised Gaussian quaternions)
    and class probabilities a softmax of standard normals. The draw is made in float64 on
    the CPU from ``torch.Generator().manual_seed(seed)``, so it does not depend on dtype or device.
    """
    gen = torch.Generator().manual_seed(seed)
    B, P = batch_size, num_primitives
    u = lambda *shape: torch.rand(*shape, generator=gen, dtype=torch.float64)  # noqa: E731
    lo = torch.tensor(grid.origin, dtype=torch.float64) + margin
    hi = torch.tensor(grid.upper, dtype=torch.float64) - margin
    means = lo + (hi - lo) * u(B, P, 3)
    scales = scale_range[0] + (scale_range[1] - scale_range[0]) * u(B, P, 3)
    quats = torch.randn(B, P, 4, generator=gen, dtype=torch.float64)
    quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    eps = eps_range[0] + (eps_range[1] - eps_range[0]) * u(B, P, 2)
    opacity = opacity_range[0] + (opacity_range[1] - opacity_range[0]) * u(B, P)
    sem = torch.softmax(torch.randn(B, P, num_classes, generator=gen, dtype=torch.float64), dim=-1)
    sq = Superquadrics(means, scales, quats, eps[..., 0].clone(), eps[..., 1].clone(), opacity, sem)
    return sq.to(dtype=dtype, device=device)
