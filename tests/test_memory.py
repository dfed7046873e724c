"""mftraj.model.memory: the trainer's allocator policy keeps freed memory for the next step."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the policy applies to glibc only")

# A training step's pattern: many blocks of a few MB, touched, freed, allocated again at the next
# step. Prints the minor page faults of the steps after the first (fresh pages the kernel hands out).
STEPS = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from mftraj.model.memory import keep_freed_memory
    assert keep_freed_memory()
def step():
    blocks = [np.ones(1 << 19) for _ in range(40)]  # 40 blocks of 4 MB
    del blocks
step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    step()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}  # glibc defaults, whatever was set
    out = subprocess.run([sys.executable, "-c", STEPS, mode], capture_output=True, text=True, env=env, check=True)
    return int(out.stdout.split()[-1])


def test_freed_blocks_are_reused_without_page_faults():
    default, kept = _faults("default"), _faults("keep")
    # 3 steps of 160 MB: glibc's defaults map every 4 MB block afresh (~10^5 faults); kept, the heap
    # serves them again
    assert default > 50_000
    assert kept < default / 100


def test_a_users_malloc_variable_wins(monkeypatch):
    from mftraj.model.memory import keep_freed_memory

    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert keep_freed_memory() is False
