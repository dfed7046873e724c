"""The process's allocator policy for training: keep freed memory for the next step.

A training step allocates and frees the same activations at every step, most of them a few MB
each. glibc's defaults give freed memory back to the kernel once more than 2x the (adaptive) mmap
threshold sits free at the top of the heap, and serve blocks above that threshold with fresh
``mmap`` calls, so the next step touches new pages and takes a minor page fault per 4 KB: on
Argoverse 1 that was 8-11 % of a training step's CPU time, spent in the kernel, and 4-5 % at batch
32 under this policy (bench/RESULTS.md). Blocks above 32 MB (the position LSTM's oneDNN workspace,
82 MB per layer at batch 128) are still mapped afresh at every step.

:func:`keep_freed_memory` sets, for this process only, what the ``MALLOC_*_`` environment
variables would: blocks up to 32 MB (the largest mmap threshold glibc accepts) come from the heap,
and up to 1 GB of free heap is kept rather than trimmed. The price is resident memory that stays
at the run's peak instead of falling between steps. Nothing is changed where the C library is not
glibc or where the user set any of those variables (their choice wins).
"""

from __future__ import annotations

import ctypes
import os
import platform

# mallopt parameters (glibc's malloc.h)
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
SETTINGS = {M_MMAP_THRESHOLD: 32 << 20, M_TRIM_THRESHOLD: 1 << 30, M_TOP_PAD: 256 << 20}
USER_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")


def keep_freed_memory() -> bool:
    """Apply :data:`SETTINGS` with glibc's ``mallopt``; True if they were applied.

    Process-wide and lasting (forked data workers inherit it), so an explicit opt-in: the ``mftraj``
    commands that train call it for their own process; :func:`mftraj.model.train.run_train` does
    not, and code that trains in a notebook or a larger program calls it itself if it wants it.
    """
    if any(v in os.environ for v in USER_VARIABLES) or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return all(libc.mallopt(param, value) == 1 for param, value in SETTINGS.items())
