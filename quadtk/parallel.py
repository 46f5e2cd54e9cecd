"""This process's share of a dataset: shard ``i/n``, by default from torchrun's ``RANK`` / ``WORLD_SIZE``.

Used by dataset fitting (``quadtk fit FOLDER --shard i/n``) and by training: process ``i`` of
``n`` takes items ``i, i + n, i + 2n, ...``.
"""

from __future__ import annotations

import os


def parse_shard(text: str | None = None) -> tuple[int, int]:
    """``"i/n"`` → ``(i, n)`` with ``0 <= i < n``.

    Without ``text`` the shard comes from torchrun's environment, ``(RANK, WORLD_SIZE)``, or is
    ``(0, 1)`` (everything) outside torchrun. Raises ``ValueError`` (one line) for anything else.
    """
    if text is None:
        rank, world = os.environ.get("RANK", "0"), os.environ.get("WORLD_SIZE", "1")
        try:
            i, n = int(rank), int(world)
        except ValueError:
            raise ValueError(f"RANK and WORLD_SIZE must be integers, got {rank!r} and {world!r}") from None
        source = f"RANK={rank} WORLD_SIZE={world}"
    else:
        try:
            i, n = (int(v) for v in text.split("/"))
        except ValueError:
            raise ValueError(f"shard must look like i/n (e.g. 0/4), got {text!r}") from None
        source = repr(text)
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard i/n needs 0 <= i < n, got {source}")
    return i, n
