"""One-line error messages: the readers quote the exceptions they catch with :func:`one_line`;
every writer refuses an existing output with :class:`OutputExistsError`."""

from __future__ import annotations

from pathlib import Path


class OutputExistsError(FileExistsError):
    """An output ``path`` exists and the caller did not allow replacing it (``overwrite``)."""

    def __init__(self, path):
        self.path = Path(path)
        super().__init__(f"{path} exists (use overwrite=True to replace it)")


def one_line(e: BaseException) -> str:
    """``"TypeName: message"`` of ``e`` with its whitespace (newlines too) collapsed; the type
    name alone when the message is empty."""
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
