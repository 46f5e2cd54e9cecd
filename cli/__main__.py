"""``python -m quadtk_cli``: the ``quadtk`` command."""

from .main import app

app(prog_name="quadtk")
