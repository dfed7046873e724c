"""A run and its data, paired: a command given a run reads the data variant the run was trained on.

A preprocessed folder keeps every data variant it computed (``variants/<key>.json`` beside
``manifest.json``, the current one; :mod:`mftraj.pipeline.stages.manifest`), and a run records
the key of its variant (``data_key``) and the feature statistics it was trained with
(``feature_stats``) in its ``config.json`` and checkpoints. :func:`open_run` is the one door every
command and API function that takes a run goes through (``evaluate --run``, ``plot``,
``robustness``, ``ablate``, ``run``): it opens the run's checkpoint on the run's own variant,
standardised with the checkpoint's statistics, whatever the folder's current variant is; and when
the folder no longer holds that variant it refuses in one line naming the options that differ.
Never the folder's current variant in silence.

A checkpoint written before the statistics were recorded is standardised with its variant's: the
statistics are a function of the variant's files, so the key that found the variant makes them the
ones it was trained with.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..config import ConfigError
from ..pipeline.schema import InputError
from ..pipeline.stages.manifest import Manifest, read_manifest, read_variant, variant_key
from .annotations import open_reader
from .model import MFTraj
from .reader import ShardReader
from .train import config_differences, load_run


def run_variant(out_dir: Path, record: dict, what: str) -> Manifest:
    """The manifest of the data variant a run (its checkpoint or ``config.json`` ``record``) was
    trained on, as the folder holds it; a one-line ``ConfigError`` naming the options that differ
    from the folder's current ones when it holds it no more. ``what``: the run, for the message."""
    out_dir = Path(out_dir)
    key = record.get("data_key")
    if key is None:
        raise InputError(f"{what}: records no data key (not a checkpoint of mftraj's trainer)")
    found = read_variant(out_dir, key)
    if found is not None:
        return found
    current = read_manifest(out_dir)
    differs = config_differences(record.get("preprocess_config") or {}, current.config)
    raise ConfigError(f"{what}: trained on data {out_dir} no longer holds (the run's options -> the folder's: "
                      + ("; ".join(differs[:4]) if differs else "the same options, other raw files")
                      + f"); {_again(out_dir, current.dataset, what)} to score it")


def _again(out_dir: Path, dataset: str, what: str) -> str:
    """The command that brings a run's variant back: its recorded options (``config.json``) preprocessed again."""
    run_dir = Path(what) if Path(what).is_dir() else Path(what).parent
    return f"preprocess the folder again with the run's options (mftraj preprocess {dataset} RAW {out_dir} " \
           f"--config {run_dir / 'config.json'})"


@dataclass(frozen=True)
class PairedRun:
    """A run's model and checkpoint record, and a reader of the data variant it was trained on."""

    model: MFTraj
    record: dict  # the checkpoint's record (run_record's keys, the weights, the history)
    reader: ShardReader  # the run's variant, standardised with the checkpoint's statistics
    current: bool  # whether that variant is the folder's current one (manifest.json)


def open_run(out_dir: Path, run: str, checkpoint: str = "best", device: str | torch.device = "cpu",
             annotations: Path | None = None) -> PairedRun:
    """The run ``run`` of ``out_dir`` at ``checkpoint`` on its own data variant (see the module docstring).

    ``annotations``: Argoverse 2's test annotations (:mod:`mftraj.model.annotations`) for its reader.
    """
    out_dir = Path(out_dir)
    model, ck = load_run(out_dir, run, checkpoint, device)
    manifest = run_variant(out_dir, ck, str(out_dir / "runs" / run))
    reader = open_reader(out_dir, annotations, feature_stats=ck.get("feature_stats") or manifest.feature_stats,
                         manifest=manifest)
    return PairedRun(model, ck, reader, variant_key(manifest) == variant_key(read_manifest(out_dir)))


def require_current(paired: PairedRun, run: str, why: str) -> None:
    """Refuse, in one line naming the options, a run whose variant is not the folder's current one,
    for a command that derives new data from the current one (``why``)."""
    if not paired.current:
        current = read_manifest(paired.reader.out_dir)
        differs = config_differences(paired.reader.manifest.config, current.config)
        what = str(paired.reader.out_dir / "runs" / run)
        raise ConfigError(f"{what}: trained on another data variant than the folder's current one (the run's "
                          f"options -> the folder's: {'; '.join(differs[:4]) or 'the same options, other raw files'}), "
                          f"and {why}; {_again(paired.reader.out_dir, current.dataset, what)}")
