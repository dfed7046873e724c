"""Seeded highway microsimulation written in the exact raw layout of each dataset (``mftraj synth``).

:mod:`.config` holds the knobs (:class:`SynthConfig`, :data:`PRESETS`, the command's
:class:`SynthOptions`), :mod:`.highway` the traffic (:func:`~.highway.simulate_highway`),
:mod:`.writers` the raw file layouts, :mod:`.argoverse2` Argoverse 2's urban scenarios, :mod:`.waymo`
Waymo Open Motion's TFRecord shards;
:func:`run_synth`, the entry point, sits above them so that none of them imports another's caller.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from ...config import DATASET_REGISTRY, DATASETS, ConfigError, canonical_name
from .config import PRESETS, SynthConfig, SynthOptions

__all__ = ["DATASETS", "PRESETS", "SynthConfig", "SynthOptions", "run_synth"]


def run_synth(dataset: str, out_dir: Path, cfg: SynthConfig, layout: str | None = None) -> list[Path]:
    """Simulate and write raw files of ``dataset`` into ``out_dir``; returns the files written.

    Parameters
    ----------
    dataset : {"ngsim", "highd", "argoverse1", "argoverse2", "waymo", "interaction", "ind", "round", "exid", "unid"}
        or an alias the adapters accept (``argoverse``, ``av1``, ``av2``). Argoverse 2's urban
        scenarios come from their own generator (:mod:`.argoverse2`), which reads only
        ``cfg.n_scenarios`` and ``cfg.seed``; so do Waymo Open Motion's (:mod:`.waymo`), which also
        reads ``cfg.shard_scenarios``; INTERACTION's cases (``cfg.n_scenarios`` per location) and the
        drone recordings (``cfg.n_recordings`` of ``cfg.duration_s``) come from :mod:`.intersections`.
    out_dir : Path
        created if missing; only the dataset's own files are written there.
    cfg : SynthConfig
    layout : {"txt", "csv"} for NGSIM: the original ``trajectories-*.txt`` files (default) or one
        data.transportation.gov ``NGSIM.csv`` holding every recording (the first half US-101
        periods, the rest I-80); {"challenge", "recorded"} for INTERACTION (default challenge);
        None: the dataset's default. Other datasets have one layout.

    Returns
    -------
    list[Path]
        the files written, in writing order. The same ``cfg`` always gives byte-identical files.
    """
    name = canonical_name(dataset)  # raises for a name the registry does not know
    layouts = {"ngsim": ("txt", "csv"), "interaction": ("challenge", "recorded")}.get(name, (None,))
    layout = layout or layouts[0]
    if layout not in layouts:
        raise ConfigError(f"unknown layout {layout!r} for {name}; "
                          + (f"choose {' or '.join(layouts)}" if layouts[0] else "it has one layout"))
    # imported here: the simulation loads numba, and the CLI reads SynthOptions at every start
    from .argoverse2 import write_argoverse2
    from .intersections import write_drone, write_interaction
    from .waymo import write_waymo
    from .writers import write_argoverse1, write_highd, write_ngsim

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    writers = {"ngsim": lambda: write_ngsim(cfg, out_dir, layout), "highd": lambda: write_highd(cfg, out_dir),
               "argoverse1": lambda: write_argoverse1(cfg, out_dir),
               "argoverse2": lambda: write_argoverse2(out_dir, cfg.n_scenarios, seed=cfg.seed),
               "waymo": lambda: write_waymo(out_dir, cfg.n_scenarios, seed=cfg.seed, shard_scenarios=cfg.shard_scenarios),
               "interaction": lambda: write_interaction(cfg, out_dir, layout),
               **{d: (lambda d=d: write_drone(d, cfg, out_dir)) for d in ("ind", "round", "exid", "unid")}}
    own = DATASET_REGISTRY[name].synth  # a plugin's generator, "module:function"
    if own:
        module, _, function = own.partition(":")
        writers[name] = lambda: list(getattr(importlib.import_module(module), function)(out_dir, cfg))
    if name not in writers:  # a registered dataset synth has no generator for
        raise ConfigError(f"synth has no generator for {name}; it writes {', '.join(writers)}")
    return writers[name]()
