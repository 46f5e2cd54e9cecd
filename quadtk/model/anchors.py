"""The learnable initial superquadrics (anchors) and their instance features.

Three initialisations (:class:`~quadtk.model.config.AnchorConfig`):

- ``uniform``: means uniform in the grid (seeded), semi-axes ``scale``, identity rotation,
  opacity ``opacity``, exponents ``eps``, random class logits — the reference's anchors;
- ``file``: the superquadrics of a primitives file (:func:`quadtk.io.load_primitives`, e.g.
  the output of ``quadtk fit`` on a training frame; every scene in the file is used). With
  ``num = 0`` P is the file's; otherwise the file is **resampled** to P: the P with the largest
  opacity x volume are kept when it has more, and when it has fewer the largest are split along
  their longest axis (:mod:`quadtk.model.prune_split`) until there are P.
- ``prior``: the same from the fit of the training set's voxel prior that the training run makes
  and caches (:mod:`quadtk.train.prior`; its path is ``file``).

The anchors are stored as raw parameters (:func:`quadtk.core.deactivate` with the model's
ranges; attributes outside the ranges are clamped just inside) and activated on every forward.
The Gaussian shape (eps1 = eps2 = 1) has no exponent parameters: every parameter of the module
takes part in the forward, as data-parallel training requires (a stored ``eps`` entry of an
older Gaussian state dict is ignored on load). Instance features start at zero; the anchor
embedding tells the primitives apart.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ..core.classes import NUM_SEMANTIC
from ..core.grid import GridSpec
from ..core.superquadrics import ParamRanges, RawParams, Superquadrics, activate, deactivate, superquadric_volume
from .config import AnchorConfig
from .prune_split import apply_prune_split

_RAW = ("means", "scales", "quats", "eps", "opacity", "semantics")


def uniform_anchors(cfg: AnchorConfig, grid: GridSpec, num_classes: int = NUM_SEMANTIC) -> Superquadrics:
    """``(1, P)`` reference anchors (module docstring), seeded by ``cfg.seed``."""
    gen = torch.Generator().manual_seed(cfg.seed)
    lo, hi = torch.tensor(grid.origin), torch.tensor(grid.upper)
    P = cfg.num
    means = lo + (hi - lo) * torch.rand(P, 3, generator=gen)
    logits = torch.randn(P, num_classes, generator=gen)
    return Superquadrics.create(means, torch.full((P, 3), cfg.scale), eps1=cfg.eps, eps2=cfg.eps, opacity=cfg.opacity,
                                semantics=torch.softmax(logits, -1))


def resample(sq: Superquadrics, num: int) -> Superquadrics:
    """``(1, num)`` primitives from ``(1, P)``: the ``num`` largest by opacity x volume, or,
    when ``P < num``, the primitives plus halves of repeatedly split largest ones."""
    if num <= 0 or num == sq.num_primitives:
        return sq
    if sq.num_primitives == 0:
        raise ValueError("cannot resample an empty set of primitives")
    if num < sq.num_primitives:
        score = sq.opacity * superquadric_volume(sq.scales, sq.eps1, sq.eps2)
        keep = torch.sort(torch.topk(score[0], num).indices).values
        return sq.select(keep)
    while sq.num_primitives < num:
        P = sq.num_primitives
        k = min(P, num - P)
        parents = torch.topk(superquadric_volume(sq.scales, sq.eps1, sq.eps2)[0], k).indices
        source = torch.cat([torch.arange(P), parents])[None]  # slots P.. take the second halves
        side = torch.zeros(1, P + k, dtype=torch.int64)
        side[0, parents], side[0, P:] = -1, 1
        sq, _ = apply_prune_split(sq, torch.zeros(1, P, 1), source, side)
    return sq


def file_anchors(cfg: AnchorConfig, grid: GridSpec, num_classes: int = NUM_SEMANTIC) -> Superquadrics:
    """``(1, P)`` anchors from ``cfg.file`` (module docstring)."""
    from ..io.primitives import load_primitives

    sq, _, _ = load_primitives(cfg.file)
    if sq.num_classes != num_classes:
        raise ValueError(f"{cfg.file}: {sq.num_classes} semantic channels, the model has {num_classes}")
    flat = sq.map(lambda t: t.reshape(1, -1, *t.shape[2:]))  # every scene of the file
    return resample(flat, cfg.num)


class Anchors(nn.Module):
    """Learnable anchors: ``forward(B)`` gives ``(Superquadrics (B, P), features (B, P, D))``."""

    def __init__(self, cfg: AnchorConfig, grid: GridSpec, ranges: ParamRanges, dim: int, gaussian: bool,
                 num_classes: int = NUM_SEMANTIC):
        super().__init__()
        self.grid, self.ranges, self.gaussian = grid, ranges, gaussian
        init = file_anchors(cfg, grid, num_classes) if cfg.reads_file else uniform_anchors(cfg, grid, num_classes)
        raw = deactivate(init, grid, ranges)
        self._learned = tuple(name for name in _RAW if not (gaussian and name == "eps"))
        for name in self._learned:
            self.register_parameter(name, nn.Parameter(getattr(raw, name)[0].detach().clone()))
        self.features = nn.Parameter(torch.zeros(init.num_primitives, dim))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        if self.gaussian:
            state_dict.pop(prefix + "eps", None)  # pinned to 1: nothing to load
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def num(self) -> int:
        return self.features.shape[0]

    def forward(self, batch_size: int) -> tuple[Superquadrics, torch.Tensor]:
        raw = {name: getattr(self, name)[None].expand(batch_size, *getattr(self, name).shape) for name in self._learned}
        if self.gaussian:
            raw["eps"] = raw["means"].new_zeros(batch_size, self.num, 2)  # replaced by ones below
        sq = activate(RawParams(**raw), self.grid, self.ranges)
        if self.gaussian:
            sq = sq.replace(eps1=torch.ones_like(sq.eps1), eps2=torch.ones_like(sq.eps2))
        return sq, self.features[None].expand(batch_size, -1, -1)
