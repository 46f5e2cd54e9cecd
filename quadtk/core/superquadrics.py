"""The batched semantic superquadric container, its geometry and its raw (unconstrained) parameterisation.

A superquadric has a mean ``m`` (3, metres), semi-axes ``s`` (3, metres), a unit quaternion
``q = (w, x, y, z)`` giving its orientation, exponents ``eps1`` (z / north-south) and ``eps2``
(x-y / east-west), an opacity ``a`` in (0, 1) and a distribution over the 17 semantic classes
0..16. Rotation convention: ``R(q)`` is the usual rotation matrix of ``q``; it maps the
primitive's local axes to the world, so world points go to local coordinates with
``t = R(q)^T (x - m)`` (:func:`world_to_local`, the matrix the kernels consume).

Geometry shared by the fitter, the network and the exporters: the volume inside ``f <= 1``
(:func:`superquadric_volume`) and the split of a primitive into two halves along its longest
axis (:func:`split_longest_axis`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from .classes import NUM_SEMANTIC
from .grid import GridSpec, grid_bounds

SHAPES = ("superquadric", "gaussian")
"""Kinds of primitive: superquadrics, or Gaussians (superquadrics with eps1 = eps2 = 1)."""

_ATTRS = ("means", "scales", "quats", "eps1", "eps2", "opacity", "semantics")
_TRAILING = {"means": (3,), "scales": (3,), "quats": (4,), "eps1": (), "eps2": (), "opacity": ()}


@dataclass(frozen=True)
class ParamRanges:
    """Ranges of the activations that map raw parameters to superquadric attributes.

    Defaults are the reference network's (docs/design.md §3.4); fitting whole roads and buildings
    wants a larger ``scale_max``.
    """

    scale_min: float = 0.01
    scale_max: float = 3.2
    eps_min: float = 0.1
    eps_max: float = 2.0

    def __post_init__(self) -> None:
        if not (0 < self.scale_min < self.scale_max and math.isfinite(self.scale_max)):
            raise ValueError(f"scale range must satisfy 0 < min < max, got {self.scale_min}, {self.scale_max}")
        if not (0 < self.eps_min < self.eps_max <= 4):
            raise ValueError(f"eps range must satisfy 0 < min < max <= 4, got {self.eps_min}, {self.eps_max}")


@dataclass
class Superquadrics:
    """A batch of ``B`` scenes with ``P`` semantic superquadrics each.

    Shapes (all tensors share dtype and device):
        means ``(B, P, 3)``, scales ``(B, P, 3)``, quats ``(B, P, 4)`` (w, x, y, z, unit),
        eps1 ``(B, P)``, eps2 ``(B, P)``, opacity ``(B, P)``, semantics ``(B, P, C)`` with
        ``C = 17`` class probabilities (classes 0..16) by default.
    """

    means: torch.Tensor
    scales: torch.Tensor
    quats: torch.Tensor
    eps1: torch.Tensor
    eps2: torch.Tensor
    opacity: torch.Tensor
    semantics: torch.Tensor

    # -- shape ---------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_primitives(self) -> int:
        return self.means.shape[1]

    @property
    def num_classes(self) -> int:
        return self.semantics.shape[-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def device(self) -> torch.device:
        return self.means.device

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def map(self, fn) -> "Superquadrics":
        """Apply ``fn`` to every tensor (e.g. ``lambda t: t.detach()``)."""
        return Superquadrics(**{k: fn(v) for k, v in self.tensors().items()})

    def to(self, *args, **kwargs) -> "Superquadrics":
        return self.map(lambda t: t.to(*args, **kwargs))

    def detach(self) -> "Superquadrics":
        return self.map(lambda t: t.detach())

    def select(self, index) -> "Superquadrics":
        """Primitives ``index`` (a mask or indices over P) of every scene."""
        return self.map(lambda t: t[:, index])

    def validate(self, check_values: bool = True) -> None:
        """Raise ``ValueError`` naming the first attribute with a bad shape, dtype, device or value."""
        if self.means.dim() != 3 or self.means.shape[-1] != 3:
            raise ValueError(f"means must have shape (B, P, 3), got {tuple(self.means.shape)}")
        B, P = self.means.shape[:2]
        if not self.means.is_floating_point():
            raise ValueError(f"means must be a floating-point tensor, got {self.means.dtype}")
        for name in _ATTRS:
            t = getattr(self, name)
            if not isinstance(t, torch.Tensor):
                raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
            want = (B, P) + _TRAILING.get(name, (t.shape[-1] if t.dim() == 3 else -1,))
            if tuple(t.shape) != want or (name == "semantics" and t.shape[-1] < 1):
                raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
            if t.dtype != self.means.dtype:
                raise ValueError(f"{name} has dtype {t.dtype}, expected {self.means.dtype} like means")
            if t.device != self.means.device:
                raise ValueError(f"{name} is on {t.device}, expected {self.means.device} like means")
            if check_values and t.numel() and not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} contains NaN or Inf")
        if check_values and P:
            if bool((self.scales <= 0).any()):
                raise ValueError("scales must be positive")
            for name in ("eps1", "eps2"):
                if bool((getattr(self, name) <= 0).any()):
                    raise ValueError(f"{name} must be positive")
            if bool((self.quats.norm(dim=-1) < 1e-6).any()):
                raise ValueError("quats must be non-zero (unit quaternions, w x y z)")

    # -- construction --------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        means,
        scales,
        quats=None,
        eps1=1.0,
        eps2=1.0,
        opacity=1.0,
        semantics=None,
        num_classes: int = NUM_SEMANTIC,
        dtype=None,
        device=None,
    ) -> "Superquadrics":
        """Build from tensors or array-likes of shape ``(P, ...)`` or ``(B, P, ...)``.

        Scalars broadcast; ``quats`` defaults to identity; ``semantics`` may be class indices
        ``(B, P)`` (integer) or probabilities ``(B, P, C)``; default uniform.
        """
        means = torch.as_tensor(means, dtype=dtype, device=device)
        if not means.is_floating_point():
            means = means.to(torch.get_default_dtype())
        if means.dim() == 2:
            means = means[None]
        B, P = means.shape[:2]
        kw = dict(dtype=means.dtype, device=means.device)

        def full(value, trailing):
            t = torch.as_tensor(value, **kw)
            if t.dim() == len(trailing) + 1 and t.shape[0] == P:
                t = t[None]
            return t.expand((B, P) + trailing).clone()

        if quats is None:
            quats = torch.tensor([1.0, 0.0, 0.0, 0.0], **kw)
        if semantics is None:
            sem = torch.full((B, P, num_classes), 1.0 / num_classes, **kw)
        else:
            sem = torch.as_tensor(semantics, device=means.device)
            if not sem.is_floating_point():
                if sem.dim() == 1:
                    sem = sem[None]
                sem = torch.nn.functional.one_hot(sem.long(), num_classes).to(means.dtype)
            sem = full(sem.to(means.dtype), (sem.shape[-1],))
        q = full(quats, (4,))
        return cls(
            means=means,
            scales=full(scales, (3,)),
            quats=q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12),
            eps1=full(eps1, ()),
            eps2=full(eps2, ()),
            opacity=full(opacity, ()),
            semantics=sem,
        )

    @classmethod
    def empty(cls, batch_size: int = 1, num_classes: int = NUM_SEMANTIC, dtype=torch.float32, device=None):
        z = lambda *s: torch.zeros((batch_size, 0) + s, dtype=dtype, device=device)  # noqa: E731
        return cls(z(3), z(3), z(4), z(), z(), z(), z(num_classes))

    @staticmethod
    def cat(items: list["Superquadrics"], dim: int = 1) -> "Superquadrics":
        """Concatenate along primitives (``dim=1``) or scenes (``dim=0``)."""
        return Superquadrics(**{k: torch.cat([getattr(s, k) for s in items], dim=dim) for k in _ATTRS})

    def replace(self, **changes) -> "Superquadrics":
        return replace(self, **changes)


# ---------------------------------------------------------------------------------------
# Rotations
# ---------------------------------------------------------------------------------------


def quat_to_matrix(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` (w, x, y, z), normalised first."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(r: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (w, x, y, z) with ``w >= 0`` of rotation matrices ``(..., 3, 3)``."""
    m = r.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = torch.stack(
        [
            torch.stack([1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
            torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + 2 * m[:, 0, 0] - tr, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
            torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 + 2 * m[:, 1, 1] - tr, m[:, 1, 2] + m[:, 2, 1]], -1),
            torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 + 2 * m[:, 2, 2] - tr], -1),
        ],
        dim=1,
    )  # (N, 4 candidates, 4)
    best = torch.stack([1 + tr, 1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], -1).argmax(-1)
    q = cand[torch.arange(m.shape[0]), best]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(r.shape[:-2] + (4,))


def quat_to_matrix_np(quats) -> np.ndarray:
    """:func:`quat_to_matrix` for numpy: ``float64 (..., 3, 3)`` of quaternions ``(..., 4)``."""
    return quat_to_matrix(torch.from_numpy(np.array(quats, dtype=np.float64))).numpy()


def matrix_to_quat_np(r) -> np.ndarray:
    """:func:`matrix_to_quat` for numpy: ``float64 (..., 4)`` (w, x, y, z), ``w >= 0``, of ``(..., 3, 3)``."""
    return matrix_to_quat(torch.from_numpy(np.array(r, dtype=np.float64))).numpy()


def world_to_local(quats: torch.Tensor) -> torch.Tensor:
    """The matrices ``R(q)^T`` ``(..., 3, 3)`` that take ``x - m`` to local coordinates."""
    return quat_to_matrix(quats).transpose(-1, -2)


# ---------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------


def superquadric_volume(scales, eps1, eps2):
    """Volume inside ``f <= 1`` of superquadrics with semi-axes ``scales`` and exponents ``eps1, eps2``.

    ``V = 2 s_x s_y s_z eps1 eps2 B(eps1/2 + 1, eps1) B(eps2/2, eps2/2)`` with the beta function
    ``B(x, y) = Gamma(x) Gamma(y) / Gamma(x + y)`` (through ``lgamma``). Special cases: eps = 1 an
    ellipsoid ``4/3 pi s_x s_y s_z``; eps -> 0 the box ``8 s_x s_y s_z``; eps = 2 an octahedron.

    With tensors (``scales (..., 3)``, exponents ``(...)``): a ``(...)`` tensor in their dtype,
    differentiable. With numbers or arrays only: evaluated in float64, a float for one superquadric
    (``scales`` three numbers), else a numpy array.
    """
    given = (scales, eps1, eps2)
    if not any(isinstance(x, torch.Tensor) for x in given):
        v = superquadric_volume(*(torch.as_tensor(np.asarray(x, dtype=np.float64)) for x in given))
        return float(v) if v.dim() == 0 else v.numpy()
    like = next(x for x in given if isinstance(x, torch.Tensor))
    scales, eps1, eps2 = (x if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=like.dtype, device=like.device)
                          for x in given)

    def beta(a, b):
        return torch.exp(torch.lgamma(a) + torch.lgamma(b) - torch.lgamma(a + b))

    return 2.0 * scales.prod(-1) * eps1 * eps2 * beta(eps1 / 2 + 1, eps1) * beta(eps2 / 2, eps2 / 2)


def split_longest_axis(sq: Superquadrics, side: torch.Tensor, scale_min: float = 0.0) -> Superquadrics:
    """Halves of superquadrics cut across their longest local axis ``j``.

    ``side (B, P)`` in ``{-1, 0, +1}``: 0 leaves a primitive as it is; -1 / +1 give its half on that
    side of the centre: every attribute kept except ``s_j``, halved (at least ``scale_min``), and
    the mean, moved to ``m + side (s_j / 2) r_j`` (``r_j`` the axis in world coordinates), so that
    the two halves cover the parent's extent along ``j``. Differentiable in the attributes; the
    choice of the axis is not.
    """
    dtype = sq.scales.dtype
    split = side != 0
    axis = torch.argmax(sq.scales.detach(), dim=-1)  # (B, P) longest local axis
    onehot = torch.nn.functional.one_hot(axis, 3).to(dtype) * split[..., None].to(dtype)
    half = (sq.scales * onehot).sum(-1, keepdim=True) / 2  # s_j / 2 for split slots, else 0
    r_j = (quat_to_matrix(sq.quats) * onehot[..., None, :]).sum(-1)  # column j: the axis in the world
    means = sq.means + side[..., None].to(sq.means.dtype) * half * r_j
    scales = sq.scales * (1 - 0.5 * onehot)
    if scale_min > 0:
        scales = torch.where(onehot.bool(), scales.clamp_min(scale_min), scales)
    return sq.replace(means=means, scales=scales)


# ---------------------------------------------------------------------------------------
# Raw parameterisation
# ---------------------------------------------------------------------------------------


@dataclass
class RawParams:
    """Unconstrained parameters; :func:`activate` maps them to a :class:`Superquadrics`.

    Shapes: means ``(B, P, 3)`` (sigmoid into the grid range), scales ``(B, P, 3)`` (sigmoid
    into ``[scale_min, scale_max]``), quats ``(B, P, 4)`` (normalised), eps ``(B, P, 2)``
    (sigmoid into ``[eps_min, eps_max]``), opacity ``(B, P)`` (sigmoid), semantics
    ``(B, P, C)`` (softmax).
    """

    means: torch.Tensor
    scales: torch.Tensor
    quats: torch.Tensor
    eps: torch.Tensor
    opacity: torch.Tensor
    semantics: torch.Tensor

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def activate(raw: RawParams, grid: GridSpec, ranges: ParamRanges = ParamRanges()) -> Superquadrics:
    """Map raw parameters to superquadrics (differentiable)."""
    lo, hi = grid_bounds(grid, raw.means)
    eps = ranges.eps_min + (ranges.eps_max - ranges.eps_min) * torch.sigmoid(raw.eps)
    return Superquadrics(
        means=lo + (hi - lo) * torch.sigmoid(raw.means),
        scales=ranges.scale_min + (ranges.scale_max - ranges.scale_min) * torch.sigmoid(raw.scales),
        quats=raw.quats / raw.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12),
        eps1=eps[..., 0],
        eps2=eps[..., 1],
        opacity=torch.sigmoid(raw.opacity),
        semantics=torch.softmax(raw.semantics, dim=-1),
    )


def _logit(x: torch.Tensor, margin: float = 1e-4) -> torch.Tensor:
    x = x.clamp(margin, 1 - margin)
    return torch.log(x) - torch.log1p(-x)


def deactivate(sq: Superquadrics, grid: GridSpec, ranges: ParamRanges = ParamRanges()) -> RawParams:
    """Inverse of :func:`activate`; values outside the ranges are clamped just inside them."""
    lo, hi = grid_bounds(grid, sq.means)
    eps = torch.stack([sq.eps1, sq.eps2], dim=-1)
    return RawParams(
        means=_logit((sq.means - lo) / (hi - lo)),
        scales=_logit((sq.scales - ranges.scale_min) / (ranges.scale_max - ranges.scale_min)),
        quats=sq.quats / sq.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12),
        eps=_logit((eps - ranges.eps_min) / (ranges.eps_max - ranges.eps_min)),
        opacity=_logit(sq.opacity),
        semantics=torch.log(sq.semantics.clamp_min(1e-8)),
    )
