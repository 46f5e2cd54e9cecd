"""This process's place under torchrun (quadtk.parallel): its ranks, its share, its GPU."""

import pytest
import torch

from quadtk.ops import runtime
from quadtk.parallel import Ranks, parse_shard, ranks, select_device


def test_shard_from_text_and_from_torchrun(monkeypatch):
    assert parse_shard("0/1") == (0, 1) and parse_shard("3/4") == (3, 4)
    monkeypatch.delenv("RANK", raising=False)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert parse_shard() == (0, 1)
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("WORLD_SIZE", "8")
    assert parse_shard() == (2, 8) and parse_shard("1/2") == (1, 2)  # given text wins


@pytest.mark.parametrize("text, env, message", [
    ("2", {}, "shard must look like i/n"),
    ("a/b", {}, "shard must look like i/n"),
    ("3/2", {}, "0 <= i < n"),
    ("0/0", {}, "0 <= i < n"),
    (None, {"RANK": "4", "WORLD_SIZE": "4"}, "0 <= i < n, got RANK=4 WORLD_SIZE=4"),
    (None, {"RANK": "x", "WORLD_SIZE": "4"}, "environment variable RANK must be an integer, got 'x'"),
])
def test_bad_shards_are_one_line_errors(monkeypatch, text, env, message):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ValueError, match=message) as e:
        parse_shard(text)
    assert "\n" not in str(e.value)


def test_ranks_come_from_torchrun_or_default_to_one_process():
    assert ranks({}) == Ranks(0, 1, 0)
    assert ranks({"RANK": "5", "WORLD_SIZE": "8", "LOCAL_RANK": "1"}) == Ranks(5, 8, 1)
    with pytest.raises(ValueError, match="environment variable LOCAL_RANK must be an integer, got ''"):
        ranks({"LOCAL_RANK": ""})


@pytest.fixture
def fake_gpus(monkeypatch):
    """``torch.cuda`` with 4 GPUs that records ``CUDA_VISIBLE_DEVICES`` when the driver starts
    (``is_available`` starts it) and never really starts CUDA."""
    seen = []

    def is_available():
        seen.append(env.get("CUDA_VISIBLE_DEVICES"))
        return True

    env = {}
    monkeypatch.setattr(torch.cuda, "is_available", is_available)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    return env, seen


def test_auto_is_resolved_after_the_rank_gpu_is_chosen(fake_gpus):
    env, seen = fake_gpus
    env.update({"WORLD_SIZE": "4", "LOCAL_RANK": "2", "RANK": "2"})
    assert select_device("auto", env) == "cuda"
    assert seen == ["2"]  # the driver started with this rank's GPU only
    assert env["CUDA_VISIBLE_DEVICES"] == "2"
    assert runtime._preferred == "cuda"  # Taichi will start there, whatever array comes first
    assert select_device("auto", env) == "cuda" and env["CUDA_VISIBLE_DEVICES"] == "2"  # once per process


def test_one_process_and_the_cpu_leave_the_gpus_alone(fake_gpus):
    env, seen = fake_gpus
    assert select_device("auto", env) == "cuda" and "CUDA_VISIBLE_DEVICES" not in env
    env.update({"WORLD_SIZE": "2", "LOCAL_RANK": "1"})
    assert select_device("cpu", env) == "cpu" and "CUDA_VISIBLE_DEVICES" not in env
    assert runtime._preferred == "cpu"


def test_auto_without_gpus_is_the_cpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)
    env = {"WORLD_SIZE": "2", "LOCAL_RANK": "1"}
    assert select_device("auto", env) == "cpu" and "CUDA_VISIBLE_DEVICES" not in env


def test_more_ranks_than_gpus_and_bad_devices_are_one_line_errors(fake_gpus):
    env, _ = fake_gpus
    env.update({"WORLD_SIZE": "8", "LOCAL_RANK": "1", "CUDA_VISIBLE_DEVICES": "3"})
    with pytest.raises(ValueError, match=r"LOCAL_RANK 1 but only 1 GPU\(s\) are visible \(3\)"):
        select_device("auto", env)
    with pytest.raises(ValueError, match="device must be one of auto, cpu, cuda, got 'gpu'"):
        select_device("gpu", {})
