"""The ``trajnet`` adapter: one TrajNet / ETH-UCY text file -> one canonical scene.

The format: one line per (frame, pedestrian), four whitespace-separated numbers ``frame ped x y``
(ETH and UCY write them as floats: ``780.0	1.0	8.46	3.59``), no header, positions in metres,
an annotation every ``--trajnet-frame-step`` frame ids (10 video frames at 25 fps: 2.5 Hz). The
contract is the one of every mftraj adapter (``mftraj.pipeline.adapters``): ``RATE_HZ``,
``list_scenes`` and ``read_scene``, returning the canonical table checked by
``schema.validate_tracks``; bad input raises ``InputError`` naming the file, line and column.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path, PurePosixPath

import numpy as np
import polars as pl
from mftraj.config import ConfigError, ParseConfig
from mftraj.pipeline.rawio import SceneRef, walk_raw
from mftraj.pipeline.schema import InputError, conform, frame_time, validate_tracks

RATE_HZ = 2.5
DATASET = "trajnet"
COLUMNS = ("frame", "ped", "x", "y")


def list_scenes(raw_dir: Path, cfg: ParseConfig) -> list[SceneRef]:
    """One scene per ``*.txt`` under ``raw_dir`` (recursive, hidden entries skipped), named by its stem."""
    if cfg.rate_hz is not None and cfg.rate_hz != RATE_HZ:
        raise ConfigError(f"trajnet is read at its {RATE_HZ:g} Hz annotation rate only, not rate_hz={cfg.rate_hz}")
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise InputError(f"{raw_dir}: raw folder does not exist")
    rels = [PurePosixPath(f) for f in walk_raw(raw_dir) if f.endswith(".txt")]
    if not rels:
        raise InputError(f"{raw_dir}: no TrajNet files (*.txt)")
    clash = sorted(s for s, n in Counter(r.stem for r in rels).items() if n > 1)
    if clash:
        raise InputError(f"{raw_dir}: two files give the scene name {clash[0]!r}; rename one")
    return sorted((SceneRef(r.stem, (r.as_posix(),)) for r in rels), key=lambda s: s.name)


def _numbers(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The file's rows as an (N, 4) float array and each row's line number; a line that is not four
    numbers is an InputError (blank lines are skipped)."""
    rows, lines = [], []
    for i, line in enumerate(path.read_text("utf-8").splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 4:
            raise InputError(f"{path}: line {i}: {len(fields)} fields, expected 4 ({' '.join(COLUMNS)})")
        try:
            rows.append([float(v) for v in fields])
            lines.append(i)
        except ValueError:
            col = next(c for c, v in zip(COLUMNS, fields) if not _is_number(v))
            raise InputError(f"{path}: line {i}, column {col}: {fields[COLUMNS.index(col)]!r} is not a number") from None
    if not rows:
        raise InputError(f"{path}: no rows")
    return np.asarray(rows, dtype=np.float64), np.asarray(lines)


def _is_number(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig) -> tuple[pl.DataFrame, dict]:
    """The scene of ``ref``: ``frame`` = (frame id - the file's first) / frame step, ``agent`` = ped id,
    every agent a ``pedestrian`` with role ``other``; no lane or size."""
    path = Path(raw_dir) / ref.files[0]
    opts = cfg.options
    a, lines = _numbers(path)
    line = lambda k: int(lines[k])  # noqa: E731
    bad = ~np.isfinite(a)
    if bad.any():
        k, c = np.argwhere(bad)[0]
        raise InputError(f"{path}: line {line(k)}, column {COLUMNS[c]}: {a[k, c]} is not finite")
    steps = (a[:, 0] - a[:, 0].min()) / opts.trajnet_frame_step
    off = np.flatnonzero(steps != np.round(steps))
    if off.size:
        raise InputError(f"{path}: line {line(off[0])}, column frame: {a[off[0], 0]:g} is not on the grid of every "
                         f"{opts.trajnet_frame_step} frame ids (--trajnet-frame-step)")
    ids = a[:, 1]
    if (ids != np.round(ids)).any():
        k = int(np.flatnonzero(ids != np.round(ids))[0])
        raise InputError(f"{path}: line {line(k)}, column ped: {ids[k]:g} is not an integer id")
    df = pl.DataFrame({"frame": np.round(steps).astype(np.int64), "agent": ids.astype(np.int64),
                       "x": a[:, 2] * opts.trajnet_scale, "y": a[:, 3] * opts.trajnet_scale})
    dup = df.select(pl.struct("agent", "frame").is_duplicated()).to_series()
    if dup.any():
        k = int(dup.arg_true()[0])
        raise InputError(f"{path}: line {line(k)}, column frame: pedestrian {df['agent'][k]} has two rows at frame "
                         f"{a[k, 0]:g}")
    out = df.sort("agent", "frame").select(
        pl.lit(DATASET).alias("dataset"), pl.lit(ref.name).alias("scene"), "agent", "frame",
        frame_time(pl.col("frame"), RATE_HZ).alias("t"), "x", "y",
        pl.lit("pedestrian").alias("agent_type"), pl.lit("other").alias("role"))
    return validate_tracks(conform(out), str(path)), {"duplicates_dropped": 0}
