"""The rooms of the package depend one way: a room imports only the rooms below it.

The map is the "may import" column of README's "Layout" (``(top)`` is ``quadtk/__init__``, for
the version): core at the bottom, then ops, losses, metrics and io, then data, export and fit,
then the network and its training. A new import
across rooms that is not in the map fails here, so the layering is a decision, not a drift.
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "quadtk"

ALLOWED = {
    "core": set(),
    "ops": {"core"},
    "losses": {"core"},
    "metrics": {"core"},
    "io": {"core", "(top)"},
    "parallel": {"core", "ops"},
    "memory": set(),
    "data": {"core", "io", "ops"},
    "export": {"core", "io", "ops"},
    "fit": {"core", "data", "io", "losses", "metrics", "ops", "parallel"},
    "model": {"core", "io", "losses", "ops"},
    "train": {"(top)", "core", "data", "fit", "io", "metrics", "model", "ops", "parallel"},
    "__init__": {"core", "ops"},
}


def _imports(source: str, pkg: list[str]) -> set[str]:
    """The quadtk rooms that ``source``, a module of package ``pkg``, imports (``(top)`` for the
    package's own ``__init__``)."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        names = []
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)]
                names = [".".join(base + ([node.module] if node.module else []))]
            else:
                names = [node.module or ""]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "quadtk":
                out.add(parts[1] if len(parts) > 1 else "(top)")
    return out


def room_of(path: Path) -> str:
    rel = path.relative_to(PKG).parts
    return rel[0] if len(rel) > 1 else rel[0][:-3]


def test_every_room_is_in_the_map():
    rooms = {room_of(p) for p in PKG.rglob("*.py")}
    assert rooms <= set(ALLOWED), f"rooms missing from the layer map: {sorted(rooms - set(ALLOWED))}"


def test_rooms_import_only_the_rooms_below_them():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        room = room_of(path)
        pkg = ["quadtk", *path.relative_to(PKG).parts[:-1]]
        for target in _imports(path.read_text(), pkg) - {room} - ALLOWED[room]:
            bad.append(f"{path.relative_to(PKG.parent)} imports quadtk.{target}")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_the_checker_resolves_relative_and_absolute_imports():
    src = "from ..fit import fitter\nfrom . import anchors\nimport quadtk.data.synth\nfrom .. import __version__\n"
    assert _imports(src, ["quadtk", "model"]) == {"fit", "model", "data", "(top)"}
