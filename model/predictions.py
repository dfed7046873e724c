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
from .evaluate import EvaluateResult, default_split, report_name, run_evaluate
from .reader import ShardReader

ARGOVERSE = tuple(name for name, spec in DATASET_REGISTRY.items() if spec.scenario)  # one sample per scenario
VALUE_COLUMNS = {"mode": pl.Int64, "step": pl.Int64, "x": pl.Float64, "y": pl.Float64, "probability": pl.Float64}


def reader_source_ids(reader: ShardReader) -> pl.DataFrame:
    """(scene, agent) -> the dataset's own id (Argoverse TRACK_ID, NGSIM Vehicle_ID) of every sample's
    target: :meth:`~mftraj.model.reader.ShardReader.target_tracks`, one row per target."""
    return reader.target_tracks().select("scene", "agent", "source_id").unique(["scene", "agent"], maintain_order=True)


def target_column(dataset: str) -> str:
    """The file's column naming a sample's target: ``source_id`` for Argoverse, ``agent`` for highway data
    and Waymo Open Motion (whose integer track ids are the agents: its tables have no ``source_id``)."""
    return "source_id" if dataset in ARGOVERSE and not DATASET_REGISTRY[dataset].agent_ids else "agent"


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


def _columns(path: Path, dataset: str) -> dict:
    """The columns scored and their types, checked against the file's schema."""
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
    for c, dt in want.items():
        kind_ok = schema[c].is_numeric() if dt != pl.String else schema[c] in (pl.String, pl.Categorical)
        if not kind_ok or (dt == pl.Int64 and not schema[c].is_integer()):
            raise InputError(f"{path}: column {c} is {schema[c]}, expected {dt}")
    return want


def _chunks(path: Path, want: dict, rows: int):
    """The file's scored columns, ``rows`` rows at a time in the file's order, with a ``row`` index (0-based)."""
    start = 0
    for df in store.parquet_chunks(path, list(want), rows):
        yield df.with_row_index("row", offset=start).with_columns(pl.col(c).cast(dt) for c, dt in want.items())
        start += df.height


def _row_checks(df: pl.DataFrame, want: dict, tg: pl.DataFrame, target: str, F: int, folder: Path):
    """``df`` joined to the targets, and each per-row refusal in the order it is reported, as (the
    condition of its rows, the message of one). A file's error is the first refusal with a row, at its first row."""
    checks = []
    for c in want:
        col = pl.col("_target" if c == target else c)  # read after the join, which renames the target's column
        nan = col.is_nan() if want[c] == pl.Float64 else pl.lit(False)
        checks.append((col.is_null() | nan, lambda r, c=c: f"{c} is missing (null or NaN)"))
    for c in ("x", "y", "probability"):
        checks.append((~pl.col(c).is_finite(), lambda r, c=c: f"{c} is not finite ({r[c]})"))
    for c in ("x", "y"):  # held at float32 as the truth is: a finite float64 beyond its range turns to inf there
        checks.append((pl.col(c).cast(pl.Float32).is_infinite(),
                       lambda r, c=c: f"{c} is {r[c]!r}, finite but not at float32, at which positions are held "
                                      f"and scored (|{c}| must stay below {F32_MAX:.4g})"))
    checks.append(((pl.col("probability") < 0) | (pl.col("probability") > 1),
                   lambda r: f"probability {r['probability']} is not in [0, 1]"))
    checks.append((pl.col("agent").is_null(),
                   lambda r: f"{target} {r['_target']!r} of scene {r['scene']!r} is not a target in {folder} "
                             "(an extra sample)"))
    checks.append(((pl.col("t_frame") < pl.col("f0")) | (pl.col("t_frame") > pl.col("f1")),
                   lambda r: f"t_frame {r['t_frame']} lies outside frames {r['f0']}..{r['f1']} of {target} "
                             f"{r['_target']!r} in scene {r['scene']!r} (an extra sample)"))
    checks.append(((pl.col("step") < 1) | (pl.col("step") > F) | (pl.col("mode") < 0),
                   lambda r: f"mode {r['mode']}, step {r['step']}: modes count from 0, steps from 1 to {F}"))
    df = df.rename({target: "_target"}).join(tg, on=["scene", "_target"], how="left", maintain_order="left")
    return df, checks


def _targets(reader: ShardReader, samples: pl.DataFrame, path: Path, want: dict, rows: int) -> pl.DataFrame:
    """(scene, agent) of every track the file names, its id as the file names it (``_target``) and
    its first and last frame: the samples' targets (``samples``, from
    :meth:`~mftraj.model.reader.ShardReader.target_tracks`), and the other tracks of the folder that
    the file names (predictions of an agent no sample targets are not scored, but they are not
    extra samples either). Those are found by a first pass over the file's two key columns and read
    chunk by chunk from the tracks of their scenes only: no whole tracks table is ever held."""
    target = target_column(reader.dataset)
    tg = samples.unique(["scene", "agent"], maintain_order=True).select(
        "scene", "agent", pl.col(target).alias("_target"), "f0", "f1")
    keys = {"scene": want["scene"], target: want[target]}
    others = []
    for df in store.parquet_chunks(path, list(keys), rows):
        df = df.with_columns(pl.col(c).cast(dt) for c, dt in keys.items()).rename({target: "_target"}).drop_nulls()
        others.append(df.unique().join(tg, on=["scene", "_target"], how="anti"))
    others = pl.concat(others).unique() if others else pl.DataFrame()
    if not others.height:
        return tg
    found = []
    for c in reader.manifest.chunks:  # only the scenes of those targets, four columns
        part = (pl.scan_parquet(c.path(reader.out_dir, "tracks")).select("scene", "agent", "source_id", "frame")
                .filter(pl.col("scene").is_in(others["scene"].unique().to_list()))
                .group_by("scene", "agent").agg(pl.col("source_id").first(), f0=pl.col("frame").min(),
                                                f1=pl.col("frame").max())
                .select("scene", "agent", pl.col(target).alias("_target"), "f0", "f1").collect())
        found.append(part.join(others, on=["scene", "_target"], how="semi"))
    return pl.concat([tg, *found]).unique(["scene", "_target"], maintain_order=True)


F32_MAX = float(np.finfo(np.float32).max)
# the farthest a first predicted step may lie from the target's position at t: one step at MAX_SPEED_MS
# plus FRAME_SLACK_M. A file in another frame (the target's own, most often) misses it by far more
MAX_SPEED_MS, FRAME_SLACK_M = 70.0, 10.0
CHUNK_ROWS = 1 << 16  # file rows read at once: ~3 MB of them, ~150 MB at most with their joins
NONE = np.iinfo(np.int64).max  # "no row yet"


def _first_rows(keys: np.ndarray, rows: np.ndarray, into: np.ndarray) -> None:
    """``into[key]``: the lowest row of each key, given ``rows`` increasing (the file's order)."""
    u, i = np.unique(keys, return_index=True)
    into[u] = np.minimum(into[u], rows[i])


def _check_frame(path: Path, reader: ShardReader, idx: np.ndarray, step1: np.ndarray, first: np.ndarray) -> None:
    """Refuse a file whose first predicted steps ``step1`` [n, K, 2] do not lie near the targets'
    positions at t (``first``: each sample's first row, for the message): its positions are not in the
    scene's frame, which scores as errors of kilometres rather than as a mistake."""
    origin = reader.origins(idx)
    gap = np.linalg.norm(step1 - origin[:, None], axis=-1).min(1)  # the nearest of the sample's modes
    bound = FRAME_SLACK_M + MAX_SPEED_MS / reader.rate_hz
    far = gap > bound
    if not far.any():
        return
    j = int(np.flatnonzero(far)[np.argmin(first[far])])
    frame = "the city frame" if reader.dataset in ARGOVERSE else "the canonical road frame, in metres"
    if np.linalg.norm(step1[j], axis=-1).min() <= bound:  # near (0, 0): relative to the target at t
        cause = ("positions relative to the target (its own frame, origin at its position at t): add that "
                 "position, and rotate back by its heading where that frame is rotated")
    else:
        cause = "positions in another frame or unit, or a t_frame that is not the time they predict from"
    raise _fail(path, int(first[j]), f"the first predicted step of its sample lies {gap[j]:.0f} m from the target's "
                                     f"position at t ({origin[j, 0]:.1f}, {origin[j, 1]:.1f}), farther than one step "
                                     f"can reach ({bound:.0f} m), as in {int(far.sum())} of the {len(gap)} samples; "
                                     f"positions must be in the scene's frame ({frame}, as mftraj predict writes "
                                     f"them); the likely cause: {cause}")


def read_predictions(path: Path, reader: ShardReader, idx: np.ndarray, chunk_rows: int | None = None) -> FilePredictor:
    """The predictor of a predictions file for samples ``idx`` of ``reader``, or a one-line
    :class:`InputError` naming the file and the first offending row.

    Refused: a missing column; a null, NaN or infinite value; a probability outside [0, 1]; a row
    whose target is not in the folder or whose ``t_frame`` lies outside that target's track (an
    extra sample); a step outside 1..F or a negative mode; two rows for one (sample, mode, step);
    a sample of ``idx`` with no rows (a missing sample), or without the same K modes of F steps as
    the others; a mode whose probability differs between its steps; a sample whose probabilities
    sum to 0. Rows of targets and frames of the folder that ``idx`` does not hold (other splits,
    or frames with no future to score) are not scored.

    The file is read ``chunk_rows`` rows at a time (default :data:`CHUNK_ROWS`) and only the scored
    values are kept, so memory is one chunk plus ~30 bytes per scored (sample, mode, step), whatever
    else the file holds; the refusal is the same for any chunk size.
    """
    path, F, ds = Path(path), reader.protocol.future, reader.dataset
    target = target_column(ds)
    want = _columns(path, ds)
    every = reader.target_tracks()
    tg = _targets(reader, every, path, want, chunk_rows or CHUNK_ROWS)
    chosen = pl.DataFrame({"i": np.asarray(idx, dtype=np.int64)}).with_row_index("pos")
    samples = every.select("i", "scene", "agent", "frame").join(chosen, on="i", how="inner").rename(
        {"frame": "t_frame"})
    del every
    n = len(idx)
    # a complete file has K F rows for each of the n samples: a mode beyond rows / (n F) makes some
    # sample short (refused below), so the arrays never hold more modes than the file has rows for
    n_rows, top = pl.scan_parquet(path).select(pl.len(), pl.col("mode").max()).collect().row(0)
    ka = max(1, min(int(top) + 1 if top is not None and top >= 0 else 1, n_rows // (n * F)))
    xy = np.zeros((n, ka, F, 2))
    seen = np.zeros(n * ka * F, bool)
    prob = np.full(n * ka, np.nan)
    mode_first = np.full(n * ka, NONE)  # first row of each (sample, mode)
    varies = np.zeros(n * ka, bool)
    first, count = np.full(n, NONE), np.zeros(n, np.int64)  # first row and rows of each sample
    failed: dict[int, tuple[int, str]] = {}  # refusal -> its first row and message
    dup, k_seen = (NONE, 0, 0), -1
    for chunk in _chunks(path, want, chunk_rows or CHUNK_ROWS):
        chunk, checks = _row_checks(chunk, want, tg, target, F, reader.out_dir)
        # every check's first bad row of the chunk, in one pass over it
        firsts = chunk.select(pl.col("row").filter(cond).first().alias(str(c))
                              for c, (cond, _) in enumerate(checks)).row(0)
        for c, r0 in enumerate(firsts):
            if r0 is not None and c not in failed:  # chunks come in order: its first bad row is the file's
                failed[c] = (r0, checks[c][1](chunk.filter(pl.col("row") == r0).row(0, named=True)))
        if failed:  # refused already; the rest of the file may still hold an earlier refusal
            continue
        got = chunk.join(samples, on=["scene", "agent", "t_frame"], how="inner", maintain_order="left")
        if not got.height:
            continue
        pos, mode, step, row = (got[c].to_numpy().astype(np.int64) for c in ("pos", "mode", "step", "row"))
        _first_rows(pos, row, first)
        count += np.bincount(pos, minlength=n)
        k_seen = max(k_seen, int(mode.max()))
        keep = mode < ka
        pos, mode, step, row = pos[keep], mode[keep], step[keep], row[keep]
        x, y, p = (got[c].to_numpy()[keep] for c in ("x", "y", "probability"))
        cell = (pos * ka + mode) * F + step - 1
        again = np.ones(len(cell), bool)
        again[np.unique(cell, return_index=True)[1]] = False
        again |= seen[cell]
        if again.any():
            j = int(np.flatnonzero(again)[0])
            dup = min(dup, (int(row[j]), int(mode[j]), int(step[j])))
        seen[cell] = True
        xy.reshape(-1, 2)[cell[~again]] = np.stack([x, y], 1)[~again]
        pm = pos * ka + mode
        new = np.flatnonzero(mode_first[pm] == NONE)  # modes first seen in this chunk: their first row, p
        u, i = np.unique(pm[new], return_index=True)
        mode_first[u], prob[u] = row[new[i]], p[new[i]]
        varies[pm[p != prob[pm]]] = True
    if failed:
        row, message = failed[min(failed)]
        raise _fail(path, row, message)
    if dup[0] != NONE:
        raise _fail(path, dup[0], f"a second row for mode {dup[1]}, step {dup[2]} of its sample")
    if (count == 0).any():
        miss = np.flatnonzero(count == 0)
        s = samples.filter(pl.col("pos") == miss[0]).join(tg, on=["scene", "agent"]).row(0, named=True)
        raise InputError(f"{path}: no rows for sample scene {s['scene']!r}, {target} {s['_target']!r}, t_frame "
                         f"{s['t_frame']} (the first of {len(miss)} of the {n} samples scored)")
    k = k_seen + 1
    short = count != k * F
    if short.any():
        j = int(np.flatnonzero(short)[np.argmin(first[short])])
        raise _fail(path, int(first[j]), f"its sample has {count[j]} rows, not {k} modes x {F} steps "
                                         "(every sample needs the same modes, each with every step)")
    if varies.any():
        raise _fail(path, int(mode_first[varies].min()), "the probability of its mode differs between the mode's steps")
    prob = prob.reshape(n, ka)[:, :k]
    zero = prob.sum(1) <= 0
    if zero.any():
        raise _fail(path, int(first[zero].min()), "the probabilities of its sample's modes sum to 0")
    _check_frame(path, reader, idx, xy[:, :k, 0], first)
    pos = np.full(reader.n_samples, -1, dtype=np.int64)
    pos[np.asarray(idx)] = np.arange(n)
    meta = json.loads(store.parquet_metadata(path).get(store.META_FIELD) or "{}")
    return FilePredictor(path, np.asarray(idx), pos, xy[:, :k], prob.copy(),
                         brier_read=meta.get("probabilities") == "brier")


def run_evaluate_predictions(out_dir: Path, predictions: Path, split: str | None = None, name: str | None = None,
                             progress: bool = True, annotations: Path | None = None,
                             probabilities: str = "given", single_guess: str = "most-probable") -> EvaluateResult:
    """Score a predictions file beside the baselines (``OUT_DIR/eval/<name>/``, default
    ``predictions-<stem>-<split>[-annotations-<stem>][-brier][-weighted-mean]``,
    :func:`mftraj.model.evaluate.report_name`); ``single_guess``: see :func:`mftraj.model.evaluate.score`
    (not ``anchor``: a file holds its modes in order of probability, so a model's mode 0 is lost);
    ``annotations``: Argoverse 2's test annotations
    (:mod:`mftraj.model.annotations`); ``probabilities``: see :func:`mftraj.model.evaluate.score`
    (a file written by ``mftraj predict --probabilities brier`` is mapped already: :func:`score` refuses
    it as given, and with ``brier`` leaves its own probabilities as they are while the baselines' are mapped)."""
    if single_guess == "anchor":
        raise ConfigError(f"{predictions}: --single-guess anchor scores a model's mode 0, which a predictions file "
                          "does not keep (its modes are in order of probability); evaluate the run (--run) instead")
    reader = open_reader(out_dir, annotations)
    split = split or default_split(reader)
    idx = reader.indices(split)
    if len(idx) == 0:
        raise InputError(f"{out_dir}: no {split} samples to evaluate")
    predictor = read_predictions(predictions, reader, idx)
    label = f"predictions:{Path(predictions).name}"
    default = report_name(f"predictions-{Path(predictions).stem}", split, annotations=annotations,
                          probabilities=probabilities, single_guess=single_guess)
    return run_evaluate(out_dir, {label: predictor}, split=split, name=name or default, knn_modes=predictor.xy.shape[1],
                        progress=progress, reader=reader, probabilities=probabilities, single_guess=single_guess)
