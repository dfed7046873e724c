"""Seeded highway microsimulation written in the exact raw layout of each dataset (``mftraj synth``).

:mod:`.config` holds the knobs (:class:`SynthConfig`, :data:`PRESETS`), :mod:`.highway` the
traffic (:func:`simulate_highway`), :mod:`.writers` the raw file layouts; :func:`run_synth`, the
entry point, sits above them so that none of them imports another's caller.
"""

from __future__ import annotations

from pathlib import Path

from ..adapters import canonical_name
from .config import DATASETS, PRESETS, SynthConfig
from .highway import simulate_highway
from .writers import write_argoverse1, write_highd, write_ngsim

__all__ = ["DATASETS", "PRESETS", "SynthConfig", "run_synth", "simulate_highway"]


def run_synth(dataset: str, out_dir: Path, cfg: SynthConfig, layout: str = "txt") -> list[Path]:
    """Simulate and write raw files of ``dataset`` into ``out_dir``; returns the files written.

    Parameters
    ----------
    dataset : {"ngsim", "highd", "argoverse1"}
        or an alias the adapters accept (``argoverse``, ``av1``).
    out_dir : Path
        created if missing; only the dataset's own files are written there.
    cfg : SynthConfig
    layout : {"txt", "csv"}
        NGSIM only: the original ``trajectories-*.txt`` files or one data.transportation.gov
        ``NGSIM.csv`` holding every recording (the first half US-101 periods, the rest I-80).

    Returns
    -------
    list[Path]
        the files written, in writing order. The same ``cfg`` always gives byte-identical files.
    """
    try:
        name = canonical_name(dataset)
    except ValueError:
        name = None
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
    if layout not in ("txt", "csv"):
        raise ValueError(f"unknown layout {layout!r}; choose txt or csv")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if name == "ngsim":
        return write_ngsim(cfg, out_dir, layout)
    if name == "highd":
        return write_highd(cfg, out_dir)
    return write_argoverse1(cfg, out_dir)
