"""Submanifold sparse 3D convolution over the primitives' centres.

Each scene's primitives are binned into cells of ``cell`` metres over the grid. Primitives that
share a cell are **pooled** (their features averaged; the reference drops all but one), the
convolution runs on the occupied cells only (submanifold: outputs exist exactly where inputs
do, so the sparsity pattern never dilates), and every primitive receives its cell's output.

Two implementations with one parameter layout, ``weight (out, k, k, k, in)`` and ``bias
(out,)`` (spconv's), so a state dict serves both:

- ``torch``: finds each cell's occupied neighbours by hashed cell keys (sort + binary search)
  and sums ``W[:, a, b, c, :] @ x[cell + (a, b, c) - k // 2]`` over the kernel taps (a
  cross-correlation, as spconv computes it), one gather-multiply-scatter per tap; pure PyTorch,
  any device, deterministic;
- ``spconv``: ``spconv.pytorch.SubMConv3d`` (when the package is installed).

``impl="auto"`` takes spconv for CUDA tensors when it imports, else the PyTorch one. spconv
2.3.8's CPU build is never chosen automatically: in our checks against a dense ``conv3d`` it gave
wrong outputs on most inputs of 1,200 or more cells, and its backward needs CUDA. The tests check
the PyTorch implementation against a dense convolution, and against spconv on a GPU.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from ..core.grid import GridSpec
from .config import SPARSE_IMPLS

def spconv_available() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "not usable"
        return False
    return True


def cell_indices(means: torch.Tensor, grid: GridSpec, cell: float) -> tuple[torch.Tensor, tuple[int, int, int]]:
    """``(B, P, 3)`` int64 cell of each centre (clamped into the grid) and the cell counts per axis."""
    origin = torch.tensor(grid.origin, dtype=means.dtype, device=means.device)
    dims = tuple(max(1, math.ceil(e / cell - 1e-9)) for e in grid.extent)
    hi = torch.tensor(dims, device=means.device) - 1
    idx = torch.floor((means.detach() - origin) / cell).long()
    return torch.minimum(idx.clamp_min(0), hi), dims


def pool_cells(cells: torch.Tensor, feats: torch.Tensor):
    """Mean-pool the features of primitives that share a cell.

    Args:
        cells: ``(B, P, 3)`` int64 cells; feats: ``(B, P, C)``.
    Returns:
        ``coords (M, 4)`` int64 ``[b, x, y, z]`` of the occupied cells (sorted), ``pooled (M, C)``
        and ``owner (B * P,)`` — the row of ``coords`` each primitive belongs to.
    """
    B, P = cells.shape[:2]
    b = torch.arange(B, device=cells.device).repeat_interleave(P)
    coords = torch.cat([b[:, None], cells.reshape(B * P, 3)], dim=1)
    uniq, owner = torch.unique(coords, dim=0, return_inverse=True)
    C = feats.shape[-1]
    flat = feats.reshape(B * P, C)
    total = flat.new_zeros(uniq.shape[0], C).index_add(0, owner, flat)
    count = torch.bincount(owner, minlength=uniq.shape[0]).to(flat.dtype)
    return uniq, total / count[:, None], owner


def _keys(coords: torch.Tensor, dims: tuple[int, int, int], pad: int) -> torch.Tensor:
    """Unique int64 keys of ``[b, x, y, z]`` rows (cells may lie ``pad`` outside the grid)."""
    sx, sy, sz = (d + 2 * pad for d in dims)
    c = coords[:, 1:] + pad
    return ((coords[:, 0] * sx + c[:, 0]) * sy + c[:, 1]) * sz + c[:, 2]


def neighbour_pairs(coords: torch.Tensor, dims: tuple[int, int, int], kernel: int):
    """Rulebook of a submanifold convolution: for every kernel tap ``t`` (``a``-major order over
    ``(a, b, c)`` in ``0..k-1``), the rows ``out`` whose neighbour ``cell + (a, b, c) - k // 2`` is
    occupied, and that neighbour's row ``src``.

    Returns:
        ``tap, out, src``: three ``(H,)`` int64 tensors over the H occupied (cell, tap) pairs.
    """
    r = kernel // 2
    M = coords.shape[0]
    keys = _keys(coords, dims, r)
    order = torch.argsort(keys)
    sorted_keys = keys[order]
    rng = torch.arange(-r, r + 1, device=coords.device)
    taps = torch.stack(torch.meshgrid(rng, rng, rng, indexing="ij"), -1).reshape(-1, 3)  # (k^3, 3)
    nb = coords[None].repeat(taps.shape[0], 1, 1)  # (k^3, M, 4)
    nb[..., 1:] += taps[:, None, :]
    inside = ((nb[..., 1:] >= 0) & (nb[..., 1:] < torch.tensor(dims, device=coords.device))).all(-1)
    nk = _keys(nb.reshape(-1, 4), dims, r).reshape(taps.shape[0], M)
    pos = torch.searchsorted(sorted_keys, nk).clamp_max(M - 1)
    hit = (sorted_keys[pos] == nk) & inside
    tap, out = torch.nonzero(hit, as_tuple=True)
    return tap, out, order[pos[tap, out]]


def submanifold_conv3d(coords: torch.Tensor, feats: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                       dims: tuple[int, int, int]) -> torch.Tensor:
    """Submanifold convolution on occupied cells (pure PyTorch: gather, multiply, scatter per tap).

    Args:
        coords: ``(M, 4)`` int64 ``[b, x, y, z]``, unique; feats: ``(M, I)``;
        weight: ``(O, k, k, k, I)``; bias: ``(O,)`` or None; dims: cells per axis.
    Returns:
        ``(M, O)``: ``sum_taps W[:, a, b, c, :] @ x[cell + (a, b, c) - k // 2]`` over occupied
        neighbours of the same scene, plus the bias.
    """
    O, k = weight.shape[0], weight.shape[1]
    taps = weight.reshape(O, k ** 3, -1).permute(1, 2, 0).unbind(0)  # k^3 x (I, O); one stack in backward
    tap, out_rows, src = neighbour_pairs(coords, dims, k)
    counts = torch.bincount(tap, minlength=k ** 3).tolist()
    # split (not slicing): its backward is one concatenation, where each slice's would be a full-size zero fill.
    # index_select, not feats[src]: a row is the source of several taps, and the backward of
    # advanced indexing on the CPU adds those rows with atomics in thread order (not reproducible);
    # index_select's backward is index_add, which adds in a fixed order.
    groups = feats.index_select(0, src).split(counts)  # (H, I) grouped by tap
    parts = [g @ taps[t] for t, g in enumerate(groups) if counts[t]]
    out = feats.new_zeros(coords.shape[0], O)
    if parts:
        out = out.index_add(0, out_rows, torch.cat(parts))
    return out if bias is None else out + bias


class SparseConv3d(nn.Module):
    """Pool primitives into cells, convolve the occupied cells, hand each primitive its cell's output.

    Args:
        channels: feature width (in = out); kernel: odd size; cell: metres; grid: the voxel grid
        the cells tile; impl: one of :data:`~quadtk.model.config.SPARSE_IMPLS`, ``auto``, ``torch``
        or ``spconv`` (module docstring).
    """

    def __init__(self, channels: int, kernel: int, cell: float, grid: GridSpec, impl: str = "auto"):
        super().__init__()
        if impl not in SPARSE_IMPLS:
            raise ValueError(f"sparse_conv.impl must be one of {SPARSE_IMPLS}, got {impl!r}")
        if impl == "spconv" and not spconv_available():
            raise ValueError("sparse_conv.impl = 'spconv' but spconv is not installed (pip install spconv-cu12x)")
        self.impl = impl
        self.kernel, self.cell, self.grid = kernel, float(cell), grid
        self.weight = nn.Parameter(torch.empty(channels, kernel, kernel, kernel, channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        nn.init.kaiming_uniform_(self.weight.view(channels, -1), a=math.sqrt(5))  # as nn.Conv3d: fan-in k^3 C
        self._spconv = None  # the spconv module, kept out of the state dict (it borrows our parameters)

    def uses_spconv(self, device: torch.device) -> bool:
        """Whether inputs on ``device`` go to spconv: always for ``impl="spconv"``; for ``"auto"`` on
        CUDA when spconv imports (its CPU build is not used: see the module docstring)."""
        if self.impl == "spconv":
            return True
        return self.impl == "auto" and device.type == "cuda" and spconv_available()

    def _spconv_forward(self, coords, pooled, dims, batch_size):
        import spconv.pytorch as spconv

        if self._spconv is None:
            C = self.weight.shape[0]
            self._spconv = [spconv.SubMConv3d(C, C, self.kernel, padding=self.kernel // 2, bias=True)]
        conv = self._spconv[0]
        conv.weight, conv.bias = self.weight, self.bias
        x = spconv.SparseConvTensor(pooled, coords.int(), list(dims), batch_size)
        y = conv(x)
        # spconv keeps the input's row order for submanifold convolutions; check it
        if not torch.equal(y.indices.long(), coords):
            raise RuntimeError("spconv reordered the cells of a submanifold convolution")
        return y.features

    def forward(self, means: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """``means (B, P, 3)`` and ``feats (B, P, C)`` → ``(B, P, C)``."""
        B, P, C = feats.shape
        cells, dims = cell_indices(means, self.grid, self.cell)
        coords, pooled, owner = pool_cells(cells, feats)
        if self.uses_spconv(feats.device):
            out = self._spconv_forward(coords, pooled, dims, B)
        else:
            out = submanifold_conv3d(coords, pooled, self.weight, self.bias, dims)
        return out.index_select(0, owner).reshape(B, P, -1)  # fixed-order backward (see above)
