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

drop_stale_caches([criteria, graph, paths, spectral])  # they call across files; before any kernel is loaded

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
    "set_threads",
]
