"""Sparse 3D convolution over primitive centres: pooling, the PyTorch implementation against a
dense convolution, and against spconv on CUDA."""

import pytest
import torch

from quadtk import GridSpec
from quadtk.model.sparse_conv import SparseConv3d, cell_indices, pool_cells, spconv_available, submanifold_conv3d

GRID = GridSpec((-8.0, -8.0, -2.0), 0.5, (32, 32, 8))


def _random(B, P, C, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(GRID.origin), torch.tensor(GRID.upper)
    return lo + (hi - lo) * torch.rand(B, P, 3, generator=g), torch.randn(B, P, C, generator=g)


def _dense_reference(conv: SparseConv3d, means, feats):
    """The same convolution computed densely with conv3d on a zero-filled grid of cells."""
    cells, dims = cell_indices(means, conv.grid, conv.cell)
    coords, pooled, owner = pool_cells(cells, feats)
    B, C = means.shape[0], feats.shape[-1]
    dense = torch.zeros(B, C, *dims, dtype=feats.dtype)
    dense[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = pooled
    y = torch.nn.functional.conv3d(dense, conv.weight.permute(0, 4, 1, 2, 3), conv.bias, padding=conv.kernel // 2)
    return y[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]][owner].reshape(B, means.shape[1], -1)


@pytest.mark.parametrize("kernel,cell", [(5, 1.0), (3, 2.0)])
def test_torch_implementation_equals_dense_convolution(kernel, cell):
    means, feats = _random(2, 300, 12)
    conv = SparseConv3d(12, kernel, cell, GRID, impl="torch").double()
    got = conv(means.double(), feats.double())
    torch.testing.assert_close(got, _dense_reference(conv, means.double(), feats.double()), rtol=1e-10, atol=1e-10)


def test_primitives_in_one_cell_are_pooled_not_dropped():
    means = torch.tensor([[[0.1, 0.1, 0.1], [0.2, 0.3, 0.4], [5.0, 5.0, 0.5]]])  # first two share a 1 m cell
    feats = torch.tensor([[[1.0, 0.0], [3.0, 2.0], [7.0, 7.0]]])
    cells, _ = cell_indices(means, GRID, 1.0)
    coords, pooled, owner = pool_cells(cells, feats)
    assert coords.shape[0] == 2 and owner[0] == owner[1] != owner[2]
    torch.testing.assert_close(pooled[owner[0]], torch.tensor([2.0, 1.0]))
    conv = SparseConv3d(2, 3, 1.0, GRID, impl="torch")
    out = conv(means, feats)
    torch.testing.assert_close(out[0, 0], out[0, 1])  # both get their cell's output


def test_scenes_of_a_batch_do_not_mix():
    means, feats = _random(2, 200, 8, seed=3)
    conv = SparseConv3d(8, 5, 1.0, GRID, impl="torch")
    both = conv(means, feats)
    for b in range(2):
        torch.testing.assert_close(both[b : b + 1], conv(means[b : b + 1], feats[b : b + 1]), rtol=1e-5, atol=1e-6)


def test_gradcheck_features_and_weights():
    means, feats = _random(1, 40, 3)
    conv = SparseConv3d(3, 3, 1.0, GRID, impl="torch").double()
    cells, dims = cell_indices(means, GRID, 1.0)
    coords, _, _ = pool_cells(cells, feats)
    x = torch.randn(coords.shape[0], 3, dtype=torch.float64, requires_grad=True)
    w = conv.weight.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, w: submanifold_conv3d(coords, x, w, None, dims), (x, w))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available() or not spconv_available(), reason="needs CUDA and spconv")
def test_torch_implementation_equals_spconv_on_cuda():
    means, feats = _random(2, 1600, 32)
    a = SparseConv3d(32, 5, 1.0, GRID, impl="torch").cuda()
    b = SparseConv3d(32, 5, 1.0, GRID, impl="spconv").cuda()
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(a(means.cuda(), feats.cuda()), b(means.cuda(), feats.cuda()), rtol=1e-4, atol=1e-4)


def test_spconv_request_without_spconv_is_a_clear_error(monkeypatch):
    import quadtk.model.sparse_conv as sc

    monkeypatch.setattr(sc, "spconv_available", lambda: False)
    with pytest.raises(ValueError, match="spconv is not installed"):
        sc.SparseConv3d(4, 3, 1.0, GRID, impl="spconv")


def test_auto_uses_spconv_only_for_cuda_tensors(monkeypatch):
    import quadtk.model.sparse_conv as sc

    monkeypatch.setattr(sc, "spconv_available", lambda: True)
    conv = sc.SparseConv3d(4, 3, 1.0, GRID, impl="auto")
    assert not conv.uses_spconv(torch.device("cpu")) and conv.uses_spconv(torch.device("cuda"))
    assert not sc.SparseConv3d(4, 3, 1.0, GRID, impl="torch").uses_spconv(torch.device("cuda"))
