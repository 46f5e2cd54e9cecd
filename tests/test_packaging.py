"""pyproject.toml: every library package is installed, and the command installs as quadtk_cli."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")

ROOT = Path(__file__).resolve().parents[1]


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_listed_packages_are_the_library_and_the_command():
    on_disk = sorted(".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "quadtk").rglob("__init__.py")
                     if "__pycache__" not in p.parts)
    cfg = _setuptools()["tool"]["setuptools"]
    assert sorted(cfg["packages"]) == sorted(on_disk + ["quadtk_cli"])
    assert cfg["package-dir"] == {"quadtk_cli": "cli"}


def test_console_script_is_quadtk_cli_main_app():
    import quadtk_cli.main

    assert _setuptools()["project"]["scripts"] == {"quadtk": "quadtk_cli.main:app"}
    assert quadtk_cli.main.app.info.name == "quadtk"


def test_command_modules_import_each_other_relatively():
    """cli/ is installed under another name: an absolute ``cli.`` import would break there."""
    for path in sorted((ROOT / "cli").glob("*.py")):
        absolute = re.findall(r"^\s*(?:from|import)\s+cli\b|[\"']cli\.", path.read_text(), flags=re.M)
        assert not absolute, f"{path.name}: {absolute}"
