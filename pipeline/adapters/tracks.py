"""The plain tracks table: a Parquet or CSV table of positions -> canonical scenes, for any dataset.

For recordings no other adapter knows (a user's own, a dataset without an adapter): one row per
agent per time step, columns (names exact, any order)

========= ============================================================================
scene     the scene (int or text): one scenario, sampled once per target (as Argoverse)
agent     the agent's id in its scene: an integer is kept; text is ranked among the
          scene's sorted distinct ids (as Argoverse's TRACK_IDs), the text kept as source_id
t         seconds; or ``frame``, integer steps at ``--rate-hz`` (one of the two)
x, y      metres
type      optional: one of the canonical agent types (``schema.AGENT_TYPES``; default unknown)
split     optional: train, val or test, one per scene (used unless ``--split`` says otherwise)
target    optional: true for the agents to predict (the default: every agent); one per agent
========= ============================================================================

Frames count from each scene's first time step (``frame`` minus the scene's smallest, or
``round((t - the scene's first t) * rate)``), so every scene predicts at frame ``history - 1``:
the table's scenes start where their history window starts. Rows may come in any order across
agents, but each agent's time must increase down the table. Columns beyond these are ignored
(and named in the manifest). A bad table is one line naming the file, the column and the row
(``line L`` of a CSV, counting its header as line 1; ``row R`` of a Parquet file, from 0): a
missing column, a null or non-finite value, a duplicated (scene, agent, time), time that goes
back, a ``t`` whose steps are not the rate's (another unit, or another rate: ``--rate-hz``), a
step faster than ``--tracks-max-speed-mps`` (positions not in metres), a scene in two splits, an
agent both target and not.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path, PurePosixPath

import numpy as np
import polars as pl

from ...config import ParseConfig
from ..rawio import SceneRef, walk_raw
from ..schema import AGENT_TYPES, InputError, conform, frame_time, validate_tracks

RATE_HZ = 10.0  # the default of --rate-hz
DATASET = "tracks"
LABEL = "tracks table"
SUFFIXES = (".parquet", ".csv")
REQUIRED = ("scene", "agent", "x", "y")
OPTIONAL = ("type", "split", "target")
SPLIT_VALUES = ("train", "val", "test")
# a step between two rows of an agent this far off the rate's grid (in steps) is another unit or rate
OFF_GRID = 0.25


def from_raw(path: Path, cfg: ParseConfig) -> tuple[Path, ParseConfig]:
    """``preprocess tracks FILE``: the raw folder is the file's, and only the file is read; a folder is
    read whole (whatever file a recorded config, ``--config``, names)."""
    path = Path(path)
    if not path.is_file():
        return path, dataclasses.replace(cfg, options=dataclasses.replace(cfg.options, tracks_file=None))
    if not path.name.endswith(SUFFIXES):
        raise InputError(f"{path}: a tracks table is a .parquet or .csv file")
    return path.parent, dataclasses.replace(cfg, options=dataclasses.replace(cfg.options, tracks_file=path.name))


def _files(raw_dir: Path, cfg: ParseConfig) -> list[str]:
    raw_dir = Path(raw_dir)
    if cfg.options.tracks_file:
        if not (raw_dir / cfg.options.tracks_file).is_file():
            raise InputError(f"{raw_dir / cfg.options.tracks_file}: file not found")
        return [cfg.options.tracks_file]
    if not raw_dir.is_dir():
        raise InputError(f"{raw_dir}: raw folder does not exist")
    files = [f for f in walk_raw(raw_dir) if f.endswith(SUFFIXES)]
    if not files:
        raise InputError(f"{raw_dir}: no tracks tables (*.parquet, *.csv)")
    return files


def _where(path: Path, row: int) -> str:
    """How a message names row ``row`` (0-based) of ``path``."""
    return f"line {row + 2}" if path.suffix == ".csv" else f"row {row}"


def _fail(path: Path, row: int, column: str, what: str) -> None:
    raise InputError(f"{path}: {_where(path, row)}, column {column}: {what}")


def _read(path: Path, columns: list[str] | None = None) -> pl.DataFrame:
    """The table of ``path`` (all columns, or ``columns``), text columns as text; a file that cannot be
    read is a one-line error."""
    try:
        if path.suffix == ".parquet":
            return pl.read_parquet(path, columns=columns)
        # types inferred from the whole file, so that a late non-number is a type error, not a truncation
        return pl.read_csv(path, columns=columns, infer_schema_length=None)
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (pl.exceptions.PolarsError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{path}: not a readable {LABEL} ({first})") from None


def _columns(path: Path, df: pl.DataFrame) -> None:
    """The required columns are there, with ``t`` or ``frame`` (not both)."""
    for col in REQUIRED:
        if col not in df.columns:
            raise InputError(f"{path}: column {col}: missing (a {LABEL} has scene, agent, t or frame, x, y)")
    if ("t" in df.columns) == ("frame" in df.columns):
        what = "both t and frame: give one" if "t" in df.columns else "missing: give t (seconds) or frame (steps)"
        raise InputError(f"{path}: column t: {what}")


def _scene_text(path: Path, df: pl.DataFrame) -> pl.Series:
    s = df["scene"]
    if s.dtype != pl.String and not s.dtype.is_integer():
        _fail(path, 0, "scene", f"scene ids are {s.dtype}; a {LABEL}'s are integers or text")
    if s.null_count():
        _fail(path, int(s.is_null().arg_true()[0]), "scene", "empty")
    return s.cast(pl.String)


def list_scenes(raw_dir: Path, cfg: ParseConfig) -> list[SceneRef]:
    """One scene per distinct ``scene`` of each table under ``raw_dir`` (or of the one file given),
    sorted by name; ``SceneRef.select`` holds its split where the table has a split column. Reads
    the scene and split columns only."""
    raw_dir = Path(raw_dir)
    refs, seen = [], {}
    for rel in _files(raw_dir, cfg):
        path = raw_dir / rel
        head = _read(path, None) if path.suffix == ".csv" else pl.read_parquet_schema(path)
        names = list(head.columns) if isinstance(head, pl.DataFrame) else list(head)
        cols = ["scene"] + (["split"] if "split" in names else [])
        if "scene" not in names:
            raise InputError(f"{path}: column scene: missing (a {LABEL} has scene, agent, t or frame, x, y)")
        df = head.select(cols) if isinstance(head, pl.DataFrame) else _read(path, cols)
        df = df.with_columns(scene=_scene_text(path, df))
        splits = _scene_splits(path, df) if "split" in cols else {}
        for name in df["scene"].unique(maintain_order=True).to_list():
            if name in seen:
                raise InputError(f"{path}: column scene: scene {name!r} is also in {seen[name]}; scenes never span "
                                 "two tables")
            seen[name] = path
            refs.append(SceneRef(name, (PurePosixPath(rel).as_posix(),), (splits[name],) if splits else ()))
    return sorted(refs, key=lambda r: r.name)


def _scene_splits(path: Path, df: pl.DataFrame) -> dict[str, str]:
    sp = df["split"]
    if sp.dtype != pl.String:
        _fail(path, 0, "split", f"splits are {sp.dtype}; expected train, val or test")
    bad = (sp.is_null() | ~sp.is_in(SPLIT_VALUES)).arg_true()
    if bad.len():
        _fail(path, int(bad[0]), "split", f"{sp[int(bad[0])]!r} is not train, val or test")
    other = df.with_row_index("row").filter(pl.col("split") != pl.col("split").first().over("scene")).head(1)
    if other.height:
        _fail(path, int(other["row"][0]), "split", f"scene {other['scene'][0]!r} is in two splits")
    return dict(df.group_by("scene").agg(pl.col("split").first()).iter_rows())


def scene_splits(scenes: list[SceneRef]) -> dict[str, str] | None:
    """Each scene's split from the table's split column (None where the tables have none)."""
    if not scenes or not all(s.select for s in scenes):
        return None
    return {s.name: s.select[0] for s in scenes}


def read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig) -> tuple[pl.DataFrame, dict]:
    """The scene of ``ref`` as the canonical table (see :func:`read_scenes`)."""
    df, stats = read_scenes(raw_dir, [ref], cfg)
    return df, stats[ref.name]


def read_scenes(raw_dir: Path, refs: list[SceneRef], cfg: ParseConfig) -> tuple[pl.DataFrame, dict[str, dict]]:
    """The scenes of ``refs``, each table read once: the canonical table, sorted by (scene, agent,
    frame), and each scene's stats."""
    raw_dir, rate = Path(raw_dir), cfg.rate_hz or RATE_HZ
    by_file: dict[str, list[str]] = {}
    for ref in refs:
        by_file.setdefault(ref.files[0], []).append(ref.name)
    parts, stats = [], {}
    for rel, names in by_file.items():
        part, extra = _read_table(raw_dir / rel, set(names), rate, cfg)
        parts.append(part)
        for name in names:
            stats[name] = {"ignored_columns": {LABEL: extra}} if extra else {}
    out = pl.concat(parts) if len(parts) > 1 else parts[0]
    out = conform(out.sort("scene", "agent", "frame"))
    return validate_tracks(out, f"{raw_dir} ({len(refs)} scenes from {refs[0].name})"), stats


def _read_table(path: Path, names: set[str], rate: float, cfg: ParseConfig) -> tuple[pl.DataFrame, list[str]]:
    """The rows of scenes ``names`` of one table, checked, as canonical columns; and the ignored columns."""
    df = _read(path)
    _columns(path, df)
    extra = [c for c in df.columns if c not in (*REQUIRED, *OPTIONAL, "t", "frame")]
    df = df.with_row_index("row").with_columns(scene=_scene_text(path, df))
    df = df.filter(pl.col("scene").is_in(list(names)))
    time = "t" if "t" in df.columns else "frame"
    for col in ("agent", time, "x", "y"):
        _no_nulls(path, df, col)
    df = df.with_columns(x=_float(path, df, "x"), y=_float(path, df, "y"))
    for col in ("x", "y"):
        bad = df.filter(~pl.col(col).is_finite()).head(1)
        if bad.height:
            _fail(path, int(bad["row"][0]), col, f"{bad[col][0]} is not a finite position")
    df = df.with_columns(agent_key=_agent(path, df))
    df = _frames(path, df, time, rate)
    _one_row_per_step(path, df, time)
    _speeds(path, df, rate, cfg.options.tracks_max_speed_mps)
    text_agent = df["agent"].dtype == pl.String
    out = df.select(
        pl.lit(DATASET).alias("dataset"), "scene",
        pl.col("agent_key").alias("agent"),
        (pl.col("agent") if text_agent else pl.lit(None, pl.String)).alias("source_id"),
        "frame", frame_time(pl.col("frame"), rate).alias("t"), "x", "y",
        _types(path, df).alias("agent_type"), _roles(path, df).alias("role"),
    )
    return out, extra


def _no_nulls(path: Path, df: pl.DataFrame, col: str) -> None:
    bad = df.filter(pl.col(col).is_null()).head(1)
    if bad.height:
        _fail(path, int(bad["row"][0]), col, "empty")


def _float(path: Path, df: pl.DataFrame, col: str) -> pl.Series:
    """``col`` as float64; a value that is not a number (a CSV column read as text) is an error at its row."""
    if df[col].dtype.is_numeric():
        return df[col].cast(pl.Float64)
    bad = df.filter(pl.col(col).cast(pl.Float64, strict=False).is_null()).head(1) if df[col].dtype == pl.String \
        else df.head(1)
    _fail(path, int(bad["row"][0]) if bad.height else 0, col, f"{bad[col][0] if bad.height else ''!r} is not a number")


def _agent(path: Path, df: pl.DataFrame) -> pl.Series:
    """Integer ids as they are; text ids ranked among the scene's sorted distinct ids."""
    a = df["agent"]
    if a.dtype == pl.String:
        return df.select((pl.col("agent").rank("dense").over("scene") - 1).cast(pl.Int64)).to_series()
    if a.dtype.is_integer():
        return a.cast(pl.Int64)
    if a.dtype.is_float():
        off = df.filter(pl.col("agent") != pl.col("agent").round()).head(1)
        if not off.height:
            return a.cast(pl.Int64)
        _fail(path, int(off["row"][0]), "agent", f"{off['agent'][0]} is not an integer id")
    _fail(path, 0, "agent", f"agent ids are {a.dtype}; a {LABEL}'s are integers or text")


def _frames(path: Path, df: pl.DataFrame, time: str, rate: float) -> pl.DataFrame:
    """``frame`` from the scene's first step; ``t`` snapped to the rate's grid, or an error where it is not on it."""
    if time == "frame":
        f = df["frame"]
        if f.dtype.is_float():
            off = df.filter(pl.col("frame") != pl.col("frame").round()).head(1)
            if off.height:
                _fail(path, int(off["row"][0]), "frame", f"{off['frame'][0]} is not an integer step")
        elif not f.dtype.is_integer():
            _fail(path, 0, "frame", f"frames are {f.dtype}; expected integer steps")
        return df.with_columns(frame=(pl.col("frame").cast(pl.Int64) - pl.col("frame").cast(pl.Int64).min().over("scene")))
    df = df.with_columns(t=_float(path, df, "t"))
    t = pl.col("t")
    bad = df.filter(~t.is_finite()).head(1)
    if bad.height:
        _fail(path, int(bad["row"][0]), "t", f"{bad['t'][0]} is not a finite time")
    steps = ((t - t.min().over("scene")) * rate)
    df = df.with_columns(_steps=steps)
    off = df.filter((pl.col("_steps") - pl.col("_steps").round()).abs() > OFF_GRID).head(1)
    if off.height:
        _fail(path, int(off["row"][0]), "t", f"{off['t'][0]:g} s is {off['_steps'][0]:.2f} steps after the scene's first "
              f"time at {rate:g} Hz, off the step grid: t is in seconds at --rate-hz (milliseconds? another rate?)")
    df = df.with_columns(frame=pl.col("_steps").round().cast(pl.Int64)).drop("_steps")
    # the steps are on the grid, but at a rate too high for the data (t in ms read as s at a
    # low rate passes the grid): most of a scene's steps would then be gaps
    gap = df.sort("row").select(pl.col("frame").diff().over("scene", "agent_key").alias("d"), "row", "scene")
    med = gap.group_by("scene").agg(pl.col("d").drop_nulls().median(), pl.col("row").min())
    big = med.filter(pl.col("d") > 1.5).sort("row").head(1)
    if big.height:
        _fail(path, int(big["row"][0]), "t", f"scene {big['scene'][0]!r}: its agents' median step is {big['d'][0]:g} "
              f"steps at {rate:g} Hz, not 1: t is in another unit or at another rate (--rate-hz)")
    return df


def _one_row_per_step(path: Path, df: pl.DataFrame, time: str) -> None:
    """No duplicated (scene, agent, time); each agent's time increases down the table."""
    d = df.sort("row")
    dup = d.filter(pl.struct("scene", "agent_key", "frame").is_duplicated()).head(1)
    if dup.height:
        first = d.filter((pl.col("scene") == dup["scene"][0]) & (pl.col("agent_key") == dup["agent_key"][0])
                         & (pl.col("frame") == dup["frame"][0]))["row"]
        _fail(path, int(first[1]), time, f"agent {dup['agent'][0]} of scene {dup['scene'][0]!r} has a row at this time "
              f"already ({_where(path, int(first[0]))})")
    back = d.filter(pl.col("frame").diff().over("scene", "agent_key") < 0).head(1)
    if back.height:
        _fail(path, int(back["row"][0]), time, f"time goes back for agent {back['agent'][0]} of scene "
              f"{back['scene'][0]!r}: each agent's rows come in time order")


def _speeds(path: Path, df: pl.DataFrame, rate: float, max_speed: float) -> None:
    """A scene whose typical moving step is faster than ``max_speed`` is in another unit than metres.

    The median over the steps that move at all (over 0.5 m/s), not the fastest step: real tracks
    have a few jumps (the 1,200 real Argoverse 1 scenarios here reach 172 m/s in single steps,
    while their scenes' medians stay under 22 m/s), positions in cm or mm make every step 100 or
    1,000 times too fast.
    """
    if not max_speed:
        return
    over = ("scene", "agent_key")
    d = df.sort("scene", "agent_key", "frame").with_columns(
        _v=((pl.col("x").diff() ** 2 + pl.col("y").diff() ** 2).sqrt() / (pl.col("frame").diff() / rate)).over(over))
    med = d.filter(pl.col("_v") > 0.5).group_by("scene").agg(pl.col("_v").median().alias("med"))
    fast = d.join(med.filter(pl.col("med") > max_speed), on="scene").filter(pl.col("_v") > max_speed).sort("row").head(1)
    if fast.height:
        _fail(path, int(fast["row"][0]), "x", f"scene {fast['scene'][0]!r} moves at a median {fast['med'][0]:.0f} m/s "
              f"(over --tracks-max-speed-mps {max_speed:g}): positions are not in metres?")


def _types(path: Path, df: pl.DataFrame) -> pl.Expr:
    if "type" not in df.columns:
        return pl.lit("unknown")
    bad = df.filter(pl.col("type").is_not_null() & ~pl.col("type").cast(pl.String).is_in(AGENT_TYPES)).head(1)
    if bad.height:
        _fail(path, int(bad["row"][0]), "type", f"{bad['type'][0]!r} is not one of {', '.join(AGENT_TYPES)}")
    return pl.col("type").cast(pl.String).fill_null("unknown")


def _roles(path: Path, df: pl.DataFrame) -> pl.Expr:
    """``agent`` (a target) where ``target`` is true, ``other`` elsewhere; every agent without the column."""
    if "target" not in df.columns:
        return pl.lit("agent")
    tg = df["target"]
    if tg.dtype != pl.Boolean:
        if not (tg.dtype.is_integer() and tg.drop_nulls().is_in([0, 1]).all()):
            _fail(path, 0, "target", f"targets are {tg.dtype}; expected true/false (or 1/0)")
    _no_nulls(path, df, "target")
    flip = df.filter(pl.col("target").cast(pl.Boolean) != pl.col("target").cast(pl.Boolean).first()
                     .over("scene", "agent_key")).sort("row").head(1)
    if flip.height:
        _fail(path, int(flip["row"][0]), "target", f"agent {flip['agent'][0]} of scene {flip['scene'][0]!r} is a "
              "target in some rows and not in others")
    return pl.when(pl.col("target").cast(pl.Boolean)).then(pl.lit("agent")).otherwise(pl.lit("other"))
