"""The ``quadtk`` command: a thin typer shell over the library (one module per command)."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="quadtk",
    help="Superquadric mixtures for 3D semantic occupancy: fit, export, render, train.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register() -> None:
    from . import export, fit, render, synth

    fit.register(app)
    export.register(app)
    render.register(app)
    synth.register(app)


_register()

if __name__ == "__main__":  # pragma: no cover
    app()
