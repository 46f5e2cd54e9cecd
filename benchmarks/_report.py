"""Shared by the benchmark scripts: writing one marked section of BENCHMARKS.md."""

from __future__ import annotations

from pathlib import Path

HEADER = "# Benchmarks\n\nMeasured figures of quadtk; each section says its machine, threads and command.\n\n"


def markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def write_section(path: Path, name: str, section: str) -> None:
    """Replace (or append) section ``name`` of ``path``, re-reading the file just before writing
    (other scripts own the other sections) and writing atomically."""
    from quadtk.io.atomic import atomic_path

    start, end = markers(name)
    text = path.read_text() if path.exists() else HEADER
    if start in text and end in text:
        pre, rest = text.split(start, 1)
        _, post = rest.split(end, 1)
        text = pre + section + post
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(text)


def cpu_model() -> str:
    """The CPU's model name from ``lscpu`` (or what platform knows)."""
    import platform
    import subprocess

    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


def loadavg() -> str:
    """The 1, 5 and 15 minute load averages, as text."""
    p = Path("/proc/loadavg")
    return " ".join(p.read_text().split()[:3]) if p.exists() else "?"
