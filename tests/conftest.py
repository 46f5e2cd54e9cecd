"""Shared test settings: two threads (shared between pytest-xdist workers), Taichi on the CPU with IEEE math, freed
memory reused as in the ``quadtk`` command, helpers for both backends,
the offscreen renderer's availability, one small synthetic dataset for the readers' tests, and the
``quadtk`` command of this checkout as ``quadtk_cli``."""

import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("QUADTK_THREADS", "2")
# under pytest-xdist (``make test`` runs two workers) the workers share the threads: one each of two
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _workers > 1:
    os.environ["QUADTK_THREADS"] = str(max(1, int(os.environ["QUADTK_THREADS"]) // _workers))
os.environ.setdefault("QUADTK_FAST_MATH", "0")

import pytest  # noqa: E402
import torch  # noqa: E402

from quadtk.data.synth import SynthConfig, generate_dataset  # noqa: E402
from quadtk.memory import reuse_freed_memory  # noqa: E402

torch.set_num_threads(int(os.environ["QUADTK_THREADS"]))
reuse_freed_memory()  # as every quadtk command does


def _import_cli_of_this_checkout() -> None:
    """Import ``cli/`` as ``quadtk_cli``, the name it installs under (pyproject.toml), so that the
    tests run this checkout's commands whatever quadtk install the interpreter has."""
    folder = Path(__file__).resolve().parents[1] / "cli"
    spec = importlib.util.spec_from_file_location("quadtk_cli", folder / "__init__.py",
                                                  submodule_search_locations=[str(folder)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["quadtk_cli"] = module
    spec.loader.exec_module(module)


_import_cli_of_this_checkout()

BACKENDS = ["torch", "taichi"]
#: The synthetic dataset of ``synth_root``: two frames of tiny images.
SYNTH = SynthConfig(scenes=2, resolution=(48, 84))


@pytest.fixture(autouse=True)
def taichi_starts_on_the_cpu(monkeypatch):
    """Taichi starts on the CPU in the test process, whatever device an earlier test chose."""
    from quadtk.ops import runtime

    monkeypatch.setattr(runtime, "_preferred", "cpu")


@pytest.fixture(scope="session")
def renderer():
    """Skips a test when Open3D's offscreen renderer cannot run here (the reason is in the skip)."""
    from quadtk.export.render import renderer_available

    why = renderer_available()
    if why is not None:
        pytest.skip(f"offscreen renderer unavailable: {why}")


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
