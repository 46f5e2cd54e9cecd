"""quadtk.memory: large freed blocks are reused (no page faults the second time), opt-outs hold."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt is Linux-only")

_FAULTS = """
import resource, sys, torch
from quadtk.memory import reuse_freed_memory
applied = reuse_freed_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def round_():  # a 64 MiB tensor, written and freed
    t = torch.empty(16 << 20)
    t.fill_(1.0)
    del t
for _ in range(10):  # glibc settles where the block lives within the first rounds (2-5 here)
    round_()
start = faults()
for _ in range(10):
    round_()
print(applied, faults() - start)
"""


def _run(env_extra: dict) -> tuple[bool, int]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "QUADTK_REUSE_MEMORY"}
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", _FAULTS], env=env, capture_output=True, text=True, check=True)
    applied, faults = out.stdout.split()
    return applied == "True", int(faults)


def test_freed_large_blocks_are_reused_without_page_faults():
    applied, faults = _run({})
    assert applied
    # one 64 MiB block is 16,384 pages; once settled, reused ten times it faults (almost) nothing in
    assert faults < 16384, f"{faults} page faults for ten reuses of a 64 MiB block"
    off, faults_off = _run({"QUADTK_REUSE_MEMORY": "0"})
    assert not off
    assert faults_off > 10 * 16000, f"without the setting each 64 MiB block faults in again ({faults_off})"


def test_a_users_malloc_settings_stand():
    applied, _ = _run({"MALLOC_TRIM_THRESHOLD_": "1000000"})
    assert not applied
