"""The drone family's reader (levelXdata's inD, rounD, exiD, uniD): one recording triple -> one scene.

The four datasets keep highD's file triplet per recording (``XX_tracks.csv``, ``XX_tracksMeta.csv``,
``XX_recordingMeta.csv``) and its 25 Hz, but not its columns: positions are object centres
(``xCenter``, ``yCenter``, m, in a local metric frame of the site, y up) with a ``heading`` in
degrees, ids are ``trackId``, frames count from 0, and the classes include pedestrians and
bicycles. The column names each reader needs are in :mod:`mftraj.pipeline.formats`
(``LEVELX_*_NEEDED``); every other column is ignored and reported, so the additions one dataset
has over another (exiD's lanelet columns, the UTM origin of recordingMeta) never stop a read.
The per-dataset modules (``ind``, ``round``, ``exid``, ``unid``) are this reader under their
dataset's name.

What highD's adapter shares with this one is here too: the downsampling step from a recording's
frameRate (:func:`frame_step`) and the per-track frame checks (:func:`unique_rows`). No real
rows of any of these datasets are in this repository (their licence forbids it); the tests read
files that ``mftraj synth`` writes in the layouts documented in ``docs/datasets.md``.
"""

from __future__ import annotations

import math
from pathlib import Path, PurePosixPath

import polars as pl

from ...config import ParseConfig
from ..formats import (
    HIGHD_SUFFIXES,
    LEVELX_CLASSES,
    LEVELX_RECORDING_META_NEEDED,
    LEVELX_TRACKS_META_NEEDED,
    LEVELX_TRACKS_NEEDED,
)
from ..rawio import SceneRef, raise_at_row, read_csv_checked, walk_raw
from ..schema import InputError, conform, frame_time, validate_tracks

RATE_HZ = 5.0  # read at highD's canonical rate: every 5th frame of the 25 Hz recordings
SUFFIXES = HIGHD_SUFFIXES  # the same triplet as highD, in the order of SceneRef.files
TITLES = {"ind": "inD", "round": "rounD", "exid": "exiD", "unid": "uniD"}


def frame_step(path: Path, column: str, frame_rate: float, rate_hz: float) -> int:
    """The downsampling step ``frame_rate / rate_hz``, which must be a whole number of frames.

    Downsampling keeps whole frames (no interpolation), so the raw rate must be an integer
    multiple of the canonical one; ``path`` and ``column`` name the field in the error."""
    if not (math.isfinite(frame_rate) and frame_rate > 0):
        raise InputError(f"{path}: line 2, column {column}: {frame_rate} is not a positive frame rate")
    ratio = frame_rate / rate_hz
    step = round(ratio)
    if step < 1 or abs(ratio - step) > 1e-9:
        raise InputError(f"{path}: line 2, column {column}: {frame_rate:g} Hz is not an integer multiple of the "
                         f"canonical rate {rate_hz:g} Hz")
    return step


def unique_rows(path: Path, rows: pl.DataFrame, id_col: str) -> tuple[pl.DataFrame, int]:
    """``rows`` without repeated (id, frame) rows (the first is kept) and how many were dropped,
    after checking that each id's frames increase in file order (``rows`` carries its ``row``)."""
    first = pl.struct(id_col, "frame").is_first_distinct()
    n_dup = rows.height - rows.select(first.sum()).item()
    if n_dup:
        rows = rows.filter(first)
    raise_at_row(path, rows, pl.col("frame").diff().over(id_col) <= 0, "frame",
                 "frame {value} does not increase over the earlier rows of its id")  # fmt: skip
    return rows, n_dup


def list_scenes(raw_dir: Path, cfg: ParseConfig, dataset: str) -> list[SceneRef]:
    """One scene per ``XX_tracks.csv`` under ``raw_dir`` (recursive, hidden entries skipped), named ``XX``.

    ``SceneRef.files`` = tracks, tracksMeta, recordingMeta. Reads no file.

    Raises
    ------
    InputError
        a missing or empty folder, no ``*_tracks.csv``, a recording lacking its tracksMeta or
        recordingMeta file, or two recordings with the same number in different folders.
    """
    found = find_recordings(Path(raw_dir), TITLES[dataset])
    refs = [SceneRef(rec, tuple((base / (rec + s)).as_posix() for s in SUFFIXES)) for rec, base in found.items()]
    return sorted(refs, key=lambda r: r.name)


def find_recordings(raw_dir: Path, title: str) -> dict[str, PurePosixPath]:
    """Recording number -> its folder (relative to ``raw_dir``), for every ``XX_tracks.csv`` whose
    tracksMeta and recordingMeta lie beside it: the listing highD and the drone family share.

    Raises
    ------
    InputError
        a missing or empty folder, no ``*_tracks.csv``, a recording lacking its tracksMeta or
        recordingMeta file, or two recordings with the same number in different folders.
    """
    if not raw_dir.is_dir():
        raise InputError(f"{raw_dir}: raw folder does not exist")
    files = [PurePosixPath(f) for f in walk_raw(raw_dir)]
    present = set(files)
    found: dict[str, PurePosixPath] = {}
    for f in files:
        if not f.name.endswith(SUFFIXES[0]):
            continue
        rec, base = f.name[: -len(SUFFIXES[0])], f.parent
        for suffix in SUFFIXES[1:]:
            if base / (rec + suffix) not in present:
                raise InputError(f"{raw_dir / f}: recording {rec} has no {rec + suffix} beside it")
        if rec in found:
            raise InputError(f"{raw_dir}: recording {rec} is in two folders ({found[rec]} and {base})")
        found[rec] = base
    if not found:
        what = f"no {title} recordings (*_tracks.csv) among {len(files)} files" if files else "raw folder is empty"
        raise InputError(f"{raw_dir}: {what}")
    return found


def read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig, dataset: str) -> tuple[pl.DataFrame, dict]:
    """The scene of ``ref`` as the canonical table, and its stats (see :func:`read_recording`)."""
    paths = [Path(raw_dir) / f for f in ref.files]
    return read_recording(*paths, dataset=dataset, scene=ref.name, rate_hz=cfg.rate_hz or RATE_HZ)


def read_recording(tracks_path: Path, meta_path: Path, recording_path: Path, *, dataset: str, scene: str,
                   rate_hz: float = RATE_HZ) -> tuple[pl.DataFrame, dict]:
    """Read one drone recording into the canonical track table.

    Parameters
    ----------
    tracks_path, meta_path, recording_path : the recording's ``XX_tracks.csv``,
        ``XX_tracksMeta.csv`` and ``XX_recordingMeta.csv``.
    dataset : ``ind``, ``round``, ``exid`` or ``unid`` (the ``dataset`` column, the messages' title).
    scene : the name written in the ``scene`` column (``XX``).
    rate_hz : canonical rate; ``frameRate / rate_hz`` must be an integer ``step``.

    Returns
    -------
    tracks : canonical table, ``role`` = ``other``. A raw row is kept iff ``frame % step == 0``
        (these datasets count frames from 0); its canonical ``frame`` is ``frame // step``,
        ``t = frame / rate_hz``. ``x, y`` = xCenter, yCenter unchanged (m, the site's frame);
        ``agent`` = trackId; ``length``, ``width`` as given (0 for pedestrians and bicycles in
        the datasets' documentation, kept as 0); ``agent_type`` from the class
        (:data:`~mftraj.pipeline.formats.LEVELX_CLASSES`); no lane.
    stats : ``recording`` (recordingId), ``location_id``, ``frame_rate_hz``, ``step``,
        ``duplicates_dropped`` and, where the files have columns beyond those read,
        ``ignored_columns`` ({file label: names}).

    Raises
    ------
    InputError
        one line naming the file and, where it applies, the line and column: missing columns,
        non-numeric or empty fields, a truncated line, a recordingMeta file without exactly one
        row, a frame rate that is not an integer multiple of ``rate_hz``, an unknown class, a
        trackId listed twice in tracksMeta or missing from it, a recordingId that differs from
        recordingMeta's, a negative frame, NaN or infinite positions, frames of a track that do
        not increase in file order.
    """
    title = TITLES[dataset]
    labels = (f"{title} tracks", f"{title} tracksMeta", f"{title} recordingMeta")
    ignored: dict[str, list[str]] = {}

    def read(path: Path, schema: dict, label: str) -> pl.DataFrame:
        extra: list[str] = []
        df = read_csv_checked(path, schema, label, ignored=extra)
        if extra:
            ignored[label] = extra
        return df

    rec = read(recording_path, LEVELX_RECORDING_META_NEEDED, labels[2])
    if rec.height != 1:
        raise InputError(f"{recording_path}: {rec.height} data rows; a {title} recordingMeta file has one")
    step = frame_step(recording_path, "frameRate", rec["frameRate"][0], rate_hz)
    rec_id = rec["recordingId"][0]

    meta = read(meta_path, LEVELX_TRACKS_META_NEEDED, labels[1])
    raise_at_row(meta_path, meta, ~pl.col("class").is_in(list(LEVELX_CLASSES)), "class",
                 f"unknown class {{value!r}} (expected one of {', '.join(LEVELX_CLASSES)})")
    raise_at_row(meta_path, meta, ~pl.col("trackId").is_first_distinct(), "trackId", "trackId {value} is listed twice")

    tracks = read(tracks_path, LEVELX_TRACKS_NEEDED, labels[0]).with_row_index("row")
    raise_at_row(tracks_path, tracks, pl.col("recordingId") != rec_id, "recordingId",
                 f"{{value}} is not the recording of {recording_path.name} ({rec_id})")
    raise_at_row(tracks_path, tracks, pl.col("frame") < 0, "frame", "frame {value} < 0 (these datasets count from 0)")
    raise_at_row(tracks_path, tracks, ~pl.col("trackId").is_in(meta["trackId"].implode()), "trackId",
                 f"trackId {{value}} is not in {meta_path.name}")
    for col in ("xCenter", "yCenter", "width", "length"):
        raise_at_row(tracks_path, tracks, ~pl.col(col).is_finite(), col, "{value} is not a finite number")
    rows, n_dup = unique_rows(tracks_path, tracks, "trackId")
    rows = rows.filter(pl.col("frame") % step == 0)

    frame = (pl.col("frame") // step).cast(pl.Int64)
    types = meta.select("trackId", agent_type=pl.col("class").replace_strict(LEVELX_CLASSES, return_dtype=pl.String))
    out = rows.join(types, on="trackId", how="left").select(
        dataset=pl.lit(dataset),
        scene=pl.lit(scene),
        agent=pl.col("trackId"),
        frame=frame,
        t=frame_time(frame, rate_hz),
        x=pl.col("xCenter"),
        y=pl.col("yCenter"),
        agent_type=pl.col("agent_type"),
        role=pl.lit("other"),
        length=pl.col("length"),
        width=pl.col("width"),
    )
    stats = {"recording": rec_id, "location_id": rec["locationId"][0], "frame_rate_hz": rec["frameRate"][0],
             "step": step, "duplicates_dropped": n_dup}
    if ignored:
        stats["ignored_columns"] = ignored
    return validate_tracks(conform(out), str(tracks_path)), stats
