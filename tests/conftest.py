"""Shared test settings: two threads, Taichi on the CPU with IEEE math, helpers for both backends."""

import os

os.environ.setdefault("QUADTK_THREADS", "2")
os.environ.setdefault("QUADTK_FAST_MATH", "0")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(int(os.environ["QUADTK_THREADS"]))

BACKENDS = ["torch", "taichi"]


@pytest.fixture(params=BACKENDS)
def backend(request):
    """Every test that takes ``backend`` runs once per implementation of the mixture op."""
    return request.param


def requires_grad(sq):
    return sq.map(lambda t: t.detach().clone().requires_grad_(True))
