"""Shared test settings: two threads, Taichi on the CPU with IEEE math, helpers for both backends,
and one small synthetic dataset for the readers' tests."""

import os

os.environ.setdefault("QUADTK_THREADS", "2")
os.environ.setdefault("QUADTK_FAST_MATH", "0")

import pytest  # noqa: E402
import torch  # noqa: E402

from quadtk.data.synth import SynthConfig, generate_dataset  # noqa: E402

torch.set_num_threads(int(os.environ["QUADTK_THREADS"]))

BACKENDS = ["torch", "taichi"]
#: The synthetic dataset of ``synth_root``: two frames of tiny images.
SYNTH = SynthConfig(scenes=2, resolution=(48, 84))


@pytest.fixture(params=BACKENDS)
def backend(request):
    """Every test that takes ``backend`` runs once per implementation of the mixture op."""
    return request.param


def requires_grad(sq):
    return sq.map(lambda t: t.detach().clone().requires_grad_(True))


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    """A finished ``quadtk synth`` dataset (:data:`SYNTH`), written once per test session."""
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, SYNTH)
    return root
