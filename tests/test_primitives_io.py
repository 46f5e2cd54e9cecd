"""The primitives file (quadtk.io.primitives): round trips whatever the tensors share."""

import pytest
import torch

from quadtk import GridSpec, Superquadrics
from quadtk.io import load_primitives, save_primitives

GRID = GridSpec((-4.0, -4.0, -1.5), 0.25, (32, 32, 12))


def _assert_same(a: Superquadrics, b: Superquadrics) -> None:
    for name, t in a.tensors().items():
        torch.testing.assert_close(getattr(b, name), t.to(torch.float32), rtol=0, atol=0, msg=name)


def _base(P: int = 5) -> Superquadrics:
    gen = torch.Generator().manual_seed(0)
    return Superquadrics.create(torch.rand(P, 3, generator=gen) * 4 - 2, 0.3 + torch.rand(P, 3, generator=gen),
                                eps1=0.5, eps2=0.8, semantics=torch.randint(1, 17, (P,), generator=gen))


def test_round_trip_of_aliased_tensors(tmp_path):
    """One tensor for two attributes (a Gaussian's eps1 = eps2 = ones), as the fitter makes them."""
    sq = _base()
    ones = torch.ones_like(sq.eps1)
    sq = sq.replace(eps1=ones, eps2=ones)
    assert sq.eps1.data_ptr() == sq.eps2.data_ptr()
    back, grid, info = load_primitives(save_primitives(tmp_path / "p.safetensors", sq, GRID, shape="gaussian"))
    _assert_same(sq, back)
    assert grid == GRID and info["shape"] == "gaussian"


@pytest.mark.parametrize("kind", ["views", "expanded", "transposed", "float64"])
def test_round_trip_of_views_and_non_contiguous_tensors(tmp_path, kind):
    sq = _base()
    P = sq.num_primitives
    if kind == "views":  # every attribute a slice of one buffer, eps1 and eps2 contiguous rows of it
        buf = torch.cat([sq.means.reshape(-1), sq.scales.reshape(-1), sq.eps1.reshape(-1), sq.eps2.reshape(-1)])
        means, scales, e1, e2 = buf.split([3 * P, 3 * P, P, P])
        sq = sq.replace(means=means.view(1, P, 3), scales=scales.view(1, P, 3), eps1=e1.view(1, P),
                        eps2=e2.view(1, P))
    elif kind == "expanded":  # stride-0 tensors
        sq = sq.replace(opacity=torch.tensor(0.7).expand(1, P), eps1=torch.tensor([0.4]).expand(1, P),
                        scales=torch.tensor([1.0, 0.5, 0.25]).expand(1, P, 3))
    elif kind == "transposed":
        sq = sq.replace(means=sq.means[0].T.contiguous().T[None], semantics=sq.semantics[0].T.contiguous().T[None])
        assert not sq.means.is_contiguous()
    else:
        sq = sq.to(torch.float64)
    path = save_primitives(tmp_path / "p.safetensors", sq, GRID)
    back, _, _ = load_primitives(path)
    _assert_same(sq, back)
    assert all(t.is_contiguous() and t.dtype == torch.float32 for t in back.tensors().values())
