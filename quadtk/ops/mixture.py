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

import math
from typing import NamedTuple

import torch

from ..core.grid import GridSpec
from ..core.superquadrics import Superquadrics, world_to_local
from . import reference
from .support import DEFAULT_THRESHOLD, check_threshold, plan_support

BACKENDS = ("auto", "taichi", "torch")


class Touched(NamedTuple):
    """The touched voxels of a :class:`MixtureOutput` (:meth:`MixtureOutput.touched`).

    Attributes:
        index: ``(T,)`` int64 flat indices ``b * N + n`` (increasing) of the voxels some
            primitive has ``q_cut > 0`` at; log_free, weight, occupancy: ``(T,)`` their values
            (differentiable); slot: ``(B * N,)`` int32 map from a voxel to its position in
            ``index`` (-1: untouched).
    """

    index: torch.Tensor
    log_free: torch.Tensor
    weight: torch.Tensor
    occupancy: torch.Tensor
    slot: torch.Tensor


class MixtureOutput:
    """Result of :func:`superquadric_mixture` (B scenes on a grid of shape X, Y, Z).

    Attributes:
        occupancy: ``(B, X, Y, Z)`` p_occ in [0, 1].
        log_free: ``(B, X, Y, Z)`` log(1 - p_occ), for losses that want it without rounding.
        weight: ``(B, X, Y, Z)`` sum_i a_i q_i, the opacity-weighted evidence behind ``sem``.
        sem_index: ``(M,)`` int64 flat indices ``b * X*Y*Z + (x * Y + y) * Z + z`` (increasing)
            of the *listed* voxels, those whose evidence ``weight`` exceeds ``SEM_EPS``; the
            class distribution of every other voxel is uniform. ``None`` without semantics.
        sem: ``(M, C)`` class distributions of the listed voxels (rows sum to 1).
        probs: ``(B, C + 1, X, Y, Z)`` class probabilities ``[p_occ * sem_0..C-1, 1 - p_occ]``
            (channel C = empty), laid out densely on first access (differentiable); ``None``
            without semantics. Losses use :meth:`probs_at` / :meth:`prob_of` instead, which
            touch only the voxels they need.

    ``superquadric_mixture(..., compact=True)`` returns the *compact form* instead
    (:meth:`compact`): the values of the touched voxels only, the dense attributes laid out when
    read; every method works on either form.

    It can also be made from dense ``probs`` (``MixtureOutput(occupancy=..., probs=...,
    log_free=..., weight=...)``); the methods work the same on either form.
    """

    def __init__(self, occupancy, probs=None, log_free=None, weight=None, *, sem_index=None, sem=None):
        self._occupancy = occupancy
        self._log_free = log_free
        self._weight = weight
        self.sem_index = sem_index
        self.sem = sem
        self._probs = probs
        self._slot = None
        self._shape = None if occupancy is None else tuple(occupancy.shape)
        self._rows = None  # compact form: (log_free, weight, occupancy) of the touched voxels
        if probs is not None and sem is not None:
            raise ValueError("give either dense probs or the listed voxels' sem, not both")

    @classmethod
    def compact(cls, shape, index, log_free, weight, occupancy, sem=None) -> "MixtureOutput":
        """The compact form: values of the *touched* voxels only (some primitive reaches them).

        ``shape`` is ``(B, X, Y, Z)``; ``index`` ``(T,)`` int64 the touched voxels' flat indices
        ``b * N + n`` (increasing); ``log_free``, ``weight``, ``occupancy`` ``(T,)`` their values
        (every other voxel has 0, 0, 0); ``sem`` ``(T, C)`` their class distributions (uniform
        where ``weight <= SEM_EPS``) or None. Every touched voxel is listed
        (``sem_index`` is ``index``). Memory and the cost of the methods grow with T, not with
        the grid; the dense attributes (``occupancy``, ``log_free``, ``weight``, ``probs``) are
        laid out, differentiably, only when read.
        """
        out = cls(None, sem_index=index, sem=sem)
        out._shape = tuple(shape)
        out._rows = (log_free, weight, occupancy)
        return out

    @property
    def is_compact(self) -> bool:
        """Whether this output holds the touched voxels' values only (:meth:`compact`)."""
        return self._rows is not None

    @property
    def shape(self) -> tuple[int, ...]:
        """``(B, X, Y, Z)``."""
        return self._shape

    def _laid_out(self, name: str, j: int) -> torch.Tensor:
        """Dense attribute ``name``: in the compact form laid out from rows ``j`` on first access
        (differentiable; every untouched voxel 0)."""
        if getattr(self, name) is None and self._rows is not None:
            rows = self._rows[j]
            flat = torch.zeros(math.prod(self._shape), dtype=rows.dtype, device=rows.device)
            setattr(self, name, flat.index_copy(0, self.sem_index, rows).reshape(self._shape))
        return getattr(self, name)

    @property
    def occupancy(self) -> torch.Tensor:
        """``(B, X, Y, Z)`` p_occ (laid out on first access in the compact form)."""
        return self._laid_out("_occupancy", 2)

    @property
    def log_free(self) -> torch.Tensor:
        """``(B, X, Y, Z)`` log(1 - p_occ) (laid out on first access in the compact form)."""
        return self._laid_out("_log_free", 0)

    @property
    def weight(self) -> torch.Tensor:
        """``(B, X, Y, Z)`` sum_i a_i q_i (laid out on first access in the compact form)."""
        return self._laid_out("_weight", 1)

    def touched(self) -> "Touched":
        """The voxels some primitive reaches (:class:`Touched`: their flat indices, log_free,
        weight and occupancy, and the map from a voxel to its row); every other voxel has
        log_free = weight = occupancy = 0. The compact form has them at hand; the dense form
        finds them (voxels with ``log_free < 0`` or ``weight > 0``: one pass over the grid)."""
        if self._rows is not None:
            return Touched(self.sem_index, self._rows[0], self._rows[1], self._rows[2], self._slots())
        lf = self.log_free.reshape(-1)
        with torch.no_grad():
            index = torch.nonzero((lf < 0) | (self.weight.reshape(-1) > 0)).reshape(-1)
        slot = reference.slot_map(index, lf.numel(), torch.int32)
        pick = lambda t: t.reshape(-1).index_select(0, index)  # noqa: E731
        return Touched(index, pick(lf), pick(self.weight), pick(self.occupancy), slot)

    def occupancy_at(self, flat: torch.Tensor) -> torch.Tensor:
        """``(K,)`` p_occ at the flat voxel indices ``flat`` (``b * N + n``), differentiable."""
        if self._rows is None:
            return self.occupancy.reshape(-1).index_select(0, flat)
        occ = self._rows[2]
        if not occ.shape[0]:
            return torch.zeros(flat.shape, dtype=occ.dtype, device=occ.device)
        slot = self._slots().index_select(0, flat)
        return torch.where(slot >= 0, occ.index_select(0, slot.clamp_min(0)), 0.0)

    @property
    def num_classes(self) -> int | None:
        """C, the number of classes besides empty (``None`` without semantics)."""
        if self.sem is not None:
            return self.sem.shape[1]
        return None if self._probs is None else self._probs.shape[1] - 1

    @property
    def probs(self) -> torch.Tensor | None:
        if self._probs is None and self.sem is not None:
            B, shape = self._shape[0], self._shape[1:]
            occ = self.occupancy.reshape(-1, 1)
            full = torch.full((occ.shape[0], self.num_classes), 1.0 / self.num_classes, dtype=occ.dtype, device=occ.device)
            full = full.index_copy(0, self.sem_index, self.sem)
            dense = torch.cat([occ * full, 1.0 - occ], dim=1)  # (B * N, C + 1)
            self._probs = dense.reshape(B, -1, self.num_classes + 1).transpose(1, 2).reshape(B, -1, *shape)
        return self._probs

    def _slots(self) -> torch.Tensor:
        """``(B * N,)`` row of each voxel in ``sem`` (-1: not listed)."""
        if self._slot is None:
            self._slot = reference.slot_map(self.sem_index, math.prod(self._shape), torch.int32)
        return self._slot

    def _check_semantics(self) -> None:
        if self.sem is None and self._probs is None:
            raise ValueError("this MixtureOutput has no class probabilities (made with semantics=False)")

    def probs_at(self, flat: torch.Tensor) -> torch.Tensor:
        """``(C + 1, K)`` class probabilities at the flat voxel indices ``flat`` ``(K,)``
        (``b * N + n``), differentiable; only those voxels are touched."""
        self._check_semantics()
        if self.sem is None:
            C1 = self._probs.shape[1]
            return self._probs.transpose(0, 1).reshape(C1, -1).index_select(1, flat)
        occ = self.occupancy_at(flat)[:, None]
        uniform = torch.full((flat.numel(), self.num_classes), 1.0 / self.num_classes, dtype=occ.dtype, device=occ.device)
        if self.sem.shape[0]:
            slot = self._slots().index_select(0, flat)
            rows = torch.where((slot >= 0)[:, None], self.sem.index_select(0, slot.clamp_min(0)), uniform)
        else:  # no voxel has evidence: every distribution is uniform
            rows = uniform
        return torch.cat([occ * rows, 1.0 - occ], dim=1).T

    def prob_of(self, flat: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """``(K,)`` probability of class ``classes[k]`` (0..C, C = empty) at voxel ``flat[k]``."""
        self._check_semantics()
        C = self.num_classes
        if self.sem is None:
            C1 = self._probs.shape[1]
            return self._probs.transpose(0, 1).reshape(C1, -1)[classes, flat]
        occ = self.occupancy_at(flat)
        s = torch.full_like(occ, 1.0 / C)
        if self.sem.shape[0]:
            slot = self._slots().index_select(0, flat).long()
            lin = slot.clamp_min(0) * C + classes.clamp_max(C - 1)  # one 1-D gather (cheap backward)
            s = torch.where(slot >= 0, self.sem.reshape(-1).index_select(0, lin), s)
        return torch.where(classes >= C, 1.0 - occ, occ * s)

    def class_rows(self, flat: torch.Tensor) -> torch.Tensor:
        """``(K, C)`` class distributions (the occupied part's split, rows sum to 1) at the flat
        voxel indices ``flat``: uniform where a voxel is not listed (or, in the dense form, has
        no occupancy)."""
        self._check_semantics()
        C = self.num_classes
        if self.sem is None:
            p = self.probs_at(flat)[:C].T
            occ = p.sum(1, keepdim=True)
            return torch.where(occ > 0, p / occ.clamp_min(1e-30), torch.full_like(p, 1.0 / C))
        if not self.sem.shape[0]:
            return torch.full((flat.numel(), C), 1.0 / C, dtype=self.sem.dtype, device=self.sem.device)
        slot = self._slots().index_select(0, flat)
        rows = self.sem.index_select(0, slot.clamp_min(0))
        unlisted = torch.nonzero(slot < 0).reshape(-1)
        if unlisted.numel():
            rows.index_fill_(0, unlisted, 1.0 / C)  # rows is a fresh gather
        return rows

    def select(self, b: int) -> "MixtureOutput":
        """Scene ``b`` of the batch as a batch of one."""
        one = slice(b, b + 1)
        if self._rows is not None:
            N = math.prod(self._shape[1:])
            keep = torch.nonzero(self.sem_index // N == b).reshape(-1)
            rows = [t.index_select(0, keep) for t in self._rows]
            sem = None if self.sem is None else self.sem.index_select(0, keep)
            return MixtureOutput.compact((1, *self._shape[1:]), self.sem_index.index_select(0, keep) - b * N, *rows, sem)
        if self.sem is None:
            probs = None if self._probs is None else self._probs[one]
            return MixtureOutput(self.occupancy[one], probs, self.log_free[one], self.weight[one])
        N = self.occupancy[0].numel()
        keep = torch.nonzero(self.sem_index // N == b).reshape(-1)
        return MixtureOutput(self.occupancy[one], None, self.log_free[one], self.weight[one],
                             sem_index=self.sem_index.index_select(0, keep) - b * N, sem=self.sem.index_select(0, keep))

    def labels(self, occupied_threshold: float = 0.5) -> torch.Tensor:
        """``(B, X, Y, Z)`` int64 prediction: argmax of ``probs`` (the first class on ties), or
        binary occupancy (1/empty) without semantics."""
        if self.sem is None:
            if self._probs is not None:
                return self._probs.argmax(dim=1)
            return (self.occupancy > occupied_threshold).long()
        C = self.num_classes
        if self._rows is not None:  # untouched voxels: p_occ = 0, empty
            out = torch.full((math.prod(self._shape),), C, dtype=torch.long, device=self.sem.device)
            o = self._rows[2].detach()[:, None]
        else:
            occ = self.occupancy.detach().reshape(-1)
            # a voxel with the uniform distribution: class 0 if p_occ / C >= 1 - p_occ, else empty
            out = torch.where(occ * (1.0 / C) >= 1.0 - occ, 0, C)
            o = occ.index_select(0, self.sem_index)[:, None]
        listed = torch.cat([o * self.sem.detach(), 1.0 - o], dim=1).argmax(dim=1)
        out = out.index_copy(0, self.sem_index, listed)
        return out.reshape(self._shape)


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
    ``(log_free, weight, occupancy, index, sem)`` (see :func:`quadtk.ops.reference.mixture`).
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
    compact: bool = False,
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
        compact: return the compact form (:meth:`MixtureOutput.compact`): the values of the
            voxels some primitive reaches only, so that memory and the losses' work grow with
            those, not with the grid (the fitter's form; the same values to rounding).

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
    if compact:
        options["compact"] = True
    log_free, weight, occ, index, sem = backend_function(backend)(
        sq.means, rot, log_scales, sq.eps1, sq.eps2, sq.opacity, sem_in, plan, **options)
    shape = (sq.means.shape[0], *grid.shape)
    if compact:
        return MixtureOutput.compact(shape, index, log_free, weight, occ, sem)
    return MixtureOutput(occ.reshape(shape), None, log_free.reshape(shape), weight.reshape(shape),
                         sem_index=index, sem=sem)
