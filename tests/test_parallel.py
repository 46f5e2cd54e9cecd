"""This process's share of a dataset (quadtk.parallel)."""

import pytest

from quadtk.parallel import parse_shard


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
    (None, {"RANK": "x", "WORLD_SIZE": "4"}, "RANK and WORLD_SIZE must be integers"),
])
def test_bad_shards_are_one_line_errors(monkeypatch, text, env, message):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ValueError, match=message) as e:
        parse_shard(text)
    assert "\n" not in str(e.value)
