"""Process settings (quadtk.ops.runtime): the thread count of torch and Taichi."""

import pytest
import torch

from quadtk.ops import runtime


@pytest.fixture
def restore_threads(monkeypatch):
    """torch's thread count and the count Taichi will start with are put back afterwards."""
    before = torch.get_num_threads()
    monkeypatch.setattr(runtime._settings, "threads", runtime._settings.threads)
    yield
    torch.set_num_threads(before)


def test_set_threads(monkeypatch, restore_threads):
    monkeypatch.setenv("QUADTK_THREADS", "1")
    assert runtime.set_threads() == 1 and torch.get_num_threads() == 1
    assert runtime.set_threads(0) == runtime.all_cores() == torch.get_num_threads()  # 0 = all cores
    monkeypatch.setenv("QUADTK_THREADS", "0")
    assert runtime.default_threads() == runtime.all_cores()
    monkeypatch.delenv("QUADTK_THREADS")
    assert runtime.default_threads() == runtime.all_cores()
    assert runtime.set_threads(1) == 1 and torch.get_num_threads() == 1


def test_bad_thread_counts(monkeypatch, restore_threads):
    with pytest.raises(ValueError, match=r"threads must be >= 0 \(0 = all cores\), got -1"):
        runtime.set_threads(-1)
    for bad in ("two", "-3"):
        monkeypatch.setenv("QUADTK_THREADS", bad)
        with pytest.raises(ValueError, match="QUADTK_THREADS must be a whole number >= 0"):
            runtime.set_threads()


def test_a_process_that_ray_casts_then_trains_with_tensors_for_the_other_architecture():
    """The ray caster starts Taichi on the CPU; a training step whose kernels then ask for
    another architecture (as CUDA tensors would) runs — Taichi copies arrays across — with a
    warning; and the ray caster's host arrays are accepted by a Taichi started on CUDA."""
    import subprocess
    import sys
    from pathlib import Path

    code = """
import warnings
import numpy as np
import torch
from quadtk.data.cameras import nuscenes_rig
from quadtk.data.raycast import raycast
from quadtk.model import QuadricFormer
from quadtk.ops import runtime
from tests.test_model_quadricformer import GRID, micro, random_labels, rig_inputs

labels = np.full(GRID.shape, 17, dtype=np.uint8)
labels[20:26, 10:14, 4:7] = 4
first = raycast(labels, GRID, nuscenes_rig(16, 32)).classes
assert runtime.initialized_arch() == "cpu"
real = runtime.ensure
runtime.ensure = lambda device_type: real("cuda")  # every kernel call asks for CUDA
torch.manual_seed(0)
model = QuadricFormer(micro())
opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
images, l2i = rig_inputs(1)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    for _ in range(2):
        loss = model.loss(model(images, l2i), random_labels(1))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
assert torch.isfinite(loss) and any("copied to the host" in str(w.message) for w in caught)
runtime.ensure = real
runtime._arch = "cuda"  # as if Taichi had started on CUDA: the ray caster's host arrays are accepted
assert np.array_equal(raycast(labels, GRID, nuscenes_rig(16, 32)).classes, first)
print("ok")
"""
    root = Path(__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(root), timeout=600)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]


def test_prefer_names_an_architecture():
    with pytest.raises(ValueError, match="Taichi runs on cpu or cuda, not 'mps'"):
        runtime.prefer("mps")
