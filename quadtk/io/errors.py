"""One-line error messages: the readers quote the exceptions they catch with :func:`one_line`."""

from __future__ import annotations


def one_line(e: BaseException) -> str:
    """``"TypeName: message"`` of ``e`` with its whitespace (newlines too) collapsed; the type
    name alone when the message is empty."""
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
