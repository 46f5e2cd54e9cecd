"""The mixture op: semantic superquadrics + a voxel grid → occupancy and class probabilities.

For every voxel centre ``x`` (docs/design.md §3):

    q_i(x)   = cut(exp(-f_i(x) / 2))                (see :mod:`quadtk.ops.support` for the cut)
    p_occ(x) = 1 - prod_i (1 - q_i(x))              (as -expm1(sum_i log(1 - min(q_i, Q_CAP))))
    sem(x)   = sum_i a_i q_i c_i / sum_i a_i q_i    (uniform where the denominator < 1e-9)
    P(x)     = [p_occ * sem_0..C-1, 1 - p_occ]      (channel C is empty)

Two backends compute it, one function each with the same signature and return value
(:func:`backend_function`): ``"taichi"`` (kernels with a hand-written backward, CPU or CUDA;
:func:`quadtk.ops.taichi_backend.mixture`) and ``"torch"`` (the pure-PyTorch twin, the
specification; :func:`quadtk.ops.reference.mixture`); ``"auto"`` takes Taichi when it is
installed. Both are differentiable with respect to every attribute.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..core.grid import GridSpec
from ..core.superquadrics import Superquadrics, world_to_local
from . import reference
from .support import DEFAULT_THRESHOLD, check_threshold, plan_support

BACKENDS = ("auto", "taichi", "torch")


@dataclass
class MixtureOutput:
    """Result of :func:`superquadric_mixture` (B scenes on a grid of shape X, Y, Z).

    Attributes:
        occupancy: ``(B, X, Y, Z)`` p_occ in [0, 1].
        probs: ``(B, C + 1, X, Y, Z)`` class probabilities, channel C = empty; ``None`` when
            called with ``semantics=False``.
        log_free: ``(B, X, Y, Z)`` log(1 - p_occ), for losses that want it without rounding.
        weight: ``(B, X, Y, Z)`` sum_i a_i q_i, the opacity-weighted evidence behind ``sem``.
    """

    occupancy: torch.Tensor
    probs: torch.Tensor | None
    log_free: torch.Tensor
    weight: torch.Tensor

    def labels(self, occupied_threshold: float = 0.5) -> torch.Tensor:
        """``(B, X, Y, Z)`` int64 prediction: argmax of ``probs``, or binary occupancy (1/empty)."""
        if self.probs is not None:
            return self.probs.argmax(dim=1)
        return (self.occupancy > occupied_threshold).long()


def _check(sq: Superquadrics, grid: GridSpec, backend: str, check_values: bool) -> None:
    if not isinstance(sq, Superquadrics):
        raise ValueError(f"superquadrics must be a Superquadrics, got {type(sq).__name__}")
    if not isinstance(grid, GridSpec):
        raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if sq.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"superquadrics must be float32 or float64, got {sq.dtype}")
    sq.validate(check_values=check_values)


def resolve_backend(backend: str, device: torch.device) -> str:
    from . import runtime

    if backend == "auto":
        ok = device.type in ("cpu", "cuda") and runtime.available()
        return "taichi" if ok else "torch"
    return backend


def backend_function(backend: str):
    """The mixture function of ``backend`` ("taichi" or "torch").

    Both take ``(means, rot, log_scales, eps1, eps2, opacity, semantics, plan)`` and return
    ``(log_free, weight, occupancy, probs)`` (see :func:`quadtk.ops.reference.mixture`).
    """
    if backend == "taichi":
        from . import taichi_backend  # imports no Taichi until a kernel runs

        return taichi_backend.mixture
    if backend == "torch":
        return reference.mixture
    raise ValueError(f"backend must be 'taichi' or 'torch', got {backend!r}")


def superquadric_mixture(
    sq: Superquadrics,
    grid: GridSpec,
    *,
    threshold: float = DEFAULT_THRESHOLD,
    semantics: bool = True,
    backend: str = "auto",
    check: bool = True,
    dense: bool = False,
) -> MixtureOutput:
    """Evaluate a batch of semantic superquadric mixtures on a voxel grid.

    Args:
        sq: ``B`` scenes of ``P`` superquadrics (float32 or float64, CPU or CUDA).
        grid: the voxel grid; voxel centres are evaluated.
        threshold: contribution threshold ``tau`` in ``[0, 0.5)``; a primitive touches only
            voxels where its occupancy exceeds it (``0`` evaluates every voxel: slow).
        semantics: also compute class probabilities (``probs``).
        backend: ``"auto"``, ``"taichi"`` or ``"torch"``.
        check: validate shapes, dtypes, devices and finiteness (one device sync).
        dense: torch backend only — evaluate every pair, ignoring the support (for tests).

    Returns:
        A :class:`MixtureOutput`; differentiable with respect to every attribute of ``sq``.

    Example:
        >>> import quadtk
        >>> g = quadtk.GridSpec((-2.0, -2.0, -2.0), 0.25, (16, 16, 16))
        >>> sq = quadtk.Superquadrics.create([[0.0, 0.0, 0.0]], [[1.0, 0.5, 0.5]], semantics=[4])
        >>> out = quadtk.superquadric_mixture(sq, g)
        >>> out.probs.shape
        torch.Size([1, 18, 16, 16, 16])
    """
    _check(sq, grid, backend, check)
    threshold = check_threshold(threshold)
    backend = resolve_backend(backend, sq.device)
    if dense and backend != "torch":
        raise ValueError("dense=True is only available with backend='torch'")
    rot = world_to_local(sq.quats)
    log_scales = torch.log(sq.scales)
    plan = plan_support(sq.means, rot, sq.scales, sq.eps1, grid, threshold, eps2=sq.eps2)
    sem_in = sq.semantics if semantics else None
    options = {"dense": True} if dense else {}
    log_free, weight, occ, probs = backend_function(backend)(
        sq.means, rot, log_scales, sq.eps1, sq.eps2, sq.opacity, sem_in, plan, **options)
    B, shape = log_free.shape[0], (log_free.shape[0], *grid.shape)
    return MixtureOutput(
        occupancy=occ.reshape(shape),
        probs=None if probs is None else probs.reshape(B, probs.shape[1], *grid.shape),
        log_free=log_free.reshape(shape),
        weight=weight.reshape(shape),
    )
