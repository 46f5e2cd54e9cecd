"""The mixture op: Taichi against the PyTorch twin, gradients, edge cases and bad input."""

import dataclasses
import inspect
import math

import pytest
import torch

from quadtk import GridSpec, Superquadrics, superquadric_mixture
from quadtk.core.random import random_superquadrics
from quadtk.core.superquadrics import world_to_local
from quadtk.ops import DEFAULT_THRESHOLD, backend_function, plan_support, reference
from quadtk.ops.constants import SEM_EPS

from .conftest import requires_grad

SMALL = GridSpec((-4.0, -4.0, -2.0), 0.25, (32, 32, 16))
# tolerances: float64 agrees to rounding; float32 to a few ulp of the largest values
TOL = {torch.float64: dict(atol=1e-10, rtol=1e-9), torch.float32: dict(atol=3e-5, rtol=1e-4)}


def scene(dtype=torch.float64, P=24, B=2, seed=3, **kw):
    kw.setdefault("scale_range", (0.2, 1.4))
    kw.setdefault("eps_range", (0.1, 2.0))
    return random_superquadrics(P, SMALL, batch_size=B, seed=seed, dtype=dtype, margin=0.5, **kw)


def run(sq, backend, cot_seed=0, **kw):
    """Forward, then backward of a random linear functional of occupancy and probabilities."""
    sq = requires_grad(sq)
    out = superquadric_mixture(sq, SMALL, backend=backend, **kw)
    gen = torch.Generator().manual_seed(cot_seed)  # drawn on the CPU: the same cotangent on every device
    cot = lambda t: torch.randn(t.shape, generator=gen, dtype=sq.dtype).to(t.device)  # noqa: E731
    loss = (out.occupancy * cot(out.occupancy)).sum()
    if out.probs is not None:
        loss = loss + (out.probs * cot(out.probs)).sum()
    loss.backward()
    return out, {k: v.grad for k, v in sq.tensors().items()}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_taichi_matches_twin_forward_and_backward(dtype):
    sq = scene(dtype)
    ref, g_ref = run(sq, "torch")
    out, g = run(sq, "taichi")
    assert ref.occupancy.max() > 0.9, "scene should have occupied voxels"
    torch.testing.assert_close(out.occupancy, ref.occupancy, **TOL[dtype])
    torch.testing.assert_close(out.probs, ref.probs, **TOL[dtype])
    torch.testing.assert_close(out.log_free, ref.log_free, **TOL[dtype])
    for name in g_ref:
        scale = g_ref[name].abs().max().item()
        assert scale > 0, f"no gradient reached {name}"
        err = (g[name] - g_ref[name]).abs().max().item()
        limit = 1e-9 * scale if dtype == torch.float64 else 2e-5 * max(scale, 1.0)
        assert err <= limit, f"{name}: max gradient difference {err:.3g} (scale {scale:.3g})"


def test_taichi_matches_twin_with_gradient_on_some_voxels_only():
    """A loss that reads only some voxels (as the fit loss leaves the faint empty ones out):
    the backward skips the pairs of voxels without upstream gradient, and still equals the twin's
    (float64), through both the log_free / occupancy path and the class rows."""
    sq = scene(torch.float64)
    grads = {}
    for backend in ("torch", "taichi"):
        s = requires_grad(sq)
        out = superquadric_mixture(s, SMALL, backend=backend)
        gen = torch.Generator().manual_seed(1)
        keep = torch.rand(out.occupancy.shape, generator=gen) < 0.4  # 60 % of the voxels read nothing
        w_occ = torch.randn(out.occupancy.shape, generator=gen, dtype=torch.float64) * keep
        w_cls = torch.randn(out.probs.shape, generator=gen, dtype=torch.float64) * keep[:, None]
        ((out.occupancy * w_occ).sum() + (out.probs * w_cls).sum()).backward()
        grads[backend] = {k: v.grad for k, v in s.tensors().items()}
    for name, ref in grads["torch"].items():
        scale = ref.abs().max().item()
        assert scale > 0, f"no gradient reached {name}"
        err = (grads["taichi"][name] - ref).abs().max().item()
        assert err <= 1e-9 * scale, f"{name}: max gradient difference {err:.3g} (scale {scale:.3g})"


def test_backend_functions_share_signature_and_return(backend):
    """One function per backend: the same arguments, the same (log_free, weight, occupancy,
    index, sem): class distributions only at the voxels with evidence."""
    fn = backend_function(backend)
    positional = lambda f: [n for n, p in inspect.signature(f).parameters.items()  # noqa: E731
                            if p.kind is p.POSITIONAL_OR_KEYWORD]
    assert positional(fn) == positional(reference.mixture)
    sq = scene(P=6)
    rot = world_to_local(sq.quats)
    plan = plan_support(sq.means, rot, sq.scales, sq.eps1, SMALL, DEFAULT_THRESHOLD, eps2=sq.eps2)
    args = (sq.means, rot, sq.scales.log(), sq.eps1, sq.eps2, sq.opacity)
    log_free, weight, occ, index, sem = fn(*args, sq.semantics, plan)
    N = SMALL.num_voxels
    assert log_free.shape == weight.shape == occ.shape == (2, N)
    assert occ.max() > 0.5
    torch.testing.assert_close(occ, -torch.expm1(log_free))
    listed = weight.reshape(-1) > SEM_EPS
    assert 0 < int(listed.sum()) < 2 * N, "some voxels but not all should carry evidence"
    assert torch.equal(index, torch.nonzero(listed).reshape(-1))
    assert sem.shape == (index.numel(), 18 - 1)
    torch.testing.assert_close(sem.sum(1), torch.ones(index.numel(), dtype=torch.float64))
    out = superquadric_mixture(sq, SMALL, backend=backend)
    assert torch.equal(out.sem_index, index) and torch.equal(out.sem, sem)
    torch.testing.assert_close(out.probs.sum(1), torch.ones(2, *SMALL.shape, dtype=torch.float64))
    assert fn(*args, None, plan)[3] is None and fn(*args, None, plan)[4] is None


def test_listed_and_dense_outputs_agree(backend):
    """probs_at / prob_of / labels / select of the listed-voxel form equal the dense layout."""
    from quadtk.ops import MixtureOutput

    out = superquadric_mixture(scene(P=6), SMALL, backend=backend)
    dense = MixtureOutput(out.occupancy, out.probs.detach().clone(), out.log_free, out.weight)
    N = SMALL.num_voxels
    flat = torch.randperm(2 * N, generator=torch.Generator().manual_seed(0))[:500]
    flat = torch.cat([flat, out.sem_index[:50]])
    torch.testing.assert_close(out.probs_at(flat), dense.probs_at(flat))
    cls = torch.randint(0, 18, flat.shape, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(out.prob_of(flat, cls), dense.prob_of(flat, cls))
    assert torch.equal(out.labels(), dense.labels())
    for b in range(2):
        torch.testing.assert_close(out.select(b).probs, dense.select(b).probs)
    # a voxel with occupancy but (almost) no evidence is uniform: class 0 wins only above C / (C + 1)
    lone = MixtureOutput(torch.tensor([[0.99, 0.5]]), None, torch.log1p(-torch.tensor([[0.99, 0.5]])),
                         torch.zeros(1, 2), sem_index=torch.zeros(0, dtype=torch.long), sem=torch.zeros(0, 17))
    assert lone.labels().tolist() == [[0, 17]]
    assert torch.equal(lone.labels(), lone.probs.argmax(1))
    # nothing listed at all (every primitive outside the grid): uniform everywhere, losses work
    flat = torch.tensor([0, 1])
    torch.testing.assert_close(lone.probs_at(flat), lone.probs.reshape(18, 2))
    torch.testing.assert_close(lone.prob_of(flat, torch.tensor([3, 17])), torch.tensor([0.99 / 17, 0.5]))
    from quadtk.losses import fit_loss, head_loss

    labels = torch.tensor([[4, 17]])
    assert torch.isfinite(head_loss(lone, labels)) and torch.isfinite(fit_loss(lone, labels))


def _faint_scene(dtype):
    """A batch of two with three primitives of opacity 1e-12 (voxels reached with weight <=
    SEM_EPS: touched, with the uniform distribution) and one outside the grid."""
    sq = scene(dtype, P=10)
    opacity = sq.opacity.clone()
    opacity[:, :3] = 1e-12
    means = sq.means.clone()
    means[1, 9] = torch.tensor([40.0, 0.0, 0.0], dtype=dtype)
    return sq.replace(opacity=opacity, means=means)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compact_output_equals_dense(backend, dtype):
    """``compact=True``: the touched voxels' values only, every method and gradient as dense."""
    sq = _faint_scene(dtype)
    outs, grads = {}, {}
    for compact in (False, True):
        s = requires_grad(sq)
        out = superquadric_mixture(s, SMALL, backend=backend, compact=compact)
        gen = torch.Generator().manual_seed(2)
        # cotangents on part of the voxels only: rows with a gradient of both kinds, of one, of none
        w_occ = torch.randn(out.occupancy.shape, generator=gen, dtype=dtype)
        w_occ = w_occ * (torch.rand(w_occ.shape, generator=gen) < 0.6)
        w_cls = torch.randn(out.probs.shape, generator=gen, dtype=dtype)
        w_cls = w_cls * (torch.rand(w_occ.shape, generator=gen) < 0.6)[:, None]
        ((out.log_free * w_occ).sum() + (out.weight * w_occ).sum() + (out.probs * w_cls).sum()).backward()
        outs[compact], grads[compact] = out, {k: v.grad for k, v in s.tensors().items()}
    dense, comp = outs[False], outs[True]
    assert comp.is_compact and not dense.is_compact and comp.shape == dense.shape == (2, *SMALL.shape)
    index, lf, wt, occ, slot = comp.touched()
    assert torch.equal(index, comp.sem_index)
    d_index, d_lf, d_wt, d_occ, d_slot = dense.touched()
    assert torch.equal(index, d_index) and torch.equal(slot, d_slot)
    assert torch.equal(lf, d_lf) and torch.equal(wt, d_wt) and torch.equal(occ, d_occ)
    # some touched voxels have no class distribution of their own (weight <= SEM_EPS)
    faint = comp._rows[1] <= SEM_EPS
    assert faint.any() and (comp._rows[0][faint] < 0).any()
    assert index.numel() > dense.sem_index.numel() == int((~faint).sum())
    torch.testing.assert_close(comp.sem[faint], torch.full((int(faint.sum()), 17), 1 / 17, dtype=dtype))
    for name in ("occupancy", "log_free", "weight", "probs"):
        assert torch.equal(getattr(comp, name), getattr(dense, name)), name
    assert torch.equal(comp.labels(), dense.labels())
    N = SMALL.num_voxels
    flat = torch.randperm(2 * N, generator=torch.Generator().manual_seed(0))[:500]
    flat = torch.cat([flat, index[:50], index[faint][:20]])
    cls = torch.randint(0, 18, flat.shape, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(comp.probs_at(flat), dense.probs_at(flat), atol=0, rtol=0)
    torch.testing.assert_close(comp.prob_of(flat, cls), dense.prob_of(flat, cls), atol=0, rtol=0)
    torch.testing.assert_close(comp.class_rows(flat), dense.class_rows(flat), atol=0, rtol=0)
    torch.testing.assert_close(comp.occupancy_at(flat), dense.occupancy_at(flat), atol=0, rtol=0)
    for b in range(2):
        one = comp.select(b)
        assert one.is_compact
        assert torch.equal(one.probs, dense.select(b).probs) and torch.equal(one.labels(), dense.select(b).labels())
    for name, ref in grads[False].items():
        torch.testing.assert_close(grads[True][name], ref, **TOL[dtype], msg=name)


def test_compact_output_without_primitives_or_semantics(backend):
    empty = superquadric_mixture(Superquadrics.empty(batch_size=2, dtype=torch.float64), SMALL, backend=backend,
                                 compact=True)
    assert empty.sem_index.numel() == 0 and empty.occupancy.abs().max() == 0
    assert int(empty.labels().min()) == 17
    torch.testing.assert_close(empty.probs[:, 17], torch.ones(2, *SMALL.shape, dtype=torch.float64))
    sq = scene(P=6)
    occ_only = superquadric_mixture(sq, SMALL, backend=backend, semantics=False, compact=True)
    full = superquadric_mixture(sq, SMALL, backend=backend)
    assert occ_only.sem is None and occ_only.probs is None
    torch.testing.assert_close(occ_only.occupancy, full.occupancy)
    torch.testing.assert_close(occ_only.weight, full.weight)


def test_semantics_off_matches(backend):
    sq = scene()
    full = superquadric_mixture(sq, SMALL, backend=backend)
    occ_only = superquadric_mixture(sq, SMALL, backend=backend, semantics=False)
    assert occ_only.probs is None
    torch.testing.assert_close(occ_only.occupancy, full.occupancy)
    torch.testing.assert_close(occ_only.weight, full.weight)


def test_batch_equals_scenes_one_by_one(backend):
    sq = scene(B=3)
    batched = superquadric_mixture(sq, SMALL, backend=backend)
    for b in range(3):
        one = superquadric_mixture(sq.map(lambda t: t[b : b + 1]), SMALL, backend=backend)
        torch.testing.assert_close(one.probs[0], batched.probs[b])


@pytest.mark.parametrize("backend", ["torch", "taichi"])
def test_gradcheck_float64(backend):
    grid = GridSpec((-1.0, -1.0, -0.75), 0.25, (8, 8, 6))
    gen = torch.Generator().manual_seed(7)
    P = 3
    means = (torch.rand(P, 3, generator=gen, dtype=torch.float64) - 0.5) * 0.8
    raw = [
        means[None],
        (0.3 + 0.4 * torch.rand(1, P, 3, generator=gen, dtype=torch.float64)),
        torch.randn(1, P, 4, generator=gen, dtype=torch.float64),
        0.4 + 1.2 * torch.rand(1, P, generator=gen, dtype=torch.float64),
        0.4 + 1.2 * torch.rand(1, P, generator=gen, dtype=torch.float64),
        0.3 + 0.6 * torch.rand(1, P, generator=gen, dtype=torch.float64),
        torch.softmax(torch.randn(1, P, 5, generator=gen, dtype=torch.float64), -1),
    ]
    raw = [t.requires_grad_(True) for t in raw]

    # the class channels projected on fixed random weights: every channel's gradient still counts
    # (a cancellation would need these weights exactly), at a third of the backward passes
    mix = torch.rand(6, generator=gen, dtype=torch.float64) + 0.5

    def f(m, s, q, e1, e2, a, c):
        out = superquadric_mixture(Superquadrics(m, s, q, e1, e2, a, c), grid, backend=backend, check=False)
        return out.occupancy, torch.einsum("bc...,c->b...", out.probs, mix)

    assert torch.autograd.gradcheck(f, raw, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_single_primitive_matches_formula(backend):
    """An axis-aligned ellipsoid (eps = 1) is an unnormalised Gaussian: q = exp(-|t/s|^2 / 2)."""
    grid = GridSpec((-2.0, -2.0, -2.0), 0.5, (8, 8, 8))
    sq = Superquadrics.create([[0.25, 0.25, 0.25]], [[1.0, 0.5, 0.75]], semantics=[4], dtype=torch.float64)
    out = superquadric_mixture(sq, grid, backend=backend, threshold=0.0)
    c = grid.centers(dtype=torch.float64) - torch.tensor([0.25, 0.25, 0.25], dtype=torch.float64)
    q = torch.exp(-0.5 * ((c / torch.tensor([1.0, 0.5, 0.75], dtype=torch.float64)) ** 2).sum(-1))
    expect = torch.clamp(q, max=1 - 1e-4)
    torch.testing.assert_close(out.occupancy[0], expect, atol=1e-12, rtol=1e-9)
    # one class: every occupied voxel votes car, empty gets the rest
    torch.testing.assert_close(out.probs[0, 4], expect, atol=1e-12, rtol=1e-9)
    torch.testing.assert_close(out.probs[0, 17], 1 - expect, atol=1e-12, rtol=1e-9)
    assert int(out.labels()[0, 4, 4, 4]) == 4


def _finite_everywhere(sq, grid, backend):
    sq = requires_grad(sq)
    out = superquadric_mixture(sq, grid, backend=backend)
    for name in ("occupancy", "probs", "log_free", "weight"):
        assert torch.isfinite(getattr(out, name)).all(), f"{name} not finite"
    (out.probs.square().sum() + out.log_free.sum() * 1e-3).backward()
    for name, t in sq.tensors().items():
        assert torch.isfinite(t.grad).all(), f"gradient of {name} not finite"
    return out, sq


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("eps1,eps2", [(0.1, 0.1), (0.1, 2.0), (2.0, 0.1), (2.0, 2.0), (1.0, 1.0)])
def test_exponent_bounds_and_axis_planes_are_finite(backend, dtype, eps1, eps2):
    """Voxel centres on the local axis planes and at the centre itself (t = 0 components)."""
    grid = GridSpec((-2.0, -2.0, -2.0), 0.5, (8, 8, 8))
    centre = [[0.25, 0.25, 0.25], [-0.75, 0.25, -0.25]]  # voxel centres
    sq = Superquadrics.create(centre, [[1.0, 0.7, 0.5], [0.4, 0.4, 0.9]], eps1=eps1, eps2=eps2,
                              opacity=0.7, semantics=[3, 9], dtype=dtype)
    out, sq = _finite_everywhere(sq, grid, backend)
    assert out.occupancy[0, 4, 4, 4] > 0.99
    assert sq.means.grad.abs().sum() > 0


def test_both_xy_terms_vanish_with_eps2_below_eps1(backend):
    """The reference's NaN case: t_x = t_y = 0 (voxel on the local z axis) with eps2 < eps1."""
    grid = GridSpec((-1.0, -1.0, -2.0), 0.5, (4, 4, 8))
    sq = Superquadrics.create([[0.25, 0.25, 0.25]], [[0.5, 0.5, 1.5]], eps1=1.8, eps2=0.2, dtype=torch.float64)
    out, _ = _finite_everywhere(sq, grid, backend)
    assert out.occupancy[0, 2, 2].min() > 0  # the whole z column through the centre is touched


@pytest.mark.parametrize("scale", [0.01, 60.0])
def test_tiny_and_huge_primitives(backend, scale):
    sq = Superquadrics.create([[0.1, -0.3, 0.2]], [[scale, scale, scale]], eps1=0.5, eps2=1.5,
                              dtype=torch.float64)
    out, _ = _finite_everywhere(sq, SMALL, backend)
    if scale > 1:
        assert out.occupancy.min() > 0.5  # the grid lies deep inside
    else:
        assert out.occupancy.max() < 0.5  # smaller than a voxel: it misses every centre


def test_no_primitives(backend):
    sq = Superquadrics.empty(batch_size=2, dtype=torch.float64)
    out = superquadric_mixture(sq, SMALL, backend=backend)
    assert out.occupancy.abs().max() == 0
    torch.testing.assert_close(out.probs[:, :17].sum(1), torch.zeros(2, *SMALL.shape, dtype=torch.float64))
    torch.testing.assert_close(out.probs[:, 17], torch.ones(2, *SMALL.shape, dtype=torch.float64))


def test_no_voxel_inside_any_primitive(backend):
    sq = Superquadrics.create([[40.0, 40.0, 40.0], [0.0, 0.0, 30.0]], [[1.0, 1.0, 1.0]] * 2, dtype=torch.float64)
    out, sq = _finite_everywhere(sq, SMALL, backend)
    assert out.occupancy.max() == 0
    assert sq.means.grad.abs().max() == 0
    torch.testing.assert_close(out.probs[:, :17].sum(1).mean(), torch.tensor(0.0, dtype=torch.float64))


def test_uniform_semantics_where_no_evidence(backend):
    """Where occupancy is zero the class distribution falls back to uniform, times p_occ = 0."""
    sq = Superquadrics.create([[0.0, 0.0, 0.0]], [[0.5, 0.5, 0.5]], semantics=[7], dtype=torch.float64)
    out = superquadric_mixture(sq, SMALL, backend=backend)
    assert out.probs[0, 7].max() > 0.9
    far = out.probs[0, :, 0, 0, 0]
    assert far[17] == 1 and far[:17].abs().max() == 0


def test_bad_input_is_named():
    sq = scene(B=1, P=4)
    with pytest.raises(ValueError, match="scales must have shape"):
        superquadric_mixture(sq.replace(scales=sq.scales[..., :2]), SMALL)
    with pytest.raises(ValueError, match="means contains NaN"):
        superquadric_mixture(sq.replace(means=sq.means.clone().index_fill_(1, torch.tensor([0]), math.nan)), SMALL)
    with pytest.raises(ValueError, match="eps1 has dtype"):
        superquadric_mixture(sq.replace(eps1=sq.eps1.float()), SMALL)
    with pytest.raises(ValueError, match="opacity is on"):
        superquadric_mixture(sq.replace(opacity=sq.opacity.to("meta")), SMALL)
    with pytest.raises(ValueError, match="scales must be positive"):
        superquadric_mixture(sq.replace(scales=-sq.scales), SMALL)
    with pytest.raises(ValueError, match="semantics must have shape"):
        superquadric_mixture(sq.replace(semantics=sq.semantics[0]), SMALL)
    with pytest.raises(ValueError, match="grid must be a GridSpec"):
        superquadric_mixture(sq, (200, 200, 16))
    with pytest.raises(ValueError, match="threshold"):
        superquadric_mixture(sq, SMALL, threshold=0.7)
    with pytest.raises(ValueError, match="backend"):
        superquadric_mixture(sq, SMALL, backend="cuda")
    with pytest.raises(ValueError, match="float32 or float64"):
        superquadric_mixture(sq.map(lambda t: t.half()), SMALL)


def test_launch_shapes_tiles_and_work_items_follow_the_taichi_architecture(monkeypatch):
    """Where Taichi runs decides the launch shape, not the tensors' device: kernels for CUDA
    launch 128 threads per block; here they run (on the CPU) as if Taichi were on CUDA and the
    tensors on the host, class buffer bounded by the hulls, and agree with the twin."""
    from quadtk.ops import kernels, runtime, taichi_backend

    assert kernels.launch_shape("cpu") == (16, 2)
    assert kernels.launch_shape("cuda") == (128, 128)
    with pytest.raises(ValueError, match="no launch shape for 'metal'"):
        kernels.launch_shape("metal")
    sq = scene(torch.float64, scale_range=(0.2, 0.6))  # hulls that leave part of the grid free
    ref, g_ref = run(sq, "torch")
    built = []
    real_build = taichi_backend.build
    monkeypatch.setattr(taichi_backend, "build", lambda *a: built.append(a[2:]) or real_build(*a))
    run(sq, "taichi")
    assert set(built) == {(16, 2)} and runtime.initialized_arch() == "cpu"
    built.clear()
    items = []
    real_items = taichi_backend.work_items
    monkeypatch.setattr(taichi_backend, "work_items", lambda r, target: items.append(target) or real_items(r, target))
    rows = []
    real_rows = taichi_backend.class_rows
    monkeypatch.setattr(taichi_backend, "class_rows", lambda *a: rows.append(real_rows(*a)) or rows[-1])
    monkeypatch.setattr(runtime, "initialized_arch", lambda: "cuda")
    out, g = run(sq, "taichi")
    assert set(built) == {(128, 128)} and items == [taichi_backend.ITEM_VOXELS["cuda"]]
    assert out.sem_index.numel() <= rows[0] < 2 * SMALL.num_voxels  # bounded, and room enough
    torch.testing.assert_close(out.probs, ref.probs, **TOL[torch.float64])
    for name in g_ref:
        assert (g[name] - g_ref[name]).abs().max() <= 1e-9 * g_ref[name].abs().max(), name


def test_covered_voxels_count_the_union_of_the_hulls():
    from quadtk.ops.support import covered_voxels

    sq = scene(P=12)
    plan = plan_support(sq.means, world_to_local(sq.quats), sq.scales, sq.eps1, SMALL, DEFAULT_THRESHOLD)
    r = plan.ranges.clone()
    r[0, 3] = torch.tensor([5, 2, 0, 31, 0, 15], dtype=torch.int32)  # an empty hull counts nothing
    plan = dataclasses.replace(plan, ranges=r)
    mask = torch.zeros(2, *SMALL.shape, dtype=torch.bool)
    for b in range(2):
        for x0, x1, y0, y1, z0, z1 in r[b].tolist():
            mask[b, x0:x1 + 1, y0:y1 + 1, z0:z1 + 1] = True
    assert covered_voxels(plan) == int(mask.sum()) > 0


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs an NVIDIA GPU")
@pytest.mark.parametrize("shape", ["superquadric", "gaussian"])
def test_cuda_kernels_match_the_twin(shape):
    """Taichi's CUDA kernels against the twin on CUDA and on the CPU, values and gradients.
    Taichi keeps one architecture per process, so the CUDA run happens in a fresh one."""
    import subprocess
    import sys

    code = f"""
import torch, quadtk
from quadtk.ops import runtime
from tests.test_mixture import scene, SMALL, run
sq = scene(torch.float32)
if {shape!r} == "gaussian":
    sq = sq.replace(eps1=torch.ones_like(sq.eps1), eps2=torch.ones_like(sq.eps2))
ref, g_ref = run(sq, "torch")
twin, g_twin = run(sq.to("cuda"), "torch")
out, g = run(sq.to("cuda"), "taichi")
assert runtime.initialized_arch() == "cuda" and out.occupancy.device.type == "cuda"
for other, g_other in ((ref, g_ref), (twin, g_twin)):
    torch.testing.assert_close(out.probs.cpu(), other.probs.cpu(), atol=3e-5, rtol=1e-4)
    for k in g_other:
        scale = max(g_other[k].abs().max().item(), 1.0)
        assert (g[k].cpu() - g_other[k].cpu()).abs().max() <= 2e-5 * scale, k
print("ok")
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(__import__("pathlib").Path(__file__).parents[1]))
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]


def test_tensors_on_another_gpu_than_taichis_are_refused(monkeypatch):
    """Taichi's CUDA backend runs on the first visible GPU; a tensor on cuda:1 is named, not
    handed to kernels running on another device."""
    from types import SimpleNamespace

    from quadtk.ops import runtime, taichi_backend

    monkeypatch.setattr(runtime, "ensure", lambda device_type: None)
    monkeypatch.setattr(runtime, "initialized_arch", lambda: "cuda")
    on_gpu1 = SimpleNamespace(dtype=torch.float32, device=torch.device("cuda", 1))
    with pytest.raises(ValueError, match=r"first visible GPU \(cuda:0\) but the tensors are on cuda:1; .*CUDA_VISIBLE"):
        taichi_backend.mixture(on_gpu1, None, None, None, None, None, None, None)
