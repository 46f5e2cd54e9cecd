"""The GPU acceptance check (scripts/gpu_check.sh, benchmarks/gpu_check.py) on a machine without a
GPU — or with its GPUs hidden: one line, exit 0 — and its stages' bookkeeping: failures,
timeouts and broken stages end up in the table and in the exit status."""

import os
import subprocess
import sys
from pathlib import Path

from benchmarks import gpu_check

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_check.sh"


def _script(env_extra):
    env = {**os.environ, "QUADTK_VENV": sys.prefix, **env_extra}  # default: the interpreter running the tests
    return subprocess.run(["bash", str(SCRIPT)], cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=300)


def test_without_a_gpu_it_says_so_in_one_line_and_passes():
    res = _script({"CUDA_VISIBLE_DEVICES": ""})  # no GPU visible, whatever this machine has
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gpu_check: no NVIDIA GPU visible to torch"), res.stdout
    assert "nothing to check" in lines[0]


def test_without_the_projects_environment_it_stops(tmp_path):
    res = _script({"QUADTK_VENV": str(tmp_path / "none"), "CUDA_VISIBLE_DEVICES": ""})
    assert res.returncode == 1 and "run 'make setup'" in res.stderr and res.stdout == ""


def test_failed_timed_out_and_broken_stages_fail_the_check(tmp_path):
    def fine(ctx):
        return ctx.run([sys.executable, "-c", "print('figures')"]).strip()

    def failing(ctx):
        ctx.run([sys.executable, "-c", "import sys; sys.exit('bad result')"])

    def slow(ctx):
        ctx.run([sys.executable, "-c", "import time; time.sleep(60)"])

    def broken(ctx):
        raise KeyError("x")

    stages = [("fine", 60, fine), ("failing", 60, failing), ("slow", 2, slow), ("broken", 60, broken)]
    ctx = gpu_check.Context(work=tmp_path, deadline=gpu_check.time.monotonic() + 120)
    rows, ok = gpu_check.run_stages(stages, ctx)
    assert not ok and [r[:2] for r in rows] == [["fine", "ok"], ["failing", "FAILED"], ["slow", "FAILED"],
                                                 ["broken", "FAILED"]]
    assert rows[0][3] == "figures"
    assert "exited 1: bad result" in rows[1][3] and "ran out of time" in rows[2][3] and rows[3][3] == "KeyError: 'x'"
    text = gpu_check.table(rows)
    assert text.splitlines()[0] == "| stage | result | seconds | figures |" and len(text.splitlines()) == 6
    ok_rows, all_ok = gpu_check.run_stages(stages[:1], ctx)
    assert all_ok and ok_rows[0][1] == "ok"


def test_the_overall_deadline_stops_the_stages_left(tmp_path):
    ctx = gpu_check.Context(work=tmp_path, deadline=gpu_check.time.monotonic() - 1)
    rows, ok = gpu_check.run_stages([("late", 60, lambda c: c.run([sys.executable, "-c", "pass"]))], ctx)
    assert not ok and rows[0][1:2] == ["FAILED"] and rows[0][3] == "out of time"
