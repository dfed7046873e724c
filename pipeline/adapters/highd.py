"""The highD adapter: one recording triple -> two canonical scenes, ``XX-upper`` and ``XX-lower``.

This module owns the highD raw layout (``XX_tracks.csv``, ``XX_tracksMeta.csv``,
``XX_recordingMeta.csv``, columns in :file:`data_manifests/highd.json`) and its quirks: positions
are bounding-box corners in an image-aligned frame whose y grows downwards, the upper carriageway
(drivingDirection 1) drives towards -x, and the frame rate (25 Hz) lives in the recordingMeta
file. It turns corners into centres, rotates the upper scene by 180 degrees so that +x is forward
and +y is the driver's right in both scenes, and keeps every ``step``-th frame of the recording
for the canonical rate. It does no windowing, splitting or imputation. No real highD rows exist in
this repository (the license forbids it); the tests use hand-made files in the exact layout.
"""

from __future__ import annotations

import math
from pathlib import Path

import polars as pl

from ...config import ParseConfig
from ..formats import HIGHD_RECORDING_META, HIGHD_SUFFIXES, HIGHD_TRACKS, HIGHD_TRACKS_META
from ..rawio import SceneRef, raise_at_row, read_csv_checked
from ..schema import InputError, conform, frame_time, validate_tracks
from .levelx import find_recordings, frame_step, unique_rows  # what the drone family shares with highD

RATE_HZ = 5.0
DATASET = "highd"
SUFFIXES = HIGHD_SUFFIXES  # the order of SceneRef.files
DIRECTIONS = {1: "upper", 2: "lower"}  # drivingDirection -> scene suffix; 1 drives towards -x
CLASSES = {"Car": "car", "Truck": "truck"}

TRACKS_SCHEMA = HIGHD_TRACKS
TRACKS_META_SCHEMA = HIGHD_TRACKS_META
RECORDING_META_SCHEMA = HIGHD_RECORDING_META
# Labels = manifest title + file role, so that a file given in the wrong place is named right.
LABELS = ("highD tracks", "highD tracksMeta", "highD recordingMeta")


def list_scenes(raw_dir: Path, cfg: ParseConfig) -> list[SceneRef]:
    """Two scenes per ``XX_tracks.csv`` under ``raw_dir`` (recursive, hidden entries skipped).

    ``XX-upper`` holds the vehicles with drivingDirection 1 and ``XX-lower`` those with 2; both
    read the recording's three files (``SceneRef.files`` = tracks, tracksMeta, recordingMeta) and
    select their direction with ``SceneRef.select = (drivingDirection,)``. Reads no file.

    Raises
    ------
    InputError
        a missing or empty folder, no ``*_tracks.csv``, a recording lacking its tracksMeta or
        recordingMeta file, or two recordings with the same number in different folders.
    """
    found = find_recordings(Path(raw_dir), "highD")
    refs = [
        SceneRef(f"{rec}-{name}", tuple((base / (rec + s)).as_posix() for s in SUFFIXES), (direction,))
        for rec, base in found.items()
        for direction, name in DIRECTIONS.items()
    ]
    return sorted(refs, key=lambda r: r.name)


def read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig) -> tuple[pl.DataFrame, dict]:
    """The scene of ``ref`` as the canonical table, and its stats (see :func:`read_highd`)."""
    paths = [Path(raw_dir) / f for f in ref.files]
    return read_highd(*paths, direction=ref.select[0], scene=ref.name, rate_hz=cfg.rate_hz or RATE_HZ)


def _recording(path: Path, rate_hz: float) -> dict:
    """frameRate, the downsampling step and the lane markings of a recordingMeta file."""
    rec = read_csv_checked(path, RECORDING_META_SCHEMA, LABELS[2])
    if rec.height != 1:
        raise InputError(f"{path}: {rec.height} data rows; a highD recordingMeta file has one")
    fr = rec["frameRate"][0]
    step = frame_step(path, "frameRate", fr, rate_hz)
    out = {"frame_rate_hz": fr, "step": step, "location_id": rec["locationId"][0]}
    for col in ("upperLaneMarkings", "lowerLaneMarkings"):
        text = rec[col][0]
        try:
            marks = sorted(float(v) for v in text.split(";"))
        except ValueError:
            marks = [math.nan]
        if not all(math.isfinite(m) for m in marks):
            raise InputError(
                f"{path}: line 2, column {col}: {text[:40]!r} is not a ';'-separated list of numbers"
            )
        out[col] = marks
    return out


def _meta(path: Path) -> pl.DataFrame:
    """id, agent_type and drivingDirection of every vehicle of a tracksMeta file, checked."""
    meta = read_csv_checked(path, TRACKS_META_SCHEMA, LABELS[1])
    raise_at_row(
        path,
        meta,
        ~pl.col("class").is_in(list(CLASSES)),
        "class",
        "unknown class {value!r} (expected Car or Truck)",
    )
    raise_at_row(path, meta, ~pl.col("drivingDirection").is_in(list(DIRECTIONS)), "drivingDirection",
                 "{value} is not a driving direction (1 upper, 2 lower)")  # fmt: skip
    raise_at_row(path, meta, ~pl.col("id").is_first_distinct(), "id", "id {value} is listed twice")
    return meta.select(
        "id", "drivingDirection", agent_type=pl.col("class").replace_strict(CLASSES, return_dtype=pl.String)
    )


def read_highd(
    tracks_path: Path,
    meta_path: Path,
    recording_path: Path,
    *,
    direction: int,
    scene: str,
    rate_hz: float = RATE_HZ,
) -> tuple[pl.DataFrame, dict]:
    """Read one driving direction of a highD recording into the canonical track table.

    The steps: read and check the recordingMeta (:func:`_recording`), tracksMeta (:func:`_meta`)
    and tracks (:func:`_tracks`) files, keep this direction's rows at the canonical rate
    (:func:`_direction_rows`), turn the upper scene (:func:`_turn_offsets`) and write the
    canonical columns (:func:`_canonical`).

    Parameters
    ----------
    tracks_path, meta_path, recording_path : the recording's ``XX_tracks.csv``,
        ``XX_tracksMeta.csv`` and ``XX_recordingMeta.csv``.
    direction : drivingDirection to keep: 1 (upper lanes, raw motion towards -x) or 2 (lower).
    scene : the name written in the ``scene`` column (``XX-upper`` / ``XX-lower``).
    rate_hz : canonical rate; ``frameRate / rate_hz`` must be an integer ``step``.

    Returns
    -------
    tracks : canonical table (``dataset`` = ``highd``, ``role`` = ``other``). A raw row is kept iff
        ``(frame - 1) % step == 0`` (highD frames start at 1, so frame 1 is kept); its canonical
        ``frame`` is ``(frame - 1) // step``, ``t = frame / rate_hz``. Position = bounding-box
        centre ``(x + width/2, y + height/2)``; the lower scene keeps it, the upper one is turned
        by 180 degrees: ``x' = x_offset - x``, ``y' = y_offset - y``. ``lane`` = laneId,
        ``length`` = width, ``width`` = height (m), ``agent_type`` from the class.
    stats : ``recording``, ``direction``, ``frame_rate_hz``, ``step``, ``flipped``,
        ``x_offset_m`` (max of x + width over the whole tracks file, upper scene; else 0),
        ``y_offset_m`` (max of upperLaneMarkings, upper scene; else 0), ``lane_markings_m`` (this
        direction's markings in the scene's y, ascending), ``location_id`` and
        ``duplicates_dropped`` (repeated (id, frame) rows of this direction; the first is kept).

    Raises
    ------
    InputError
        one line naming the file and, where it applies, the line and column: wrong headers,
        non-numeric or empty fields, a truncated line, a frame rate that is not an integer
        multiple of ``rate_hz``, bad lane markings, an unknown class or drivingDirection, an id
        missing from tracksMeta, frames < 1, NaN or infinite x/y/width/height, frames of an id
        that do not increase in file order, a laneId outside int16.
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be 1 (upper) or 2 (lower), not {direction!r}")
    rec = _recording(recording_path, rate_hz)
    step = rec["step"]
    meta = _meta(meta_path)
    tracks = _tracks(tracks_path, meta, meta_path)
    rows, n_dup = _direction_rows(tracks_path, tracks, meta, direction, step)
    flipped = DIRECTIONS[direction] == "upper"
    x_off, y_off = _turn_offsets(tracks, rec) if flipped else (0.0, 0.0)
    out = _canonical(rows, meta, scene, step, rate_hz, flipped, x_off, y_off)
    marks = rec["upperLaneMarkings" if flipped else "lowerLaneMarkings"]
    stats = {
        "recording": tracks_path.name[: -len(SUFFIXES[0])],
        "direction": DIRECTIONS[direction],
        "frame_rate_hz": rec["frame_rate_hz"],
        "step": step,
        "flipped": flipped,
        "x_offset_m": x_off,
        "y_offset_m": y_off,
        "lane_markings_m": sorted((y_off - m) if flipped else m for m in marks),
        "location_id": rec["location_id"],
        "duplicates_dropped": n_dup,
    }
    return validate_tracks(conform(out), str(tracks_path)), stats


def _tracks(path: Path, meta: pl.DataFrame, meta_path: Path) -> pl.DataFrame:
    """The columns read of a tracks file, both directions, with their ``row``; checks the frames,
    the laneIds and that every id is in tracksMeta."""
    cols = ["frame", "id", "x", "y", "width", "height", "laneId"]
    tracks = read_csv_checked(path, TRACKS_SCHEMA, LABELS[0]).select(cols).with_row_index("row")
    raise_at_row(path, tracks, pl.col("frame") < 1, "frame", "frame {value} < 1 (highD frames start at 1)")
    raise_at_row(
        path,
        tracks,
        ~pl.col("id").is_in(meta["id"].implode()),
        "id",
        f"id {{value}} is not in {meta_path.name}",
    )
    raise_at_row(
        path,
        tracks,
        ~pl.col("laneId").is_between(-(2**15), 2**15 - 1),
        "laneId",
        "laneId {value} out of range",
    )
    return tracks


def _direction_rows(
    path: Path, tracks: pl.DataFrame, meta: pl.DataFrame, direction: int, step: int
) -> tuple[pl.DataFrame, int]:
    """The rows of one direction at the canonical rate, and how many repeated (id, frame) rows
    were dropped (the first is kept). Only this direction's rows are checked for finite
    geometry and increasing frames: the other scene reports its own."""
    ids = meta.filter(pl.col("drivingDirection") == direction)["id"]
    rows = tracks.filter(pl.col("id").is_in(ids.implode()))
    for col in ("x", "y", "width", "height"):
        raise_at_row(path, rows, ~pl.col(col).is_finite(), col, "{value} is not a finite number")
    rows, n_dup = unique_rows(path, rows, "id")
    return rows.filter((pl.col("frame") - 1) % step == 0), n_dup


def _turn_offsets(tracks: pl.DataFrame, rec: dict) -> tuple[float, float]:
    """``(x_offset, y_offset)`` of the upper scene's 180-degree turn.

    The offsets are fixed per recording (not per scene) and recorded, so the turn is invertible:
    x_offset puts every upper centre at x' >= length/2 > 0; y_offset makes y' the distance from
    the upper carriageway's median-side marking, growing to the driver's right.
    """
    return tracks.select((pl.col("x") + pl.col("width")).max()).item(), max(rec["upperLaneMarkings"])


def _canonical(
    rows: pl.DataFrame,
    meta: pl.DataFrame,
    scene: str,
    step: int,
    rate_hz: float,
    flipped: bool,
    x_off: float,
    y_off: float,
) -> pl.DataFrame:
    """The canonical columns of ``rows``: bounding-box centres (turned by 180 degrees about the
    offsets when ``flipped``), canonical frames and times, the class from tracksMeta."""
    cx = pl.col("x") + pl.col("width") / 2
    cy = pl.col("y") + pl.col("height") / 2
    frame = ((pl.col("frame") - 1) // step).cast(pl.Int64)
    return rows.join(meta.select("id", "agent_type"), on="id", how="left").select(
        dataset=pl.lit(DATASET),
        scene=pl.lit(scene),
        agent=pl.col("id"),
        frame=frame,
        t=frame_time(frame, rate_hz),
        x=(x_off - cx) if flipped else cx,
        y=(y_off - cy) if flipped else cy,
        agent_type=pl.col("agent_type"),
        role=pl.lit("other"),
        lane=pl.col("laneId"),
        length=pl.col("width"),
        width=pl.col("height"),
    )
