"""``mftraj predict``: a trained checkpoint applied to raw scenes it has not seen.

The raw files go through the same parsing, imputation, features and sample index as the training
data, with the options recorded in the checkpoint, into a working folder (temporary unless
``work_dir`` is given, where it is cached like any preprocessed folder). Features are standardised
with the checkpoint's training statistics. Every sample of every split is predicted (Argoverse 1:
the AGENT of each scenario; Argoverse 2: its focal track; highway data: every frame of a target
with a full history, the last ones of a recording included, since nothing after t is needed). Positions are written in the scene's
own frame (Argoverse: the city frame; highway data: the canonical metric road frame), one row per
target, mode and future step, with the mode's ``probability`` (the score head's softmax; 1 for a
one-mode model) on each row. Modes are numbered in order of falling probability: mode 0 is each
target's most probable trajectory. The file is written batch by batch (one Parquet row group per
batch, under a temporary name until complete), so memory does not grow with the number of targets.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import torch

from ..config import DATASET_REGISTRY, PROBABILITIES, ConfigError, PreprocessConfig, check_choice, from_dict
from ..pipeline.schema import InputError
from ..model.device import resolve_device
from ..model.metrics import order_modes, order_then_map
from ..model.model import MFTraj
from ..model.pairing import run_variant
from ..model.reader import ShardReader
from ..model.train import load_checkpoint, model_predictor
from ..pipeline.adapters import canonical_name, get_adapter
from ..pipeline.stages import store
from ..pipeline.stages.preprocess import run_preprocess

PREDICTION_SCHEMA = {"scene": pl.String, "agent": pl.Int64, "source_id": pl.String, "t_frame": pl.Int64,
                     "mode": pl.Int32, "step": pl.Int32, "frame": pl.Int64, "time_s": pl.Float64,
                     "x": pl.Float64, "y": pl.Float64, "probability": pl.Float64}


def load_for_predict(path: Path, device: str | torch.device = "cpu") -> tuple[MFTraj, dict]:
    """A checkpoint's model and record, with the preprocessing options it was trained with."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint file (runs keep theirs in OUT_DIR/runs/NAME/best.pt)")
    model, ck = load_checkpoint(path, device)
    if "preprocess_config" not in ck:  # runs trained before the options were recorded: their variant has them
        m = run_variant(path.parents[2], ck, str(path))
        ck = {**ck, "preprocess_config": m.config, "feature_stats": m.feature_stats, "rate_hz": m.rate_hz}
    return model.eval(), ck


def _raw_folder(raw: Path, tmp: Path) -> Path:
    """``raw`` itself if it is a folder; else a folder holding a link to the one file."""
    raw = Path(raw)
    if raw.is_dir():
        return raw
    if not raw.is_file():
        raise InputError(f"{raw}: no such raw file or folder")
    folder = tmp / "raw"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / raw.name).symlink_to(raw.resolve())
    return folder


@dataclass(frozen=True)
class PredictResult:
    """What :func:`run_predict` wrote."""

    path: Path  # the predictions file
    rows: int  # one per target, mode and future step
    targets: int  # predicted samples (a target at one t)
    modes: int  # trajectories per target
    steps: int  # future steps per trajectory


def run_predict(checkpoint: Path, raw: Path, output: Path, dataset: str | None = None, work_dir: Path | None = None,
                workers: int | None = None, progress: bool = True, device: str = "auto",
                probabilities: str = "given", stride: int = 1) -> PredictResult:
    """Predict every sample of the raw scenes in ``raw``; write the predictions table to ``output``.

    ``probabilities``: ``given`` writes the model's own (calibrated) probabilities; ``brier`` writes
    them mapped by :func:`mftraj.model.metrics.brier_optimal`, for a leaderboard scored by
    brier-minFDE (the same trajectories in the same order; the file's metadata records the reading).
    ``stride``: highway data, predict at every ``stride``-th frame of each target (default every
    frame, whatever sample stride the checkpoint was trained with)."""
    check_choice(probabilities, PROBABILITIES, "probabilities")
    dev = resolve_device(device)
    model, ck = load_for_predict(checkpoint, dev)
    dataset = canonical_name(dataset or ck["dataset"])
    if dataset != ck["dataset"]:
        raise ConfigError(f"{checkpoint}: trained on {ck['dataset']}, not {dataset} (give --dataset {ck['dataset']})")
    pcfg = from_dict(PreprocessConfig, ck["preprocess_config"])
    # no future is needed to predict: the last frames of a recording are where a deployed predictor is asked
    # and the checkpoint's sample stride thins training samples; a prediction is asked at every frame (or --stride)
    pcfg = dataclasses.replace(pcfg, samples=dataclasses.replace(pcfg.samples, need_future=False, stride=stride))
    if DATASET_REGISTRY[dataset].scenario:  # new scenarios sit in any folder: no split to infer, all are predicted
        pcfg = dataclasses.replace(pcfg, samples=dataclasses.replace(pcfg.samples, split="ordered", split_counts=(0, 0)))
    tmp = Path(tempfile.mkdtemp(prefix="mftraj-predict-"))
    try:
        work = Path(work_dir) if work_dir else tmp / "out"
        # an adapter that reads single files (the tracks table) takes the file itself
        raw_in = Path(raw) if hasattr(get_adapter(dataset), "from_raw") else _raw_folder(raw, tmp)
        run_preprocess(dataset, raw_in, work, pcfg, workers=workers, progress=progress)
        # the checkpoint's standardisation: the model has only seen its training set's scale
        reader = ShardReader(work, feature_stats=ck["feature_stats"])
        if (reader.protocol.history, reader.protocol.future) != (ck["protocol"]["history"], ck["protocol"]["future"]):
            raise InputError(f"{raw}: windows of {reader.protocol.history}/{reader.protocol.future} steps, "
                             f"the model expects {ck['protocol']['history']}/{ck['protocol']['future']}")
        # full precision, as evaluate --run scores the model: the file then scores exactly as the run does
        predict = model_predictor(model, dev, probabilities=True)
        if probabilities == "brier":
            predict = _brier_read(predict)
        res = write_predictions(reader, predict, Path(output), meta={"checkpoint": str(checkpoint),
                                                                     "model_config": ck["model_config"],
                                                                     "probabilities": probabilities})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return res


Predict = Callable[[dict], tuple[np.ndarray, np.ndarray]]  # blind batch -> (pred [B, K, F, 2], prob [B, K])


def _brier_read(predict: Predict) -> Predict:
    def read(batch: dict) -> tuple[np.ndarray, np.ndarray]:
        # ranked by the model's probabilities, then mapped: the modes the map sets to 0 keep that order
        pred, prob = predict(batch)
        return order_then_map(np.asarray(pred), np.asarray(prob, dtype=np.float64), brier=True)
    return read


def iter_predictions(reader: ShardReader, predict: Predict, batch_size: int = 256) -> Iterator[pl.DataFrame]:
    """The predictions table of every sample of a preprocessed folder, one batch of samples at a time,
    in the scene frame, with each target's modes in order of falling probability."""
    rows = reader.target_tracks()  # in sample order, with each target's source id
    for b in reader.batches(np.arange(reader.n_samples), batch_size):
        local, prob = predict({k: v for k, v in b.items() if k not in ("fut", "fut_mask")})
        local, prob = order_modes(np.asarray(local), np.asarray(prob, dtype=np.float64))
        xy = b["origin"][:, None, None, :] + np.einsum("bkfj,bij->bkfi", local.astype(np.float64), b["rotation"])
        n, k, f, _ = xy.shape
        i = b["index"][np.repeat(np.arange(n), k * f)]
        step = np.tile(np.arange(1, f + 1), n * k)
        t = rows["frame"].to_numpy()[i]
        yield pl.DataFrame({
            "scene": rows["scene"].to_numpy()[i], "agent": rows["agent"].to_numpy()[i],
            "source_id": rows["source_id"].to_numpy()[i], "t_frame": t, "mode": np.tile(np.repeat(np.arange(k), f), n),
            "step": step, "frame": t + step, "time_s": (t + step) / reader.rate_hz,
            "x": xy[..., 0].reshape(-1), "y": xy[..., 1].reshape(-1), "probability": np.repeat(prob.reshape(-1), f),
        }, schema=PREDICTION_SCHEMA)


def write_predictions(reader: ShardReader, predict: Predict, output: Path, meta: dict | None = None,
                      batch_size: int = 256) -> PredictResult:
    """Stream :func:`iter_predictions` into the Parquet file ``output``, which appears only when complete."""
    rows = targets = modes = steps = 0
    stream = store.ParquetStream(Path(output), key="predictions", meta=meta)
    try:
        with stream:
            for part in iter_predictions(reader, predict, batch_size):
                stream.write(part)
                n = part.height
                steps = int(part["step"].max()) if n else steps
                modes = int(part["mode"].max()) + 1 if n else modes
                rows, targets = rows + n, targets + n // max(1, modes * steps)
    except BaseException:
        stream.tmp.unlink(missing_ok=True)
        raise
    return PredictResult(Path(output), rows, targets, modes, steps)


def predict_folder(reader: ShardReader, model: MFTraj, dev: torch.device, progress: bool = False,
                   batch_size: int = 256) -> pl.DataFrame:
    """Predictions for every sample of a preprocessed folder, in the scene frame, as one table in memory
    (:func:`write_predictions` streams them to a file instead)."""
    predict = model_predictor(model, dev, probabilities=True)  # full precision, as in run_predict
    return pl.concat(list(iter_predictions(reader, predict, batch_size)))

