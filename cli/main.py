"""The ``quadtk`` command: a thin typer shell over the library (one module per command).

An exception that a command lets out ends in one ``error:`` line on stderr and exit code 1
(:func:`._common.fail_on`); ``quadtk --debug`` or ``QUADTK_DEBUG=1`` lets it through with its
traceback instead. Outputs are written atomically by the library, so a failed command leaves
no partial file.
"""

from __future__ import annotations

import os
from typing import Annotated

import typer
from typer.core import TyperGroup

from ._common import fail_on

try:  # typer's own exits, aborts and usage errors, which it reports itself
    from typer.exceptions import TyperException as _TyperError  # typer with its own copy of click
except ImportError:  # pragma: no cover - typer on top of click
    from click import ClickException as _TyperError

_PASS_THROUGH = (typer.Exit, typer.Abort, _TyperError)
_DEBUG = "quadtk.debug"  # key in the context's meta, which the command's context shares


def _debug_requested(flag: bool = False) -> bool:
    """``--debug`` given, or ``QUADTK_DEBUG`` set to 1 (or true / yes / on)."""
    return flag or os.environ.get("QUADTK_DEBUG", "").strip().lower() in ("1", "true", "yes", "on")


class _Commands(TyperGroup):
    """The command group: reports what a command raises in one line unless debugging."""

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except _PASS_THROUGH:
            raise
        except Exception as e:
            if _debug_requested(ctx.meta.get(_DEBUG, False)):
                raise
            fail_on(e, self._options(ctx))

    def _options(self, ctx: typer.Context) -> set[str]:
        """The option names (``--force``, ...) of the command being run."""
        command = self.get_command(ctx, ctx.invoked_subcommand) if ctx.invoked_subcommand else None
        return {name for param in (command.params if command else ()) for name in getattr(param, "opts", ())}


app = typer.Typer(
    name="quadtk",
    cls=_Commands,
    help="Superquadric mixtures for 3D semantic occupancy: fit, export, render, train.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _options(
    ctx: typer.Context,
    debug: Annotated[bool, typer.Option("--debug", help="Show an error's traceback instead of one line "
                                                        "(also QUADTK_DEBUG=1).")] = False,
) -> None:
    ctx.meta[_DEBUG] = debug
    from quadtk.memory import reuse_freed_memory

    reuse_freed_memory()  # large tensors allocated every iteration reuse freed memory (quadtk/memory.py)


def _register() -> None:
    from . import eval as eval_, export, fit, predict, render, synth, teachers, train

    fit.register(app)
    train.register(app)
    eval_.register(app)
    predict.register(app)
    export.register(app)
    render.register(app)
    synth.register(app)
    teachers.register(app)


_register()

if __name__ == "__main__":  # pragma: no cover
    app()
