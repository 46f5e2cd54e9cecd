"""Shared bits of the command modules: the console and the one-line error exit."""

from __future__ import annotations

from typing import NoReturn

import typer
from rich.console import Console

console = Console(highlight=False)


def fail(message: str, code: int = 1) -> NoReturn:
    """Print ``error: <message>`` (first line only) on stderr and exit with ``code``."""
    line = str(message).strip().splitlines()[0] if str(message).strip() else "failed"
    typer.echo(f"error: {line}", err=True)
    raise typer.Exit(code)
