"""Atomic file writes: everything quadtk writes goes to a temporary sibling, then is renamed."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from .errors import OutputExistsError


@contextlib.contextmanager
def atomic_path(path, overwrite: bool = False):
    """Yield a temporary path next to ``path`` (same suffix); on success move it onto ``path``.

    The file is flushed to disk before the rename, keeps the mode of the file it replaces, and
    is removed on any error, so ``path`` is either untouched or complete.

    Raises:
        OutputExistsError: ``path`` exists (before or after writing) and ``overwrite`` is false.
        FileNotFoundError: the folder of ``path`` does not exist.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"folder {folder} does not exist")
    mode = (path.stat().st_mode & 0o777) if path.exists() else 0o644
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        if not overwrite and path.exists():  # appeared while we were writing
            raise OutputExistsError(path)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
