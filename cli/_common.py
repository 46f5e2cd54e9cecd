"""Shared bits of the command modules: the console, the one-line error exit, bad option values,
``--print-config``, and the report of an error that a command let out."""

from __future__ import annotations

import json
import os
import sys
from typing import Callable, NoReturn, TypeVar

import typer
from rich.console import Console

console = Console(highlight=False)

#: Help of a command's input: what :func:`quadtk.io.load_scene_file` reads.
SCENE_FILE_HELP = "Primitives file (.json, or quadtk.io.primitives) or voxel grid (.npy / quadtk.io.grids)."

#: Errors a user can cause (a bad option, a missing, unreadable or malformed input file, an output
#: that exists or a folder that does not): the library raises them with a one-line message, and
#: that message is the whole report (:func:`user_message`: the option that gets past it added).
USER_ERRORS = (ValueError, OSError)


def fitter_process() -> None:
    """For the commands that fit (``fit``, ``teachers``), before they import torch: OpenMP's idle
    workers sleep instead of spinning (``OMP_WAIT_POLICY=PASSIVE``, unless the environment sets a
    policy). The fitter alternates short torch operations with Taichi kernels, and torch's
    workers, spinning for the next operation, take cores from Taichi's threads: the built-in
    scene's fit took 18.5-18.7 s with spinning workers and 16.3-16.5 s without (2 threads, in
    turns, the same bits). Training is the other way round (mostly torch: 7 % slower a step with
    sleeping workers), so ``train`` keeps OpenMP's default. Too late once torch is imported."""
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def fail(message, code: int = 1) -> NoReturn:
    """Print ``error: <message>`` (first line only) on stderr and exit with ``code``."""
    line = str(message).strip().splitlines()[0] if str(message).strip() else "failed"
    typer.echo(f"error: {line}", err=True)
    raise typer.Exit(code)


T = TypeVar("T")

#: Help of ``--print-config``.
PRINT_CONFIG_HELP = "Print the resolved settings as JSON and exit, doing nothing else."


def checked(check: Callable[..., T], *args, **kwargs) -> T:
    """``check(*args, **kwargs)`` on option values (e.g. :func:`quadtk.ops.runtime.set_threads`,
    :func:`quadtk.train.select_device`): a ``ValueError`` it raises is a bad option, reported in
    one line with exit code 2 before the command does any work."""
    try:
        return check(*args, **kwargs)
    except ValueError as e:
        fail(e, code=2)


def print_config(settings: dict) -> NoReturn:
    """``--print-config``: the settings as JSON on stdout (a settings file ``--config`` reads
    back), then exit 0."""
    typer.echo(json.dumps(settings, indent=2))
    raise typer.Exit(0)


def user_message(error: Exception, options) -> str:
    """A user error's message, said with the option among ``options`` (the running command's) that
    gets past it where there is one: the library's messages name no command-line options."""
    from quadtk.io import OutputExistsError

    if isinstance(error, OutputExistsError) and "--force" in options:
        return f"{error.path} exists; use --force to replace it"
    return str(error)


def fail_on(error: Exception, options=()) -> NoReturn:
    """Report an exception that a command let out in one line on stderr, and exit 1.

    A user error (:data:`USER_ERRORS`) is reported by its message (:func:`user_message`, for the
    command's ``options``); anything else is unexpected: its type is named and the line says how to
    get the traceback.
    """
    if isinstance(error, USER_ERRORS):
        fail(user_message(error, options))
    text = str(error).strip()
    what = f"{type(error).__name__}: {text.splitlines()[0]}" if text else type(error).__name__
    fail(f"{what} (`quadtk --debug <command> ...` shows the traceback)")


class ProgressBar:
    """A rich progress bar — label, bar, done/total, an info text, elapsed and remaining time —
    or nothing at all when ``quiet``; use as a context manager and call :meth:`update`. With
    ``total = 0`` (a count known only once the work starts) the bar appears at the first update,
    so work that fails before it leaves its one-line error alone on the screen."""

    def __init__(self, label: str, total: int, quiet: bool = False):
        self.label, self.total, self.quiet = label, total, quiet
        self.bar = None

    def _show(self) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn(self.label), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                            TimeElapsedColumn(), TimeRemainingColumn(), console=console)
        self.bar.__enter__()
        self.task = self.bar.add_task(self.label, total=self.total, info="")

    def __enter__(self) -> "ProgressBar":
        if not self.quiet and self.total:
            self._show()
        return self

    def update(self, completed: int, info: str = "", total: int | None = None) -> None:
        """Show ``completed`` (of ``total`` when given: a count known only once the work starts)."""
        if not self.quiet:
            if self.bar is None:
                self._show()
            self.bar.update(self.task, completed=completed, info=info, **({} if total is None else {"total": total}))

    def restart(self, total: int, label: str | None = None) -> None:
        """Start over at 0 of ``total`` (a new stage of the same job), optionally relabelled."""
        self.total = total
        if not self.quiet:
            if self.bar is None:
                self._show()
            self.bar.reset(self.task, total=total, description=label or self.label)

    def __exit__(self, *exc) -> bool:
        if self.bar is not None:
            self.bar.__exit__(*exc)
        return False
