"""The canonical track table: one row per agent per frame, metric, the one contract between stages.

Every dataset adapter returns exactly this table and every later stage reads only it. This module
owns the column list, dtypes, units, sort key and the validation run on every adapter's output; it
does no I/O.

Columns
-------
========== ======== =======================================================================
column     dtype    meaning (units)
========== ======== =======================================================================
dataset    str      ``ngsim``, ``highd``, ``argoverse1``, ``argoverse2``, ``waymo``
scene      str      one recording (NGSIM file or Location+period, highD recording+direction,
                    one Argoverse scenario); scenes never share agents
agent      int64    agent id, unique within the scene (NGSIM/highD: the source's vehicle id,
                    so id-based splits keep working; Argoverse: rank of TRACK_ID in the file)
source_id  str      the source's own id when it is not an integer (Argoverse TRACK_ID / track_id),
                    else null
frame      int64    step index on the scene's regular grid at the canonical rate (``dt_s``)
t          float64  time of the frame, seconds since the scene's frame 0 = ``frame * dt_s``
x, y       float64  position in metres. Highway data (NGSIM, highD): x longitudinal, positive in
                    the direction of travel, y lateral, positive to the right of the driver
                    (NGSIM's Local_X; highD's upper direction is turned by 180 degrees so both
                    directions agree). Argoverse: the city frame, unchanged.
observed   bool     true where the row was in the raw data, false where it was imputed
available  int64    the first frame at which the row's values are known: ``frame`` for observed
                    rows, the frame of the next real observation for imputed ones. A consumer
                    predicting at frame t may use a row only if ``available <= t`` (the causality
                    rule of :mod:`mftraj.pipeline.impute`)
segment    int32    continuous piece of the agent's track; a gap longer than the imputation
                    limit starts a new segment instead of being bridged
agent_type str      ``car``, ``truck``, ``motorcycle``, ``vehicle`` (class unknown); Argoverse 2
                    keeps its object_type: also ``pedestrian``, ``motorcyclist``, ``cyclist``,
                    ``bus``, ``riderless_bicycle``, ``unknown`` and the non-agents ``static``,
                    ``background``, ``construction`` (:data:`STATIC_TYPES`); Waymo Open Motion:
                    ``vehicle``, ``pedestrian``, ``cyclist``, ``other``, ``unknown`` (type unset)
role       str      ``agent`` (Argoverse 1's AGENT), ``av`` (the recording vehicle), ``other``;
                    Argoverse 2's object_category: ``focal``, ``scored``, ``unscored``,
                    ``fragment`` (the AV is ``av`` whatever its category); Waymo Open Motion:
                    ``target`` (tracks_to_predict), else ``av`` (the SDC), ``interest``
                    (objects_of_interest), ``other``
lane       int16    the source's lane id, numbered as the source does (NGSIM US-101 lanes >= 6
                    merged into 6; highD ids grow to the driver's left in the upper direction);
                    adjacent lanes differ by 1; null if none
length     float32  vehicle length along its heading (m); null if the source has none
width      float32  vehicle width (m); null if the source has none
========== ======== =======================================================================

Optional columns
----------------
Present only in the tables of an adapter that provides them (today Argoverse 2), after the
columns above and in this order; every other dataset's table, and so every byte it writes, is
exactly the one above. Stages carry them through (imputed rows get nulls: a heading cannot be
interpolated across its wrap and a finite difference would not be causal).

========== ======== =======================================================================
heading    float64  yaw in the city frame (rad), as the source gives it
vx, vy     float64  velocity in the city frame (m/s), as the source gives it
========== ======== =======================================================================

Sorted by (scene, agent, frame); (scene, agent, frame) is unique.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from ..config import UserError

TRACK_SCHEMA: dict[str, pl.DataType] = {
    "dataset": pl.String(),
    "scene": pl.String(),
    "agent": pl.Int64(),
    "source_id": pl.String(),
    "frame": pl.Int64(),
    "t": pl.Float64(),
    "x": pl.Float64(),
    "y": pl.Float64(),
    "observed": pl.Boolean(),
    "available": pl.Int64(),
    "segment": pl.Int32(),
    "agent_type": pl.String(),
    "role": pl.String(),
    "lane": pl.Int16(),
    "length": pl.Float32(),
    "width": pl.Float32(),
}
TRACK_COLUMNS: list[str] = list(TRACK_SCHEMA)
OPTIONAL_SCHEMA: dict[str, pl.DataType] = {"heading": pl.Float64(), "vx": pl.Float64(), "vy": pl.Float64()}
SORT_KEY: list[str] = ["scene", "agent", "frame"]
STATIC_TYPES = ("static", "background", "construction")  # Argoverse 2 objects that are not agents
AGENT_TYPES = ("car", "truck", "motorcycle", "vehicle", "pedestrian", "motorcyclist", "cyclist", "bus",
               "riderless_bicycle", "unknown", *STATIC_TYPES, "other")
ROLES = ("agent", "av", "other", "focal", "scored", "unscored", "fragment", "target", "interest")
FEET_TO_M = 0.3048


def schema_of(df: pl.DataFrame) -> dict[str, pl.DataType]:
    """The canonical columns of ``df``: :data:`TRACK_SCHEMA` plus the optional columns it has."""
    return {**TRACK_SCHEMA, **{c: dt for c, dt in OPTIONAL_SCHEMA.items() if c in df.columns}}


# The expressions of conform and validate_tracks, built once: they run on every scene an adapter
# reads (200k+ Argoverse files), where building them cost more than evaluating them.
_CASTS = [pl.col(c).cast(dt) for c, dt in TRACK_SCHEMA.items()]
_NOT_NULL = ("scene", "agent", "frame", "t", "x", "y")


def _step_up() -> pl.Expr:
    s, a, f = pl.col("scene"), pl.col("agent"), pl.col("frame")
    ps, pa, pf = s.shift(1), a.shift(1), f.shift(1)
    return ((s > ps) | ((s == ps) & ((a > pa) | ((a == pa) & (f > pf))))).slice(1).all()


_STEP_UP = _step_up()
_CHECKS = [
    (~pl.col("x").is_finite() | ~pl.col("y").is_finite() | ~pl.col("t").is_finite()).any().alias("nonfinite"),
    (~pl.col("agent_type").is_in(AGENT_TYPES)).any().alias("types"),
    (~pl.col("role").is_in(ROLES)).any().alias("roles"),
    (pl.col("available") < pl.col("frame")).any().alias("early"),
    _STEP_UP.alias("sorted"),
]


def frame_time(frame: pl.Expr, rate_hz: float) -> pl.Expr:
    """``t = frame / rate_hz`` in seconds, correctly rounded, for every adapter and stage alike.

    polars divides by a scalar by multiplying with its reciprocal (3 / 5 -> 0.6000000000000001);
    numpy's true division is exact-rounded, so ``t`` equals what a user computes as ``k / rate``.
    """
    return frame.map_batches(lambda s: pl.Series(s.to_numpy().astype(np.float64) / rate_hz), return_dtype=pl.Float64)


class InputError(UserError):
    """Bad input data (a raw file, a raw or preprocessed folder, a checkpoint): one line naming the
    file and, where known, row and column."""


def sort_order(*keys: np.ndarray) -> np.ndarray:
    """The stable permutation that sorts rows by integer ``keys``, the first key first: ``np.lexsort``'s
    (which takes them last first), from one stable argsort of a combined int64 key.

    lexsort sorts once per key; one integer sort of ``(k0 * n1 + k1) * n2 + k2`` (each key shifted to
    start at 0, ``n`` its range) gives the same permutation several times faster (29 against 2.5 ms
    on 480,000 rows of three keys). Falls back to lexsort if the combined key could overflow.
    """
    shifted, span = [], 1
    for k in keys:
        k = np.asarray(k, dtype=np.int64)
        lo = int(k.min()) if k.size else 0
        n = (int(k.max()) - lo + 1) if k.size else 1
        shifted.append((k - lo, n))
        span *= n
    if span >= 1 << 62:
        return np.lexsort(keys[::-1])
    combined = np.zeros(len(keys[0]), dtype=np.int64)
    for k, n in shifted:
        combined = combined * n + k
    return np.argsort(combined, kind="stable")


def conform(df: pl.DataFrame) -> pl.DataFrame:
    """Add the imputation columns for raw (all observed) rows, cast to the schema, order and sort.

    Adapters build the columns they know; this fills ``observed``/``available``/``segment`` for
    freshly parsed rows, fills absent optional columns with nulls and returns the canonical table.
    """
    defaults = {
        "source_id": pl.lit(None, pl.String()),
        "observed": pl.lit(True),
        "available": pl.col("frame"),
        "segment": pl.lit(0, pl.Int32()),
        "lane": pl.lit(None, pl.Int16()),
        "length": pl.lit(None, pl.Float32()),
        "width": pl.lit(None, pl.Float32()),
    }
    missing = {k: v.alias(k) for k, v in defaults.items() if k not in df.columns}
    if missing:
        df = df.with_columns(**missing)
    # Skipped when names, order and dtypes already match: the casting select would copy for nothing.
    schema = schema_of(df)
    if list(df.schema.items()) != list(schema.items()):
        extra = [pl.col(c).cast(dt) for c, dt in schema.items() if c not in TRACK_SCHEMA]
        df = df.select(_CASTS + extra)
    return df if is_strictly_sorted(df) else df.sort(SORT_KEY)


def is_strictly_sorted(df: pl.DataFrame) -> bool:
    """True if (scene, agent, frame) strictly increases row by row: sorted *and* unique.

    One pass of comparisons with the previous row, no hashing and no sort, so validating an
    adapter's (already sorted) output costs little time and memory.
    """
    if df.height < 2:
        return True
    return bool(df.select(_STEP_UP).item())


def validate_tracks(df: pl.DataFrame, source: str = "tracks") -> pl.DataFrame:
    """Check that ``df`` is a canonical track table; raise :class:`InputError` naming the problem.

    Checks the exact columns (optional ones in their place) and dtypes, the sort order, uniqueness of (scene, agent, frame),
    finite coordinates and times, and the enumerated values. Returns ``df`` unchanged.
    """
    want, have = schema_of(df), df.schema  # df.schema builds a new object on every call: read once
    if list(have) != list(want):
        raise InputError(f"{source}: columns {list(have)} are not the canonical {list(want)}")
    for col, dt in want.items():
        if have[col] != dt:
            raise InputError(f"{source}: column {col} has dtype {have[col]}, expected {dt}")
    if df.height == 0:
        return df
    if any(df[c].null_count() for c in _NOT_NULL):
        raise InputError(f"{source}: null scene/agent/frame/t/x/y")
    bad = df.select(_CHECKS).row(0, named=True)
    if bad["nonfinite"]:
        raise InputError(f"{source}: NaN or infinite x, y or t")
    if bad["types"] or bad["roles"]:
        raise InputError(f"{source}: agent_type/role outside {AGENT_TYPES}/{ROLES}")
    if bad["early"]:
        raise InputError(f"{source}: a row is available before its own frame")
    if not bad["sorted"]:
        key = df.select(SORT_KEY)
        if key.is_duplicated().any():
            raise InputError(f"{source}: duplicated (scene, agent, frame) rows")
        raise InputError(f"{source}: rows are not sorted by {SORT_KEY}")
    return df
