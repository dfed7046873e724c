"""Numba kernels of the behaviour features: frame graphs and centralities, per-track criteria.

``graph`` builds each frame's graph and drives the measures, ``paths`` holds closeness and
betweenness, ``spectral`` the eigenvector, power and Katz, ``criteria`` BMI / BTI / BCI. The
specification (definitions, options, the paper's formulas, numerics and which algorithm paths
remain and why) is ``docs/features.md``; the public API is re-exported here.
"""

from ..jit import drop_stale_caches
from . import criteria, graph, paths, spectral
from .criteria import CRITERIA_COLUMNS, compute_behavior_criteria
from .graph import (
    BINARY,
    CENTRALITY_COLUMNS,
    DEFAULT_D_MIN_M,
    DEFAULT_KATZ_ALPHA_REL,
    DEFAULT_POWER_TERMS,
    DEFAULT_RADIUS_M,
    DISTANCE,
    INVERSE,
    compute_frame_centralities,
    get_threads,
    set_threads,
)



def refresh_caches() -> bool:
    """Make numba recompile these kernels when any of their files changed (they call across files,
    which numba's own check misses: :func:`mftraj.pipeline.jit.drop_stale_caches`); True if it will.

    It removes numba's cache index files of the kernels, so it is an explicit step, never an
    import's: ``mftraj preprocess``, ``run`` and ``demo`` take it for their process, and so does the
    test suite. Code that imports the kernels from a source checkout whose files change (an edit,
    a ``git pull``) calls it before any kernel runs; an installed package's files change together.
    """
    return drop_stale_caches([criteria, graph, paths, spectral])


__all__ = [
    "BINARY",
    "CENTRALITY_COLUMNS",
    "CRITERIA_COLUMNS",
    "DEFAULT_D_MIN_M",
    "DEFAULT_KATZ_ALPHA_REL",
    "DEFAULT_POWER_TERMS",
    "DEFAULT_RADIUS_M",
    "DISTANCE",
    "INVERSE",
    "compute_behavior_criteria",
    "compute_frame_centralities",
    "get_threads",
    "refresh_caches",
    "set_threads",
]
