"""The INTERACTION adapter: the prediction challenge's cases (or cuts of the recordings) -> canonical scenes.

This module owns INTERACTION's two raw layouts (columns in :mod:`mftraj.pipeline.formats`,
sources in ``docs/datasets.md``), both 10 Hz and in metres:

* the prediction challenge's CSVs, one per location and split (``train/<location>_train.csv``,
  ``val/<location>_val.csv``, ``test_*/<location>_obs.csv``), each holding many 4 s cases told
  apart by ``case_id`` (written as a float). A case is one scene, ``<file stem>-<case_id>``, split
  by its folder. Test files hold the 10 observed frames only and mark the targets in
  ``track_to_predict`` and the ego vehicle in ``interesting_agent``;
* the recordings, ``recorded_trackfiles/<location>/vehicle_tracks_NNN.csv`` with their
  ``pedestrian_tracks_NNN.csv`` beside them: each recording is cut into consecutive cases of 40
  frames from its first frame (1-40, 41-80, ... where it starts at 1), scene ``<location>-NNN-<kkkk>``.
  They sit in no split folder, so they need ``--split ordered``; neighbouring cuts share road
  users, so that split is for exploration only (the challenge's train/val folders are the protocol).

Within a case, ``frame`` = frame_id minus the case's first frame (challenge) or ``(frame_id -
first) % 40`` (recordings, ``first`` the recording's first frame_id); the prediction time is frame 9, the 10th of the 1 s history. Track ids are
not unique across vehicles and pedestrians (``P1``), so ``agent`` is the rank of track_id within
the case and ``source_id`` keeps it. The targets (role ``agent``): where a file has
``track_to_predict``, its tracks marked 1 except the ``interesting_agent`` (the ego, role ``av``,
which the challenge leaves out of its metrics); elsewhere every car seen at all 40 frames of its
case, the rule the challenge states for its own targets ("all target agents are fully observable
in the 1+3 seconds; only vehicles are selected"). vx, vy, psi_rad, length and width are not read.
No real INTERACTION rows are in this repository (its licence forbids it).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path, PurePosixPath

import polars as pl

from ...config import ConfigError, ParseConfig
from ..formats import INTERACTION_RATE_HZ
from ..rawio import SceneRef, raise_at_row, read_csv_checked, walk_raw
from ..schema import InputError, conform, frame_time, validate_tracks

RATE_HZ = INTERACTION_RATE_HZ
DATASET = "interaction"
CASE_STEPS = 40  # 1 s observed + 3 s predicted at 10 Hz
# the challenge's two agent_type values; the recordings' README names trucks too
TYPES = {"car": "car", "truck": "truck", "pedestrian/bicycle": "pedestrian"}
VEHICLE_PREFIX, PEDESTRIAN_PREFIX = "vehicle_tracks_", "pedestrian_tracks_"
_F, _I, _S = pl.Float64(), pl.Int64(), pl.String()
# What is read of each layout; the other columns are ignored (and reported). track_id is text:
# the recordings' pedestrians are P1, P2, ...
CASES = {"case_id": _F, "track_id": _S, "frame_id": _I, "agent_type": _S, "x": _F, "y": _F}
RECORDED = {k: v for k, v in CASES.items() if k != "case_id"}
FLAGS = ("track_to_predict", "interesting_agent")
LABELS = {"vehicle": "INTERACTION vehicle tracks", "pedestrian": "INTERACTION pedestrian tracks"}


def _label(path: Path, layout: str) -> str:
    """What a file should be, for messages: its data manifest's name (a case file's split from its name)."""
    if layout != "cases":
        return LABELS[layout]
    kind = "test" if path.stem.endswith("_obs") else "val" if path.stem.endswith("_val") else "train"
    return f"INTERACTION {kind} cases"


def _check_rate(cfg: ParseConfig) -> None:
    if cfg.rate_hz is not None and cfg.rate_hz != RATE_HZ:
        raise ConfigError(f"INTERACTION is read at its {RATE_HZ:g} Hz only, not rate_hz={cfg.rate_hz}")


def _header(path: Path) -> list[str]:
    with open(path, "rb") as fh:
        line = fh.readline().decode("utf-8", "replace")
    return line.removeprefix("\ufeff").strip().split(",")


def _column(path: Path, name: str, dtype: pl.DataType) -> pl.Series:
    """One column of a CSV (the listing reads no more)."""
    try:
        return pl.read_csv(path, columns=[name], schema_overrides={name: dtype})[name]
    except (pl.exceptions.PolarsError, OSError) as e:
        raise InputError(f"{path}: cannot read column {name} ({str(e).splitlines()[0]})") from None


def list_scenes(raw_dir: Path, cfg: ParseConfig) -> list[SceneRef]:
    """The cases of every INTERACTION CSV under ``raw_dir`` (recursive, hidden entries skipped).

    A challenge CSV (its header starts with ``case_id``) gives one scene per distinct case_id,
    ``SceneRef(<stem>-<case>, (file,), (case,))``; a ``vehicle_tracks_NNN.csv`` one per 40 frames,
    ``SceneRef(<folder>-NNN-<k>, (vehicle file[, pedestrian file]), (k,))``. Reads one column.
    """
    _check_rate(cfg)
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise InputError(f"{raw_dir}: raw folder does not exist")
    files = [PurePosixPath(f) for f in walk_raw(raw_dir)]
    present = set(files)
    refs: list[SceneRef] = []
    for f in files:
        if f.suffix != ".csv" or f.name.startswith(PEDESTRIAN_PREFIX):
            continue
        path = raw_dir / f
        if f.name.startswith(VEHICLE_PREFIX):
            ped = f.with_name(PEDESTRIAN_PREFIX + f.name[len(VEHICLE_PREFIX):])
            frames = _column(path, "frame_id", _I)
            if present.intersection([ped]):
                frames = pl.concat([frames, _column(raw_dir / ped, "frame_id", _I)])
            first, last = frames.min(), frames.max()
            if last is None or first < 0:  # one scene, whose read names the empty file or bad row
                first = last = 0
            number = f.stem[len(VEHICLE_PREFIX):]
            members = (f.as_posix(),) + ((ped.as_posix(),) if ped in present else ())
            # k zero-padded: the scenes sort in time order (--split ordered cuts that order)
            refs += [SceneRef(f"{f.parent.name or 'recording'}-{number}-{k:04d}", members, (k,))
                     for k in range((last - first) // CASE_STEPS + 1)]
        elif _header(path)[:1] == ["case_id"]:
            cases = _column(path, "case_id", _F).drop_nulls().unique().sort()
            refs += [SceneRef(f"{f.stem}-{int(c)}", (f.as_posix(),), (int(c),)) for c in cases if c == int(c)]
    if not refs:
        raise InputError(f"{raw_dir}: no INTERACTION files (challenge CSVs starting with case_id, or "
                         f"vehicle_tracks_NNN.csv) among {len(files)} files")
    names = Counter(r.name for r in refs)
    clash = sorted(n for n, k in names.items() if k > 1)
    if clash:
        raise InputError(f"{raw_dir}: two files give the scene name {clash[0]!r}; rename one")
    return sorted(refs, key=lambda r: r.name)


def _read_file(path: Path, layout: str, extra: list[str]) -> pl.DataFrame:
    """One raw file checked, with its ``row``, a ``case`` column and the target flags (0 if absent)."""
    header = _header(path)
    schema = dict(CASES if layout == "cases" else RECORDED)
    schema.update({f: _F for f in FLAGS if f in header})
    df = read_csv_checked(path, schema, _label(path, layout), ignored=extra).with_row_index("row")
    raise_at_row(path, df, ~pl.col("agent_type").is_in(list(TYPES)), "agent_type",
                 "unknown agent_type {value!r} (expected car, truck or pedestrian/bicycle)")
    for col in ("x", "y"):
        raise_at_row(path, df, ~pl.col(col).is_finite(), col, "{value} is not a finite number")
    for col in FLAGS:
        if col in df.columns:
            raise_at_row(path, df, ~pl.col(col).is_in([0.0, 1.0]), col, "{value} is not 0 or 1")
        else:
            df = df.with_columns(pl.lit(0.0).alias(col))
    if layout == "cases":
        raise_at_row(path, df, pl.col("case_id") != pl.col("case_id").floor(), "case_id", "{value} is not a whole number")
        return df.with_columns(case=pl.col("case_id").cast(pl.Int64), frame=pl.col("frame_id"))
    raise_at_row(path, df, pl.col("frame_id") < 0, "frame_id", "frame {value} < 0")
    return df


def _load(raw_dir: Path, files: tuple[str, ...], extra: dict[str, list[str]]) -> pl.DataFrame:
    """The checked rows of one challenge file or one recording's files, with ``case`` and (for
    recordings) ``frame`` columns; the columns not read are added to ``extra`` by file label."""
    paths = [Path(raw_dir) / f for f in files]
    if len(files) == 1 and not PurePosixPath(files[0]).name.startswith(VEHICLE_PREFIX):
        layouts = ["cases"]
    else:
        layouts = ["vehicle", "pedestrian"][: len(paths)]
    parts = []
    for i, (p, lay) in enumerate(zip(paths, layouts)):
        cols: list[str] = []
        parts.append(_read_file(p, lay, cols).with_columns(file=pl.lit(i, pl.Int32)))
        if cols:
            extra[_label(p, lay)] = cols
    df = pl.concat(parts, how="diagonal_relaxed") if len(parts) > 1 else parts[0]
    if layouts[0] != "cases":
        # cut from the recording's first frame: the devkit's files count from 1, its README from 0
        rel = pl.col("frame_id") - pl.col("frame_id").min()
        df = df.with_columns(case=rel // CASE_STEPS, frame=rel % CASE_STEPS)
    return df


def _cases_table(rows: pl.DataFrame, scene_of: dict[int, str], path: Path) -> tuple[pl.DataFrame, pl.DataFrame]:
    """The canonical rows of the cases ``scene_of`` names (case -> scene), and per scene its
    distinct frames and the duplicated (track, frame) rows dropped (the first is kept).

    One pass over all the cases of a file: per-case queries cost milliseconds each, and a
    challenge file holds thousands of cases."""
    rows = rows.filter(pl.col("case").is_in(list(scene_of)))
    missing = sorted(set(scene_of) - set(rows["case"].unique().to_list()))
    if missing:
        raise InputError(f"{path}: no rows of case {missing[0]}")
    first = pl.struct("case", "track_id", "frame_id").is_first_distinct()
    dups = rows.filter(~first).group_by("case").len("n_dup")
    rows = rows.filter(first)
    if "case_id" in rows.columns:  # challenge cases: frames from each case's first one
        rows = rows.with_columns(start=pl.col("frame_id").min().over("case")).with_columns(
            frame=pl.col("frame_id") - pl.col("start"))
        hit = rows.filter(pl.col("frame") >= CASE_STEPS).head(1)
        if hit.height:
            raise InputError(f"{path}: line {hit['row'][0] + 2}, column frame_id: frame_id {hit['frame_id'][0]} is past "
                             f"the {CASE_STEPS} frames of case {hit['case'][0]}, which starts at frame_id "
                             f"{hit['start'][0]}")
    full = pl.col("frame").n_unique().over("case", "track_id") == CASE_STEPS
    flagged = pl.col("track_to_predict").max().over("case") > 0
    ego = pl.col("interesting_agent") == 1
    # the test files mark their targets; in train / val / recordings: every car seen at all 40 frames
    role = (pl.when(flagged & ego).then(pl.lit("av"))
            .when(flagged & (pl.col("track_to_predict") == 1)).then(pl.lit("agent"))
            .when(~flagged & full & (pl.col("agent_type") == "car")).then(pl.lit("agent"))
            .otherwise(pl.lit("other")))  # fmt: skip
    frame = pl.col("frame").cast(pl.Int64)
    out = rows.select(
        dataset=pl.lit(DATASET),
        scene=pl.col("case").replace_strict(scene_of, return_dtype=pl.String),
        agent=(pl.col("track_id").rank("dense").over("case") - 1).cast(pl.Int64),
        source_id=pl.col("track_id"),
        frame=frame,
        t=frame_time(frame, RATE_HZ),
        x=pl.col("x"),
        y=pl.col("y"),
        agent_type=pl.col("agent_type").replace_strict(TYPES, return_dtype=pl.String),
        role=role,
    )
    per = (rows.group_by("case").agg(frames=pl.col("frame").n_unique())
           .join(dups, on="case", how="left").with_columns(pl.col("n_dup").fill_null(0)))
    return out, per.with_columns(scene=pl.col("case").replace_strict(scene_of, return_dtype=pl.String))


def read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig) -> tuple[pl.DataFrame, dict]:
    """One case as the canonical table, and its stats (see :func:`read_scenes`)."""
    table, stats = read_scenes(raw_dir, [ref], cfg)
    return table, stats[ref.name]


def read_scenes(raw_dir: Path, refs: list[SceneRef], cfg: ParseConfig) -> tuple[pl.DataFrame, dict[str, dict]]:
    """Many cases at once, each file read once: the canonical tables concatenated in order, and
    each case's stats (``frames``: distinct frames, 40 or 10 in the challenge's files,
    ``duplicates_dropped``, and ``ignored_columns`` where the files have columns not read).

    Raises
    ------
    InputError
        one line naming the file and, where it applies, the line and column: missing columns,
        non-numeric or empty fields, an unknown agent_type, NaN or infinite x/y, a case_id that is
        not a whole number, target flags other than 0/1, a negative frame_id (recordings) or one more than
        40 frames after its case's first (challenge).
    """
    _check_rate(cfg)
    if not refs:
        return pl.DataFrame(), {}
    groups: dict[tuple[str, ...], dict[int, str]] = {}
    for ref in refs:
        groups.setdefault(ref.files, {})[ref.select[0]] = ref.name
    parts, stats = [], {}
    for files, scene_of in groups.items():
        extra: dict[str, list[str]] = {}
        path = Path(raw_dir) / files[0]
        out, per = _cases_table(_load(raw_dir, files, extra), scene_of, path)
        parts.append(validate_tracks(conform(out), str(path)))
        for scene, n_frames, n_dup in per.select("scene", "frames", "n_dup").iter_rows():
            stats[scene] = {"frames": n_frames, "duplicates_dropped": n_dup} | (
                {"ignored_columns": extra} if extra else {})
    table = pl.concat(parts)
    order = [r.name for r in refs]
    if len(groups) > 1 or order != sorted(order):  # the scenes in the order of refs, as read_scene on each gives
        rank = {name: i for i, name in enumerate(order)}
        table = table.sort(pl.col("scene").replace_strict(rank, return_dtype=pl.Int64), "agent", "frame")
    return table, {name: stats[name] for name in order}
