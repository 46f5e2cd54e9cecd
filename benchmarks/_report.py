"""Shared by the benchmark scripts: writing one marked section of BENCHMARKS.md."""

from __future__ import annotations

from pathlib import Path

HEADER = "# Benchmarks\n\nMeasured figures of quadtk; each section says its machine, threads and command.\n\n"


def markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def section_notes(path: Path, name: str) -> list[str]:
    """The note lines (``- ...``, without the dash) of section ``name`` of ``path``, each once, in
    order ([] when the file or the section is missing): what a report-only call re-passes so that
    rewriting a section keeps how its rows were made."""
    start, end = markers(name)
    text = path.read_text() if path.exists() else ""
    if start not in text or end not in text:
        return []
    body = text.split(start, 1)[1].split(end, 1)[0]
    notes: list[str] = []
    for line in body.splitlines():
        if line.startswith("- ") and line[2:] not in notes:
            notes.append(line[2:])
    return notes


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


def rich_table(title: str, header, rows):
    """A ``rich`` table of string cells, for printing a benchmark's table on the console."""
    from rich.table import Table

    tab = Table(title=title)
    for h in header:
        tab.add_column(h)
    for r in rows:
        tab.add_row(*r)
    return tab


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


def maxrss_mb() -> float:
    """This process's resident-set high-water mark in MB (``ru_maxrss``; includes the runtime)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def rss_mb(pid: int) -> float:
    """Current resident set of process ``pid`` in MB (0 when it cannot be read)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def run_worker(module: str, task: dict, *, env_extra: dict | None = None, mem_limit_mb: float = 0,
               timeout: float = 0) -> dict:
    """Run ``python -m <module> --worker <task JSON>`` in a fresh interpreter and return the JSON
    of its last output line, or ``{"error": reason}`` (non-zero exit, or killed for passing
    ``mem_limit_mb`` of RSS or ``timeout`` seconds)."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    import time

    env = dict(os.environ, QUADTK_THREADS=str(task["threads"]))
    env.update(env_extra or {})
    cmd = [sys.executable, "-m", module, "--worker", json.dumps(task)]
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, cwd=str(root), env=env, stdout=out, stderr=err, text=True)
        t0 = time.monotonic()
        reason = None
        while proc.poll() is None:
            time.sleep(0.2)
            if mem_limit_mb and rss_mb(proc.pid) > mem_limit_mb:
                reason = f"RSS passed {mem_limit_mb / 1024:.0f} GB"
            elif timeout and time.monotonic() - t0 > timeout:
                reason = f"ran past {timeout:.0f} s"
            if reason:
                proc.kill()
                proc.wait()
                return {"error": reason}
        out.seek(0)
        err.seek(0)
        text = out.read().strip().splitlines()
        if proc.returncode != 0 or not text:
            tail = err.read().strip().splitlines()[-3:]
            return {"error": f"exit {proc.returncode}: {' / '.join(tail)}"}
        return json.loads(text[-1])


def machine() -> dict:
    """CPU model, cores, threads used, load average and library versions, for a section's header."""
    import os
    import platform
    from importlib.metadata import version

    import torch

    return {
        "model": cpu_model(),
        "cores": os.cpu_count(),
        "threads": max(1, int(os.environ.get("QUADTK_THREADS", "2"))),
        "load": loadavg(),
        "torch": torch.__version__,
        "taichi": version("taichi"),
        "python": platform.python_version(),
    }


def machine_line(info: dict) -> str:
    """``Machine: <cpu>, N cores; threads: T (torch and Taichi); load average ...; versions.`` of :func:`machine`."""
    return (f"Machine: {info['model']}, {info['cores']} cores; threads: {info['threads']} (torch and Taichi); "
            f"load average at start {info['load']}; torch {info['torch']}, Taichi {info['taichi']}, Python {info['python']}.")


def command_line(module: str, argv, threads: int) -> str:
    """The shell command that reruns a benchmark: ``QUADTK_THREADS=T .venv/bin/python -m MODULE ARGS``."""
    import shlex
    import sys

    args = list(argv) if argv is not None else sys.argv[1:]
    return f"QUADTK_THREADS={threads} .venv/bin/python -m {module}" + ("" if not args else " " + shlex.join(args))
