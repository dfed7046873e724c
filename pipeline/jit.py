"""Which numba kernels still have to be compiled: the first run of a fresh install says so on screen.

Kept apart from the stages so that asking costs an import of numba only (no torch, no stage).
"""

from __future__ import annotations


def uncompiled_kernels(prefixes: tuple[str, ...] = ("mftraj.pipeline",)) -> list[str]:
    """The numba kernels of the loaded modules under ``prefixes`` that have no valid on-disk cache (compiled on first use).

    A kernel counts as compiled when numba's cache index for it (``*.nbi`` in the ``__pycache__``
    next to its module, or under ``NUMBA_CACHE_DIR``) exists and matches its source file as it is
    now (numba ignores an index written for an earlier version of the file); a kernel whose cache
    is disabled or unknown to this numba is not counted.
    """
    import sys

    from numba.core.registry import CPUDispatcher

    missing = []
    for name, module in list(sys.modules.items()):
        if not name.startswith(prefixes) or module is None:
            continue
        for fn in vars(module).values():
            cache_file = getattr(getattr(fn, "_cache", None), "_cache_file", None)
            if isinstance(fn, CPUDispatcher) and hasattr(cache_file, "_load_index") and fn.__module__ == name \
                    and not cache_file._load_index():
                missing.append(f"{name}.{fn.__name__}")
    return missing
