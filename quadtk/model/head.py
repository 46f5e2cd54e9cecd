"""The decoder and the loss: superquadrics → occupancy through the mixture op, supervised per block.

The head has no parameters of its own: it is :func:`quadtk.superquadric_mixture` on the
model's grid (batched; Taichi on CPU or CUDA, or the PyTorch twin), the same op ``quadtk
fit`` uses. The loss sums one term per supervised block output (the last ``supervise_last``):

- ``head``: :func:`quadtk.losses.head_loss` — the reference's ``10 x`` class-weighted NLL
  (noise ignored) plus Lovász-softmax on non-empty ground truth;
- ``fit``: :func:`quadtk.losses.fit_loss` — NLL plus Lovász over every non-noise voxel, empty
  included, so false positives cost as much as misses.

Each scene of the batch is scored on its own and the terms are averaged over the batch. The NLL's
class weights are ``head.class_weights`` (the loss kind's own, or balanced per scene from its own
ground truth), the empty class's at ``head.empty_weight`` if set.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ..core.grid import GridSpec
from ..core.superquadrics import Superquadrics
from ..core.classes import EMPTY, NUM_CLASSES, REFERENCE_CLASS_WEIGHTS
from ..losses import LOSSES, balanced_class_weights
from ..ops import MixtureOutput, superquadric_mixture
from .config import HeadConfig


class OccupancyHead(nn.Module):
    """``forward(sq)`` → :class:`quadtk.ops.MixtureOutput` on ``grid``; :meth:`loss` scores it."""

    def __init__(self, cfg: HeadConfig, grid: GridSpec):
        super().__init__()
        self.cfg, self.grid = cfg, grid
        table = None  # the fixed NLL weights when only head.empty_weight changes the loss's own
        if cfg.class_weights == "default" and cfg.empty_weight is not None:
            table = torch.tensor(REFERENCE_CLASS_WEIGHTS if cfg.loss_kind == "head" else (1.0,) * NUM_CLASSES)
            table[EMPTY] = cfg.empty_weight
        self.register_buffer("_table", table, persistent=False)  # moves with the model: no copy per step

    def forward(self, sq: Superquadrics) -> MixtureOutput:
        return superquadric_mixture(sq, self.grid, threshold=self.cfg.threshold, backend=self.cfg.backend)

    def loss(self, out: MixtureOutput, labels: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Mean over the batch of the configured loss; labels ``(B, X, Y, Z)``, mask bool or None."""
        fn = LOSSES[self.cfg.loss_kind]
        terms = []
        for b in range(labels.shape[0]):
            m = None if mask is None else mask[b : b + 1]
            w = self.class_weights(labels[b : b + 1], m)
            if w is not None:
                w = w.to(device=out.occupancy.device, dtype=out.occupancy.dtype)  # a no-op where it already is
            terms.append(fn(out.select(b), labels[b : b + 1], m, weights=w))
        return torch.stack(terms).mean()

    def class_weights(self, labels: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor | None:
        """``(18,)`` NLL weights for one scene's labels (``head.class_weights``,
        ``head.empty_weight``), or ``None`` for the loss kind's own."""
        c = self.cfg
        if c.class_weights != "balanced":
            return self._table
        w = balanced_class_weights(labels, None if mask is None else mask.bool())
        if c.empty_weight is not None:
            w[EMPTY] = c.empty_weight
        return w
