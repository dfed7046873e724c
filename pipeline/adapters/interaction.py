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


def _load(raw_dir: Path, ref: SceneRef, cache: dict, extra: dict[str, list[str]]) -> dict[int, pl.DataFrame]:
    """The rows of ``ref``'s files by case (read once per file for many refs), with a ``file`` column."""
    key = ref.files
    if key not in cache:
        paths = [Path(raw_dir) / f for f in ref.files]
        if len(ref.files) == 1 and not PurePosixPath(ref.files[0]).name.startswith(VEHICLE_PREFIX):
            layouts = ["cases"]
        else:
            layouts = ["vehicle", "pedestrian"][: len(paths)]
        parts = []
        for i, (p, lay) in enumerate(zip(paths, layouts)):
            cols = extra.setdefault(_label(p, lay), [])
            parts.append(_read_file(p, lay, cols).with_columns(file=pl.lit(i, pl.Int32)))
        df = pl.concat(parts, how="diagonal_relaxed") if len(parts) > 1 else parts[0]
        if layouts[0] != "cases":
            # cut from the recording's first frame: the devkit's files count from 1, its README from 0
            rel = pl.col("frame_id") - pl.col("frame_id").min()
            df = df.with_columns(case=rel // CASE_STEPS, frame=rel % CASE_STEPS)
        # split once into cases: a challenge file holds thousands, filtering it per case is quadratic
        cache[key] = {k[0]: v for k, v in df.partition_by("case", as_dict=True, maintain_order=True).items()}
    return cache[key]


def _case_table(cases: dict[int, pl.DataFrame], ref: SceneRef, path: Path) -> tuple[pl.DataFrame, int, int]:
    """One case's canonical rows, the duplicates dropped and its distinct frames."""
    rows = cases.get(ref.select[0])
    if rows is None:
        raise InputError(f"{path}: no rows of case {ref.select[0]}")
    first = pl.struct("track_id", "frame_id").is_first_distinct()
    n_dup = rows.height - rows.select(first.sum()).item()
    if n_dup:
        rows = rows.filter(first)
    if "case_id" in rows.columns:  # a challenge case: frames from its first one
        first = rows["frame_id"].min()
        rows = rows.with_columns(frame=pl.col("frame_id") - first)
        raise_at_row(path, rows, pl.col("frame") >= CASE_STEPS, "frame_id",
                     f"frame_id {{value}} is past the {CASE_STEPS} frames of case {ref.select[0]}, which starts at "
                     f"frame_id {first}")
    n_frames = rows["frame"].n_unique()
    full = pl.col("frame").n_unique().over("track_id") == CASE_STEPS
    flagged = rows["track_to_predict"].max() > 0
    ego = pl.col("interesting_agent") == 1
    if flagged:  # the file marks its targets (the test files)
        role = pl.when(ego).then(pl.lit("av")).when(pl.col("track_to_predict") == 1).then(pl.lit("agent"))
    else:  # train / val / recordings: every car seen at all 40 frames of the case
        role = pl.when(full & (pl.col("agent_type") == "car")).then(pl.lit("agent"))
    rows = rows.with_columns(role=role.otherwise(pl.lit("other")))
    frame = pl.col("frame").cast(pl.Int64)
    out = rows.select(
        dataset=pl.lit(DATASET),
        scene=pl.lit(ref.name),
        agent=(pl.col("track_id").rank("dense") - 1).cast(pl.Int64),
        source_id=pl.col("track_id"),
        frame=frame,
        t=frame_time(frame, RATE_HZ),
        x=pl.col("x"),
        y=pl.col("y"),
        agent_type=pl.col("agent_type").replace_strict(TYPES, return_dtype=pl.String),
        role=pl.col("role"),
    )
    return out, n_dup, n_frames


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
    cache: dict = {}
    parts, stats = [], {}
    for ref in refs:
        extra: dict[str, list[str]] = {}
        df = _load(raw_dir, ref, cache, extra)
        out, n_dup, n_frames = _case_table(df, ref, Path(raw_dir) / ref.files[0])
        parts.append(validate_tracks(conform(out), f"{Path(raw_dir) / ref.files[0]} case {ref.select[0]}"))
        stats[ref.name] = {"frames": n_frames, "duplicates_dropped": n_dup}
        ignored = {k: v for k, v in extra.items() if v}
        if ignored:
            stats[ref.name]["ignored_columns"] = ignored
    return pl.concat(parts), stats
