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
