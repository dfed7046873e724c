"""Argoverse 2's released test annotations as the futures of a folder's test split (``--annotations FILE``).

The test scenario files hold the 50 observed steps only; since its evaluation server closed, the
maintainers publish the focal tracks' futures so that anyone scores the test split locally. Their
layout, as the maintainers' evaluation script reads it (github.com/argoverse/av2-api pull request
#324, ``tutorials/mf_eval.py`` at commit b5b82d27, open and not merged into ``main`` when read):
one Parquet file, one row per track, ``scenario_id`` (str), ``track_id`` (str),
``is_focal_track`` (bool) and ``gt_trajectory_x``, ``gt_trajectory_y`` (lists of the 60 future
positions, timesteps 50..109, city frame: the script compares them point for point with
submissions of shape [K, 60, 2] through ``av2.datasets.motion_forecasting.eval.metrics``). Only
the focal rows are scored there, and only they are read here.

:class:`AnnotatedReader` is a :class:`~mftraj.model.reader.ShardReader` whose test samples take
their ``fut`` / ``fut_mask`` from that file, turned into the target's frame with the same
arithmetic as the reader's own futures, so every scorer (a run, a predictions file, the
baselines) scores against them unchanged. A focal row with a missing or non-finite point is
refused rather than masked: the source does not say how a partly observed focal track appears.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from ..pipeline.schema import InputError
from .reader import ShardReader

COLUMNS = {"scenario_id": pl.String, "track_id": pl.String, "is_focal_track": pl.Boolean,
           "gt_trajectory_x": pl.List(pl.Float64), "gt_trajectory_y": pl.List(pl.Float64)}
FIRST_STEP, STEPS = 50, 60  # the annotations' first timestep and their length (AV2_SCENARIO_PRED_TIMESTEPS)


def read_annotations(path: Path, reader: ShardReader) -> tuple[np.ndarray, np.ndarray]:
    """``(pos, gt)``: each sample's row in ``gt`` (-1: not a test sample) and the focal futures ``gt``
    [N_test, 60, 2] of the test samples, in the city frame; or a one-line :class:`InputError` naming
    the file and the first offending row (missing column, bad point, duplicate or extra focal track)
    or the first test sample without one."""
    path = Path(path)
    if reader.dataset != "argoverse2":
        raise InputError(f"{path}: test annotations are Argoverse 2's; {reader.out_dir} holds {reader.dataset}")
    if not path.is_file():
        raise InputError(f"{path}: no such annotations file")
    try:
        schema = pl.read_parquet_schema(path)
    except Exception as e:  # polars raises several kinds for a file that is not Parquet
        raise InputError(f"{path}: not a Parquet file ({str(e).splitlines()[0]})") from None
    missing = [c for c in COLUMNS if c not in schema]
    if missing:
        raise InputError(f"{path}: no column {', '.join(missing)} (Argoverse 2 test annotations have "
                         f"{', '.join(COLUMNS)}; see docs/predictions.md)")
    try:
        ann = pl.read_parquet(path, columns=list(COLUMNS)).with_row_index("row").cast(COLUMNS)
    except pl.exceptions.PolarsError as e:
        raise InputError(f"{path}: columns not of the types {COLUMNS} ({str(e).splitlines()[0]})") from None
    ann = ann.filter(pl.col("is_focal_track").fill_null(False))
    for c in ("gt_trajectory_x", "gt_trajectory_y"):
        n = ann[c].list.len().fill_null(0)
        ok = (n == STEPS) & ann[c].list.eval(pl.element().is_finite().fill_null(False)).list.all().fill_null(False)
        if not ok.all():
            r = int(ann["row"].filter(~ok)[0])
            raise InputError(f"{path}: row {r}: {c} must hold {STEPS} finite positions (timesteps "
                             f"{FIRST_STEP}..{FIRST_STEP + STEPS - 1}); a partly observed focal track is not supported")
    dup = ann.filter(~pl.struct("scenario_id", "track_id").is_first_distinct())
    if dup.height:
        raise InputError(f"{path}: row {dup['row'][0]}: a second row for focal track {dup['track_id'][0]!r} of "
                         f"scenario {dup['scenario_id'][0]!r}")
    test = reader.indices("test")
    # the test samples' targets and their source ids (the folder's one lookup, read chunk by chunk)
    samples = reader.target_tracks(test).select("i", "scene", "agent", "source_id").join(
        pl.DataFrame({"i": test.astype(np.int64)}).with_row_index("pos"), on="i", how="inner").sort("pos")
    got = samples.join(ann, left_on=["scene", "source_id"], right_on=["scenario_id", "track_id"], how="left",
                       maintain_order="left")
    lacking = got.filter(pl.col("row").is_null())
    if lacking.height:
        s = lacking.row(0, named=True)
        raise InputError(f"{path}: no focal track {s['source_id']!r} for test scenario {s['scene']!r} (the first of "
                         f"{lacking.height} of the {len(test)} test samples)")
    extra = ann.join(samples, left_on=["scenario_id", "track_id"], right_on=["scene", "source_id"], how="anti")
    if extra.height:
        r = extra.sort("row").row(0, named=True)
        raise InputError(f"{path}: row {r['row']}: focal track {r['track_id']!r} of scenario {r['scenario_id']!r} "
                         f"is not a test sample of {reader.out_dir}")
    gt = np.stack([np.stack(got[c].to_list()) if got.height else np.zeros((0, STEPS))
                   for c in ("gt_trajectory_x", "gt_trajectory_y")], axis=-1)
    pos = np.full(reader.n_samples, -1, dtype=np.int64)
    pos[test] = np.arange(len(test))
    return pos, gt


class AnnotatedReader(ShardReader):
    """A folder's reader whose test samples are scored against Argoverse 2's released annotations."""

    def __init__(self, out_dir: Path, annotations: Path, **kwargs):
        super().__init__(out_dir, **kwargs)
        self.annotations = Path(annotations)
        self._pos, self._gt = read_annotations(self.annotations, self)

    def batch(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`ShardReader.batch`, with ``fut`` / ``fut_mask`` of the test samples from the annotations."""
        b = super().batch(idx)
        p = self._pos[np.asarray(idx, dtype=np.int64)]
        rows = np.flatnonzero(p >= 0)
        if len(rows) == 0:
            return b
        F = self.protocol.future
        j = np.asarray(self.a["s_t"])[b["index"][rows]][:, None] + 1 + np.arange(F) - FIRST_STEP  # [R, F]
        ok = (j >= 0) & (j < STEPS)
        g = self._gt[p[rows][:, None], np.clip(j, 0, STEPS - 1)]  # [R, F, 2]
        o, c, s = b["origin"][rows][:, None], b["rotation"][rows, 0, 0][:, None], b["rotation"][rows, 1, 0][:, None]
        px, py = g[..., 0] - o[..., 0], g[..., 1] - o[..., 1]
        # the reader's own arithmetic (mftraj.model.reader._gather), so the truth is the same float32 values
        fut = np.stack([px * c + py * s, -px * s + py * c], axis=-1)
        b["fut"][rows] = np.where(ok[..., None], fut, 0.0).astype(np.float32)
        b["fut_mask"][rows] = ok
        return b


def open_reader(out_dir: Path, annotations: Path | None = None, **kwargs) -> ShardReader:
    """The folder's reader; with ``annotations``, one whose test split is scored against them.
    ``kwargs``: :class:`~mftraj.model.reader.ShardReader`'s (a run's variant and statistics)."""
    return AnnotatedReader(out_dir, annotations, **kwargs) if annotations else ShardReader(out_dir, **kwargs)
