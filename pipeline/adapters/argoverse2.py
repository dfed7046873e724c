"""The Argoverse 2 motion-forecasting adapter: one scenario Parquet file -> one canonical scene.

This module owns the Argoverse 2 raw layout: ``<split>/<scenario_id>/scenario_<scenario_id>.parquet``
beside ``log_map_archive_<scenario_id>.json`` (the vector map; mftraj is map-free, so it is never
read, and a scenario without it is fine), 10 Hz, ``timestep`` 0..109 in train/val (50 observed +
60 to predict), 0..49 in test. Timesteps already are a regular step grid, so ``frame`` is the
timestep itself; track ids (numeric strings and ``"AV"``) become integer agents by rank, as for
Argoverse 1. ``object_type`` is kept as ``agent_type``, ``object_category`` becomes the ``role``,
and heading and velocity go into the schema's optional columns. One file is one pyarrow read of
the columns used plus one polars pass of checks; the preprocess reads a chunk of files as one
table (:func:`read_scenes`, the same result); no Python runs per row. No ``av2`` package.

Checked against one real file, ``scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet`` from the
official API's tests (github.com/argoverse/av2-api at commit b7321d1f, under
``tests/unit/test_data/forecasting_scenarios/``; written by fastparquet 0.7.1; see
shared/data/argoverse2-scenario/PROVENANCE.md), and against the columns of the official format
description (the Argoverse user guide's motion-forecasting page). Its source does not state which
release of the data that file is from (the dataset was re-released once), so no release is
claimed: what was checked is that file's columns and dtypes and the format description's
columns, and every file read is checked for them.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path, PurePosixPath

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from ...config import ConfigError, ParseConfig
from ..formats import ARGOVERSE2, ARGOVERSE2_OPTIONAL, ARGOVERSE2_RATE_HZ, arrow_kind
from ..rawio import SceneRef, check_columns, identify_header, walk_tree
from ..schema import InputError, conform, frame_time, sort_order, validate_tracks

RATE_HZ = ARGOVERSE2_RATE_HZ
DATASET = "argoverse2"
LABEL = "Argoverse 2 scenario"  # = manifest title + file role
OBSERVED_STEPS = 50  # 5 s of history: what a focal track has in full (a few percent of real ones do not)
T_STEP = OBSERVED_STEPS - 1  # the prediction time: the focal track must be observed there
TOTAL_STEPS = 110  # 11 s in train/val; test files hold the first OBSERVED_STEPS only
# The columns of a scenario file, with the kind of dtype each must have ("float" accepts integers).
COLUMNS: dict[str, str] = {f.name: arrow_kind(f.type) for f in ARGOVERSE2 if f.name not in ARGOVERSE2_OPTIONAL}
OPTIONAL_COLUMNS: dict[str, str] = {n: arrow_kind(ARGOVERSE2.field(n).type) for n in ARGOVERSE2_OPTIONAL}
OBJECT_TYPES = ("vehicle", "pedestrian", "motorcyclist", "cyclist", "bus", "static", "background",
                "construction", "riderless_bicycle", "unknown")
ROLE = {0: "fragment", 1: "unscored", 2: "scored", 3: "focal"}  # object_category -> role
AV_ID = "AV"
PARQUET_MAGIC = b"PAR1"
READ = ["track_id", "object_type", "object_category", "timestep", "position_x", "position_y", "heading",
        "velocity_x", "velocity_y", "scenario_id", "start_timestamp", "num_timestamps", "focal_track_id", "city"]

_FIRST_DISTINCT = pl.struct("track_id", "timestep").is_first_distinct()


def _summary(by_file: bool) -> list[pl.Expr]:
    """One pass over a file (``by_file``: over each file of a group_by) answers every check."""
    focal = pl.col("track_id").filter(pl.col("object_category") == 3).unique().sort()
    return [
        (~pl.col("position_x").is_finite()).any().alias("bad_x"),
        (~pl.col("position_y").is_finite()).any().alias("bad_y"),
        (~pl.col("object_type").is_in(list(OBJECT_TYPES))).any().alias("bad_type"),
        (~pl.col("object_category").is_in(list(ROLE))).any().alias("bad_category"),
        (~pl.col("timestep").is_between(0, TOTAL_STEPS - 1)).any().alias("bad_step"),
        pl.col("scenario_id").n_unique().alias("scenario_ids"),
        pl.col("focal_track_id").n_unique().alias("focal_ids"),
        pl.col("city").n_unique().alias("cities"),
        pl.col("track_id").n_unique().alias("tracks"),
        pl.struct("track_id", "object_type", "object_category").n_unique().alias("track_kinds"),
        (focal if by_file else focal.implode()).alias("focal_tracks"),
        # observed steps of the focal track, if there is exactly one (else the file fails anyway)
        pl.col("timestep").filter((pl.col("object_category") == 3) & (pl.col("timestep") < OBSERVED_STEPS))
        .n_unique().alias("focal_seen"),
        ((pl.col("object_category") == 3) & (pl.col("timestep") == T_STEP)).any().alias("focal_at_t"),
        (~_FIRST_DISTINCT).sum().alias("dups"),
        pl.col("timestep").max().alias("last_step"),
        pl.col("scenario_id").first(),
        pl.col("focal_track_id").first(),
        pl.col("city").first(),
        pl.col("start_timestamp").first(),
        pl.col("num_timestamps").first(),
    ]


_BAD_FLAGS = ("bad_x", "bad_y", "bad_type", "bad_category", "bad_step")
_FRAME = pl.col("timestep")


def _canonical(by: str | None = None) -> list[pl.Expr]:
    """Every canonical column but dataset/scene; ``by``: the column naming each row's file, when many
    files are read as one table (the agent ranks are then taken within each file)."""
    agent = (pl.col("track_id").rank("dense") - 1).cast(pl.Int64)
    return [
        (agent.over(by) if by else agent).alias("agent"),
        pl.col("track_id").alias("source_id"),
        _FRAME.alias("frame"),
        frame_time(_FRAME, RATE_HZ).alias("t"),
        pl.col("position_x").alias("x"),
        pl.col("position_y").alias("y"),
        pl.lit(True).alias("observed"),
        _FRAME.alias("available"),
        pl.lit(0, pl.Int32).alias("segment"),
        pl.col("object_type").alias("agent_type"),
        pl.when(pl.col("track_id") == AV_ID)
        .then(pl.lit("av"))
        .otherwise(pl.col("object_category").replace_strict(ROLE, return_dtype=pl.String))
        .alias("role"),
        pl.lit(None, pl.Int16).alias("lane"),
        pl.lit(None, pl.Float32).alias("length"),
        pl.lit(None, pl.Float32).alias("width"),
        pl.col("heading").alias("heading"),
        pl.col("velocity_x").alias("vx"),
        pl.col("velocity_y").alias("vy"),
    ]


# built once: building the expressions per file costs as much as running them on a scenario
_SUMMARY, _SUMMARY_BY_FILE = _summary(False), _summary(True)
_CANONICAL, _CANONICAL_BY_FILE = _canonical(), _canonical("_i")


def _check_rate(cfg: ParseConfig) -> None:
    if cfg.rate_hz is not None and cfg.rate_hz != RATE_HZ:
        raise ConfigError(f"Argoverse 2 is read at its {RATE_HZ:g} Hz step grid only, not rate_hz={cfg.rate_hz}")


def _scenario_id(file_name: str, prefix: str, suffix: str) -> str | None:
    if file_name.startswith(prefix) and file_name.endswith(suffix) and len(file_name) > len(prefix) + len(suffix):
        return file_name[len(prefix) : -len(suffix)]
    return None


def list_scenes(raw_dir: Path, cfg: ParseConfig) -> list[SceneRef]:
    """One scene per ``scenario_<id>.parquet`` under ``raw_dir`` (recursive; hidden entries skipped).

    The scene name is ``<id>``. Reads no file. Raises :class:`InputError` for a map
    ``log_map_archive_<id>.json`` without its ``scenario_<id>.parquet`` beside it, for a scenario
    folder (a folder without sub-folders, other than a ``train``/``val``/``test`` folder) that holds
    no scenario file, and for two files of one scenario id.
    """
    _check_rate(cfg)
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise InputError(f"{raw_dir}: raw folder does not exist")
    rels: list[PurePosixPath] = []
    # walk_tree, not walk_raw: a scenario folder with no file in it is an error, so folders are seen too
    for base, dirs, files in walk_tree(raw_dir):
        ids = {i for f in files if (i := _scenario_id(f, "scenario_", ".parquet"))}
        for f in files:
            map_id = _scenario_id(f, "log_map_archive_", ".json")
            if map_id is not None and map_id not in ids:
                raise InputError(f"{raw_dir / base / f}: map without its scenario file scenario_{map_id}.parquet")
        top = base == PurePosixPath(".")
        if not ids and not dirs and not top and base.name.lower() not in ("train", "val", "test"):
            raise InputError(f"{raw_dir / base}: scenario folder without its scenario_{base.name}.parquet")
        rels += [base / f"scenario_{i}.parquet" for i in sorted(ids)]
    if not rels:
        raise InputError(f"{raw_dir}: no Argoverse 2 scenario files (<split>/<id>/scenario_<id>.parquet)")
    names = Counter(_scenario_id(r.name, "scenario_", ".parquet") for r in rels)
    clash = sorted(n for n, k in names.items() if k > 1)
    if clash:
        raise InputError(f"{raw_dir}: scenario {clash[0]!r} is in two folders; keep one")
    return sorted((SceneRef(_scenario_id(r.name, "scenario_", ".parquet"), (r.as_posix(),)) for r in rels),
                  key=lambda ref: ref.name)


def read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig) -> tuple[pl.DataFrame, dict]:
    """The scene of ``ref`` as the canonical table, and its stats (see :func:`read_argoverse2`)."""
    _check_rate(cfg)
    return read_argoverse2(Path(raw_dir) / ref.files[0], ref.name)


def _not_parquet(path: Path, head: bytes) -> str:
    """Why a file that pyarrow cannot open is not a scenario: a CSV (whose?), cut off, or other."""
    if head.startswith(PARQUET_MAGIC):
        return f"{path}: truncated or corrupt Parquet file (no valid footer)"
    text = head.split(b"\n", 1)[0].decode("utf-8", "replace").lstrip("\ufeff").rstrip("\r")
    if text.isprintable() and "," in text:
        seen = identify_header(text.split(","))
        what = f"the header of an {seen} file" if seen else f"a text header {text[:60]!r}"
        return f"{path}: not a Parquet file: it starts with {what}, not an {LABEL}"
    return f"{path}: not a Parquet file (an {LABEL} is scenario_<id>.parquet)"


def _open(path: Path) -> tuple[pa.Schema, int, list[str]]:
    """The checked Arrow schema of one scenario file, its row count and the columns it has beyond the
    format's, which are ignored (its footer only); one-line errors."""
    try:
        meta = pq.ParquetFile(path)
        schema, rows = meta.schema_arrow, meta.metadata.num_rows
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except pa.ArrowException:  # not Parquet, or no valid footer: say which
        with open(path, "rb") as f:
            raise InputError(_not_parquet(path, f.read(256))) from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    names = list(schema.names)
    expected = list(COLUMNS) + [c for c in OPTIONAL_COLUMNS if c in names]
    extra = [c for c in names if c not in COLUMNS and c not in OPTIONAL_COLUMNS]
    # extra columns alone are ignored (a later release may add some); with a column missing, they
    # are named beside it, as a renamed column is both
    check_columns(path, [c for c in names if c not in extra] if set(COLUMNS) <= set(names) else names,
                  expected, LABEL, parquet=True)
    if rows == 0:
        raise InputError(f"{path}: no rows (an {LABEL} has one row per track and timestep)")
    for name, kind in {**COLUMNS, **OPTIONAL_COLUMNS}.items():
        if name not in names:
            continue
        t = schema.field(name).type
        ok = {
            "bool": pa.types.is_boolean(t),
            "str": pa.types.is_string(t) or pa.types.is_large_string(t),
            "int": pa.types.is_integer(t),
            "float": pa.types.is_floating(t) or pa.types.is_integer(t),
        }[kind]
        if not ok:
            want = {"bool": "a boolean", "str": "a string", "int": "an integer", "float": "a number"}[kind]
            raise InputError(f"{path}: column {name} has type {t}, expected {want}")
    return schema, rows, extra


def _cast(df: pl.DataFrame) -> pl.DataFrame:
    return df.with_columns(
        pl.col("object_category", "timestep", "num_timestamps").cast(pl.Int64),
        pl.col("position_x", "position_y", "heading", "velocity_x", "velocity_y", "start_timestamp").cast(pl.Float64),
    )


def _read_table(path: Path) -> tuple[pl.DataFrame, list[str]]:
    """The columns of ``READ`` of one scenario file, after checking its schema, and the ignored ones."""
    extra = _open(path)[2]
    try:
        table = pq.read_table(path, columns=READ)
    except (OSError, pa.ArrowException) as e:
        raise InputError(f"{path}: truncated or corrupt Parquet file ({str(e).splitlines()[0]})") from None
    df = pl.from_arrow(table)
    nulls = [c for c in READ if df[c].null_count()]
    if nulls:
        row = df.with_row_index("row").filter(pl.col(nulls[0]).is_null())["row"][0]
        raise InputError(f"{path}: row {row}, column {nulls[0]}: empty value")
    return _cast(df), extra


def read_scenes(raw_dir: Path, refs: list[SceneRef], cfg: ParseConfig) -> tuple[pl.DataFrame, dict[str, dict]]:
    """Many scenes at once: :func:`read_scene` of each, concatenated in order, and their stats by name.

    Each file's footer is still opened and checked on its own, but the files are read by one
    polars scan and the summary, the canonical columns and the schema checks run once over all of
    them, grouped by file: on a 1,000-row scenario each polars query costs about a millisecond
    whatever its size, and one file at a time took seven. A file the summary flags (any failed
    check, duplicated rows) goes through :func:`read_argoverse2`, which raises its one-line error
    or handles it exactly as one file at a time would, and so does the whole chunk if the scan
    fails (a corrupt page, files whose dtypes differ): the table is the same either way. With
    several bad files in one chunk, a bad footer (columns, dtypes, not Parquet) is named before a
    bad value in an earlier file, since all footers are checked first.
    """
    _check_rate(cfg)
    if not refs:
        return pl.DataFrame(), {}
    paths = [Path(raw_dir) / ref.files[0] for ref in refs]
    opened = [_open(p) for p in paths]
    heights = np.array([rows for _, rows, _ in opened])
    try:
        df = pl.scan_parquet([str(p) for p in paths], glob=False, hive_partitioning=False).select(READ).collect()
    except pl.exceptions.PolarsError:
        df = None
    if df is None or df.height != heights.sum() or any(df[c].null_count() for c in READ):
        parts = [read_argoverse2(p, ref.name) for p, ref in zip(paths, refs)]  # raises on the first bad file
        return pl.concat([t for t, _ in parts], rechunk=False), {ref.name: s for ref, (_, s) in zip(refs, parts)}
    df = _cast(df).with_columns(_i=pl.Series(np.repeat(np.arange(len(paths), dtype=np.int32), heights)))
    q = df.group_by("_i", maintain_order=True).agg(_SUMMARY_BY_FILE)
    file_ids = [_scenario_id(p.name, "scenario_", ".parquet") for p in paths]
    stats, odd = {}, []
    for r in q.iter_rows(named=True):
        i = r["_i"]
        if (any(r[f] for f in _BAD_FLAGS) or r["scenario_ids"] > 1 or r["focal_ids"] > 1 or r["cities"] > 1
                or r["track_kinds"] != r["tracks"] or r["focal_tracks"] != [r["focal_track_id"]]
                or not r["focal_at_t"] or r["dups"]
                or (file_ids[i] is not None and r["scenario_id"] != file_ids[i])):
            odd.append(i)
        else:
            stats[refs[i].name] = _stats(r, paths[i], file_ids[i] or refs[i].name, opened[i][2])
    names = np.array([ref.name for ref in refs], dtype=object)
    scene = pl.Series("scene", names[df["_i"].to_numpy()], dtype=pl.String)
    out = df.select("_i", pl.lit(DATASET).alias("dataset"), scene, *_CANONICAL_BY_FILE)
    parts = [out.filter(~pl.col("_i").is_in(odd)) if odd else out]
    for i in odd:  # the files the summary flagged, one at a time (raises on the first bad one)
        one, stats[refs[i].name] = read_argoverse2(paths[i], refs[i].name)
        parts.append(one.with_columns(_i=pl.lit(i, pl.Int32)).select(out.columns))
    out = pl.concat(parts)
    # sorted by (file, agent, frame) as conform sorts one file; by numpy, several times faster than
    # polars' three-key sort here, and skipped where a file's rows already are in that order
    order = sort_order(out["_i"].to_numpy(), out["agent"].to_numpy(), out["frame"].to_numpy())
    if np.any(order[1:] < order[:-1]):
        out = out[order]
    out = validate_tracks(conform(out.drop("_i")), f"{raw_dir} ({len(refs)} scenarios from {refs[0].name})")
    # one memory chunk per scene, as a concatenation of read_scene's tables has: the Parquet writer
    # cuts its pages at chunk bounds, so the parsed files keep the same bytes (slices copy nothing)
    ends = np.cumsum(out.group_by("scene", maintain_order=True).len()["len"].to_numpy())
    return pl.concat([out.slice(a, b - a) for a, b in zip([0, *ends[:-1]], ends)], rechunk=False), \
        {ref.name: stats[ref.name] for ref in refs}


def _stats(q: dict, path: Path, file_id: str, extra: list[str]) -> dict:
    out = {
        "city": q["city"], "scenario_id": q["scenario_id"], "focal_track_id": q["focal_track_id"],
        "steps": q["last_step"] + 1, "num_timestamps": q["num_timestamps"],
        "start_timestamp_ns": q["start_timestamp"],
        "map": (path.parent / f"log_map_archive_{file_id}.json").is_file(),
        "duplicates_dropped": q["dups"],
    }  # fmt: skip
    # only where they apply, so that the records of complete files keep their bytes
    if q["focal_seen"] < OBSERVED_STEPS:
        out["focal_steps_imputed"] = OBSERVED_STEPS - q["focal_seen"]  # history steps left to the imputation
    if extra:
        out["ignored_columns"] = {LABEL: extra}  # gathered once per folder by the preprocess
    return out


def _raise_at_row(path: Path, df: pl.DataFrame, mask: pl.Expr, column: str, what: str) -> None:
    hit = df.with_row_index("row").filter(mask).head(1)
    if hit.height:
        what = what.format(value=hit[column][0])
        raise InputError(f"{path}: row {hit['row'][0]}, column {column}: {what}")


def read_argoverse2(path: Path, scene: str) -> tuple[pl.DataFrame, dict]:
    """Read one Argoverse 2 scenario file into the canonical track table.

    Parameters
    ----------
    path : the ``scenario_<id>.parquet`` file.
    scene : the scene name to write in the ``scene`` column (the scenario id).

    Returns
    -------
    tracks : canonical table (``dataset`` = ``argoverse2``) with the optional ``heading, vx, vy``
        columns; ``frame`` = timestep, ``t`` = frame / 10 s, ``agent`` = rank of track_id among the
        sorted distinct track ids, ``source_id`` = track_id, ``x, y`` = position_x, position_y (m,
        city frame), ``agent_type`` = object_type, ``role`` = focal / scored / unscored /
        fragment from object_category (3 .. 0), ``av`` for track ``AV``.
    stats : ``{"city", "scenario_id", "focal_track_id", "steps" (last timestep + 1), "num_timestamps",
        "start_timestamp_ns", "map" (its log_map_archive JSON is beside it), "duplicates_dropped"}``,
        and where they apply ``"focal_steps_imputed"`` (history steps the focal track lacks: they are
        imputed like any dropped frame, under the ``available`` rule and ``max_gap_s``) and
        ``"ignored_columns"`` ({label: columns beyond the format's, which are not read}).

    Raises
    ------
    InputError
        one line naming the file and, where it applies, the row (0-based, in file order) and
        column: not a Parquet file (a CSV such as Argoverse 1's is named), a truncated file,
        no rows, missing or renamed columns, a column of the wrong type, an empty value, NaN or
        infinite positions, an unknown object_type or object_category, a timestep outside 0..109,
        two scenario ids, cities or focal ids in one file, a scenario id other than the file
        name's, a track with two types or categories, not exactly one focal track (category 3)
        or one that is not focal_track_id, a focal track not observed at timestep 49 (the
        prediction time t: its frame is the sample's origin, and a row imputed there is not
        known at t).
    """
    df, extra = _read_table(path)
    q = df.select(_SUMMARY).row(0, named=True)
    bad_rows = {
        "bad_x": ("position_x", ~pl.col("position_x").is_finite(), "{value} is not a finite coordinate"),
        "bad_y": ("position_y", ~pl.col("position_y").is_finite(), "{value} is not a finite coordinate"),
        "bad_type": ("object_type", ~pl.col("object_type").is_in(list(OBJECT_TYPES)),
                     f"unknown object_type {{value!r}} (expected one of {', '.join(OBJECT_TYPES)})"),
        "bad_category": ("object_category", ~pl.col("object_category").is_in(list(ROLE)),
                         "object_category {value} is not 0 (fragment) .. 3 (focal)"),
        "bad_step": ("timestep", ~pl.col("timestep").is_between(0, TOTAL_STEPS - 1),
                     f"timestep {{value}} is outside 0..{TOTAL_STEPS - 1}"),
    }  # fmt: skip
    for flag, (col, mask, what) in bad_rows.items():
        if q[flag]:
            _raise_at_row(path, df, mask, col, what)
    for n, col in (("scenario_ids", "scenario_id"), ("focal_ids", "focal_track_id"), ("cities", "city")):
        if q[n] > 1:
            _raise_at_row(path, df, pl.col(col) != q[col], col, f"{{value!r}} after {q[col]!r}: one per scenario")
    file_id = _scenario_id(path.name, "scenario_", ".parquet")
    if file_id is not None and q["scenario_id"] != file_id:
        raise InputError(f"{path}: column scenario_id: {q['scenario_id']!r} is not the file's scenario {file_id!r}")
    if q["track_kinds"] != q["tracks"]:
        first = pl.struct("object_type", "object_category").first().over("track_id")
        _raise_at_row(path, df, pl.struct("object_type", "object_category") != first, "track_id",
                      "track {value!r} had another object_type or object_category earlier in the file")
    focal = q["focal_tracks"]
    if len(focal) != 1:
        raise InputError(f"{path}: column object_category: {len(focal)} focal tracks (category 3); "
                         "an Argoverse 2 scenario has exactly one")
    if focal[0] != q["focal_track_id"]:
        raise InputError(f"{path}: column focal_track_id: {q['focal_track_id']!r}, but the focal track is {focal[0]!r}")
    if not q["focal_at_t"]:
        raise InputError(f"{path}: focal track {focal[0]!r} has no row at timestep {T_STEP}, the prediction time "
                         f"({q['focal_seen']} of the {OBSERVED_STEPS} observed steps)")

    if q["dups"]:
        df = df.filter(_FIRST_DISTINCT)  # keep the first of each duplicated (track_id, timestep)
    out = df.select(pl.lit(DATASET).alias("dataset"), pl.lit(scene).alias("scene"), *_CANONICAL)
    tracks = validate_tracks(conform(out), str(path))
    stats = _stats(q, path, file_id or scene, extra)
    return tracks, stats
