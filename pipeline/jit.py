"""Which numba kernels still have to be compiled: the first run of a fresh install says so on screen.

Kept apart from the stages so that asking costs an import of numba only (no torch, no stage). It
looks at every loaded module of the package that holds kernels, the batch reader's
(``mftraj.model.reader``) included: it names the module by its name only, importing nothing of it.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
from pathlib import Path

STAMP = "mftraj-kernels.sha256"  # beside the kernels' caches: the digest of the sources they were compiled from


@contextlib.contextmanager
def torch_threads_kept():
    """Leave torch's intra-op thread count as it was around a parallel numba kernel.

    numba's OpenMP threading layer, launched by the first parallel kernel a process runs (or loads
    from its cache), sets the calling thread's OpenMP thread count to numba's own (the cores); torch
    runs on the same libgomp, so its operators then used that many threads whatever
    ``torch.set_num_threads`` had asked. Two one-thread trainings on a 2-core machine ran 20x slower
    for it, their OpenMP teams waiting on each other at every operator. Imports nothing: where torch
    is not loaded there is nothing to keep.
    """
    torch = sys.modules.get("torch")
    n = torch.get_num_threads() if torch is not None else None
    try:
        yield
    finally:
        if torch is not None and torch.get_num_threads() != n:
            torch.set_num_threads(n)


def drop_stale_caches(modules: list) -> bool:
    """Make numba recompile every cached kernel of ``modules`` when any of their files changed; True if it will.

    numba keys a cached kernel by a digest of its own file only, so ``graph._frame``, which calls
    (and LLVM inlines) ``spectral._power_cheb``, would keep running the old power series after a
    change to ``spectral.py`` alone: an edit or a ``git pull`` of one file, and a feature cache
    recomputed under a new version with the old code (numba issue #1833; its docs: "Cache
    invalidation fails to recognize changes in functions defined in a different file"). So the
    digest of all their sources is kept beside their caches, and when it differs every kernel's
    cache index is removed, before any is loaded (numba loads a cache at a kernel's first call).
    Call it right after importing the modules that call each other.
    """
    files = sorted({Path(m.__file__) for m in modules})
    digest = hashlib.sha256(b"".join(f.name.encode() + b"\0" + f.read_bytes() for f in files)).hexdigest()
    indexes = [Path(cache_file._index_path) for m in modules for cache_file in _cache_files(m).values()]
    if not indexes:
        return False
    stamp = indexes[0].parent / STAMP
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    try:
        for index in indexes:
            index.unlink(missing_ok=True)
        tmp = stamp.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(digest)
        os.replace(tmp, stamp)
    except OSError:  # a read-only cache folder: numba compiles in memory there and caches nothing
        return False
    return True


def uncompiled_kernels(prefixes: tuple[str, ...] = ("mftraj.pipeline", "mftraj.model")) -> list[str]:
    """The numba kernels of the loaded modules under ``prefixes`` that no run has compiled yet (compiled on first use).

    A kernel counts as compiled when numba's cache index for it (``*.nbi`` in the ``__pycache__``
    next to its module, or under ``NUMBA_CACHE_DIR``) exists and matches its source file as it is
    now (numba ignores an index written for an earlier version of the file); a kernel whose cache
    is disabled or unknown to this numba is not counted. A module is listed (all its kernels) only
    when none of them is compiled: a fresh install or a changed file, not a kernel that only a rare
    path runs (the reader's ``_standardise`` of a missing-frame set), which would say "first run"
    on every run.
    """
    import sys

    missing = []
    for name, module in list(sys.modules.items()):
        if not name.startswith(prefixes) or module is None:
            continue
        cached = {f"{name}.{fn}": bool(cache_file._load_index()) for fn, cache_file in _cache_files(module).items()}
        if cached and not any(cached.values()):
            missing += list(cached)
    return missing


def _cache_files(module) -> dict:
    """Kernel name -> numba's cache file, for each cached kernel ``module`` defines (not the ones it imports)."""
    from numba.core.registry import CPUDispatcher

    found = {}
    for fn in vars(module).values():
        cache_file = getattr(getattr(fn, "_cache", None), "_cache_file", None)
        if isinstance(fn, CPUDispatcher) and fn.__module__ == module.__name__ and hasattr(cache_file, "_load_index"):
            found[fn.__name__] = cache_file
    return found
