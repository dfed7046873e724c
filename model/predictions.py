"""Predictions made anywhere, scored like a model trained here (``mftraj evaluate --predictions FILE``).

The file has the layout ``mftraj predict`` writes: one row per target, mode and future step, in
the scene's frame (Argoverse: the city frame; highway data: the canonical road frame of
:mod:`mftraj.pipeline.schema`), with the mode's ``probability`` on each of its rows. This module
reads and checks such a file against a preprocessed folder, maps its rows to the folder's
samples and gives a :data:`mftraj.model.evaluate.Predictor` over them, so that
:func:`mftraj.model.evaluate.score` scores it on the same samples, batches and truth as a run of
``mftraj train``, beside the baselines. It does not predict and runs no stage.

A row's sample is ``(scene, target, t_frame)``: the scene name of the folder (Argoverse: the
scenario id; NGSIM/highD: see :mod:`mftraj.pipeline.schema`), the dataset's own id of the target
(Argoverse: ``source_id``, the TRACK_ID / track_id; highway data: ``agent``, the source's vehicle
id) and the frame of the prediction time t (step s predicts frame ``t_frame + s``). Other columns
(``frame``, ``time_s``, ...) are ignored. Positions go into the target's frame with the batch's
``origin`` and ``rotation`` and are held, as the reader holds the truth, at float32.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from ..config import DATASET_REGISTRY, ConfigError
from ..pipeline.schema import InputError
from ..pipeline.stages import store
from .annotations import open_reader
from .evaluate import EvaluateResult, default_split, run_evaluate
from .reader import ShardReader

ARGOVERSE = tuple(name for name, spec in DATASET_REGISTRY.items() if spec.scenario)  # one sample per scenario
VALUE_COLUMNS = {"mode": pl.Int64, "step": pl.Int64, "x": pl.Float64, "y": pl.Float64, "probability": pl.Float64}


def reader_source_ids(reader: ShardReader) -> pl.DataFrame:
    """(scene, agent) -> the dataset's own id of the agent (Argoverse TRACK_ID, NGSIM Vehicle_ID)."""
    return reader.chunk_tables("tracks", ["scene", "agent", "source_id"]).unique(["scene", "agent"], keep="first",
                                                                                  maintain_order=True)


def target_column(dataset: str) -> str:
    """The file's column naming a sample's target: ``source_id`` for Argoverse, ``agent`` for highway data."""
    return "source_id" if dataset in ARGOVERSE else "agent"


@dataclass(frozen=True)
class FilePredictor:
    """A :data:`~mftraj.model.evaluate.Predictor` over a predictions file: ``batch -> (pred, prob)``.

    ``xy`` [N, K, F, 2] scene-frame positions and ``prob`` [N, K] of the samples ``idx`` (in its
    order); ``pos`` [n_samples] each sample's row in them (-1: not predicted). ``brier_read``: the
    file's metadata says its probabilities are mapped for brier-minFDE already
    (``mftraj predict --probabilities brier``), so :func:`mftraj.model.evaluate.score` does not map them again.
    """

    path: Path
    idx: np.ndarray
    pos: np.ndarray
    xy: np.ndarray
    prob: np.ndarray
    brier_read: bool = False

    def __call__(self, batch: dict) -> tuple[np.ndarray, np.ndarray]:
        p = self.pos[batch["index"]]
        if (p < 0).any():  # read_predictions covered idx: a batch outside it is a caller's mistake
            raise ValueError(f"{self.path}: no predictions for sample {int(batch['index'][p < 0][0])}")
        d = self.xy[p] - batch["origin"][:, None, None, :]
        # scene = origin + local @ rotation.T, and rotation is orthogonal: local = (scene - origin) @ rotation
        local = np.einsum("bkfi,bij->bkfj", d, batch["rotation"])
        return local.astype(np.float32), self.prob[p]


def _fail(path: Path, row: int, what: str) -> InputError:
    return InputError(f"{path}: row {row}: {what}")


def _read(path: Path, dataset: str) -> pl.DataFrame:
    """The columns scored, with a ``row`` index (0-based, the file's order); checked for presence, type and values."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such predictions file")
    target = target_column(dataset)
    want = {"scene": pl.String, target: pl.String if target == "source_id" else pl.Int64, "t_frame": pl.Int64,
            **VALUE_COLUMNS}
    try:
        schema = pl.read_parquet_schema(path)
    except Exception as e:  # polars raises several kinds for a file that is not Parquet
        raise InputError(f"{path}: not a Parquet file ({str(e).splitlines()[0]})") from None
    missing = [c for c in want if c not in schema]
    if missing:
        raise InputError(f"{path}: no column {', '.join(missing)} (a {dataset} predictions file needs "
                         f"{', '.join(want)}; see docs/predictions.md)")
    df = pl.read_parquet(path, columns=list(want)).with_row_index("row")
    for c, dt in want.items():
        kind_ok = schema[c].is_numeric() if dt != pl.String else schema[c] in (pl.String, pl.Categorical)
        if not kind_ok or (dt == pl.Int64 and not schema[c].is_integer()):
            raise InputError(f"{path}: column {c} is {schema[c]}, expected {dt}")
    df = df.with_columns(pl.col(c).cast(dt) for c, dt in want.items())
    for c in want:
        bad = df["row"].filter(df[c].is_null() | (df[c].is_nan() if want[c] == pl.Float64 else False))
        if len(bad):
            raise _fail(path, int(bad[0]), f"{c} is missing (null or NaN)")
    for c in ("x", "y", "probability"):
        bad = df["row"].filter(~df[c].is_finite())
        if len(bad):
            raise _fail(path, int(bad[0]), f"{c} is not finite ({df[c][int(bad[0])]})")
    bad = df["row"].filter((df["probability"] < 0) | (df["probability"] > 1))
    if len(bad):
        raise _fail(path, int(bad[0]), f"probability {df['probability'][int(bad[0])]} is not in [0, 1]")
    return df


def _targets(reader: ShardReader) -> pl.DataFrame:
    """Each (scene, agent) of the folder's tracks, its id as the file names it, and its first and last frame."""
    target = target_column(reader.dataset)
    tracks = reader.chunk_tables("tracks", ["scene", "agent", "source_id", "frame"])
    return tracks.group_by("scene", "agent", maintain_order=True).agg(
        pl.col("source_id").first(), f0=pl.col("frame").min(), f1=pl.col("frame").max()
    ).select("scene", "agent", pl.col(target).alias("_target"), "f0", "f1")


def read_predictions(path: Path, reader: ShardReader, idx: np.ndarray) -> FilePredictor:
    """The predictor of a predictions file for samples ``idx`` of ``reader``, or a one-line
    :class:`InputError` naming the file and the first offending row.

    Refused: a missing column; a null, NaN or infinite value; a probability outside [0, 1]; a row
    whose target is not in the folder or whose ``t_frame`` lies outside that target's track (an
    extra sample); a step outside 1..F or a negative mode; two rows for one (sample, mode, step);
    a sample of ``idx`` with no rows (a missing sample), or without the same K modes of F steps as
    the others; a mode whose probability differs between its steps; a sample whose probabilities
    sum to 0. Rows of targets and frames of the folder that ``idx`` does not hold (other splits,
    or frames with no future to score) are not scored.
    """
    path, F, ds = Path(path), reader.protocol.future, reader.dataset
    target = target_column(ds)
    df = _read(path, ds)
    tg = _targets(reader)
    df = df.rename({target: "_target"}).join(tg, on=["scene", "_target"], how="left", maintain_order="left")
    unknown = df.filter(pl.col("agent").is_null())
    if unknown.height:
        r = unknown.row(0, named=True)
        raise _fail(path, r["row"], f"{target} {r['_target']!r} of scene {r['scene']!r} is not a target in "
                                    f"{reader.out_dir} (an extra sample)")
    outside = df.filter((pl.col("t_frame") < pl.col("f0")) | (pl.col("t_frame") > pl.col("f1")))
    if outside.height:
        r = outside.row(0, named=True)
        raise _fail(path, r["row"], f"t_frame {r['t_frame']} lies outside frames {r['f0']}..{r['f1']} of {target} "
                                    f"{r['_target']!r} in scene {r['scene']!r} (an extra sample)")
    bad = df.filter((pl.col("step") < 1) | (pl.col("step") > F) | (pl.col("mode") < 0))
    if bad.height:
        r = bad.row(0, named=True)
        raise _fail(path, r["row"], f"mode {r['mode']}, step {r['step']}: modes count from 0, steps from 1 to {F}")
    samples = reader.chunk_tables("samples", ["scene", "agent", "frame"]).with_row_index("i")
    chosen = pl.DataFrame({"i": np.asarray(idx, dtype=np.uint32)}).with_row_index("pos")
    samples = samples.join(chosen, on="i", how="inner")
    df = df.join(samples.rename({"frame": "t_frame"}), on=["scene", "agent", "t_frame"], how="inner")
    df = df.sort("row")
    dup = df.filter(~pl.struct("pos", "mode", "step").is_first_distinct())
    if dup.height:
        raise _fail(path, int(dup["row"][0]), f"a second row for mode {dup['mode'][0]}, step {dup['step'][0]} of "
                                              "its sample")
    per = df.group_by("pos").agg(pl.col("row").min(), n=pl.len(), k=pl.col("mode").max() + 1,
                                 p=pl.col("probability").filter(pl.col("step") == pl.col("step").min()).sum())
    missing = chosen.join(per, on="pos", how="anti").sort("pos")
    if missing.height:
        s = samples.filter(pl.col("pos") == missing["pos"][0]).join(tg, on=["scene", "agent"]).row(0, named=True)
        raise InputError(f"{path}: no rows for sample scene {s['scene']!r}, {target} {s['_target']!r}, t_frame "
                         f"{s['frame']} (the first of {missing.height} of the {len(idx)} samples scored)")
    k = int(per["k"].max())
    short = per.filter(pl.col("n") != k * F).sort("row")
    if short.height:
        raise _fail(path, int(short["row"][0]), f"its sample has {short['n'][0]} rows, not {k} modes x {F} steps "
                                                "(every sample needs the same modes, each with every step)")
    varies = df.group_by("pos", "mode").agg(pl.col("row").min(), n=pl.col("probability").n_unique()).filter(
        pl.col("n") > 1).sort("row")
    if varies.height:
        raise _fail(path, int(varies["row"][0]), "the probability of its mode differs between the mode's steps")
    zero = per.filter(pl.col("p") <= 0).sort("row")
    if zero.height:
        raise _fail(path, int(zero["row"][0]), "the probabilities of its sample's modes sum to 0")
    df = df.sort("pos", "mode", "step")
    n = len(idx)
    xy = df.select("x", "y").to_numpy().reshape(n, k, F, 2)
    prob = df["probability"].to_numpy().reshape(n, k, F)[:, :, 0].copy()
    pos = np.full(reader.n_samples, -1, dtype=np.int64)
    pos[np.asarray(idx)] = np.arange(n)
    meta = json.loads(store.parquet_metadata(path).get(store.META_FIELD) or "{}")
    return FilePredictor(path, np.asarray(idx), pos, xy, prob, brier_read=meta.get("probabilities") == "brier")


def run_evaluate_predictions(out_dir: Path, predictions: Path, split: str | None = None, name: str | None = None,
                             progress: bool = True, annotations: Path | None = None,
                             probabilities: str = "given") -> EvaluateResult:
    """Score a predictions file beside the baselines (``OUT_DIR/eval/<name>/``, default
    ``predictions-<stem>[-brier]``); ``annotations``: Argoverse 2's test annotations
    (:mod:`mftraj.model.annotations`); ``probabilities``: see :func:`mftraj.model.evaluate.score`
    (a file written by ``mftraj predict --probabilities brier`` is mapped already: score it as given)."""
    reader = open_reader(out_dir, annotations)
    split = split or default_split(reader)
    idx = reader.indices(split)
    if len(idx) == 0:
        raise InputError(f"{out_dir}: no {split} samples to evaluate")
    predictor = read_predictions(predictions, reader, idx)
    if predictor.brier_read and probabilities != "brier":
        raise ConfigError(f"{predictions}: its probabilities are mapped for brier-minFDE (mftraj predict "
                          "--probabilities brier); score it with --probabilities brier, which reads the baselines' "
                          "the same way and the file's as they are")
    label = f"predictions:{Path(predictions).name}"
    default = f"predictions-{Path(predictions).stem}" + ("" if probabilities == "given" else f"-{probabilities}")
    return run_evaluate(out_dir, {label: predictor}, split=split, name=name or default, knn_modes=predictor.xy.shape[1],
                        progress=progress, reader=reader, probabilities=probabilities)
