"""The Waymo Open Motion Dataset (WOMD) adapter: TFRecord shards of ``Scenario`` protobufs -> canonical scenes.

No TensorFlow and no ``waymo-open-dataset`` package: records are framed and CRC-checked by
:mod:`mftraj.pipeline.tfrecord`, and each record is decoded by the ``protobuf`` runtime with the
minimal schema below, built at import from a descriptor. It declares only the fields read here,
with the field numbers of ``waymo_open_dataset/protos/scenario.proto`` (the wire format); the
others (the map, traffic lights) are unknown fields to it and are skipped. The schema lives in a
private descriptor pool, so it cannot clash with the official one if both are loaded.

Layout: ``<split>/<split>.tfrecord-NNNNN-of-MMMMM`` (``training/``, ``validation/``, ``testing/``
and their ``_interactive`` / ``_20s`` variants), each shard ~490 scenarios; any file whose name
holds ``.tfrecord`` is a shard. One scene per scenario, named by its ``scenario_id``; its
:class:`SceneRef` holds the shard and the record's index and byte offset, and the preprocess
chunks scenes shard by shard (``DatasetSpec.chunk_by_file``): a chunk (a Ray task) is a run of
consecutive records of one shard (128 of a shard's ~490), read front to back from the first one's
byte offset, one record in memory at a time.

The canonical table: one row per (scenario, track, step) where ``valid``; ``agent`` is the track
``id``, ``frame`` the step (0..90 at 10 Hz), ``x, y`` = ``center_x/y`` (m), ``heading``,
``vx, vy`` = ``velocity_x/y``, ``length, width``; ``agent_type`` from ``object_type``
(vehicle, pedestrian, cyclist, other; unset is ``unknown``); ``role`` ``target`` for
``tracks_to_predict``, else ``av`` for the ``sdc_track_index``, ``interest`` for
``objects_of_interest``, ``other``. The stats keep all three lists as track ids. Invalid steps
inside a track are dropped frames for the imputation stage, as elsewhere.
"""

from __future__ import annotations

from itertools import compress
from operator import attrgetter
from pathlib import Path, PurePosixPath

import numpy as np
import polars as pl
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from ...config import ConfigError, ParseConfig
from ..rawio import SceneRef, walk_tree
from ..schema import InputError, conform, frame_time, validate_tracks
from ..tfrecord import iter_records

RATE_HZ = 10.0
DATASET = "waymo"
LABEL = "Waymo Open Motion scenario"
T_STEP = 10  # current_time_index of every WOMD scenario: 11 history steps, 80 future
STEPS = 91
OBJECT_TYPES = {0: "unknown", 1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}

# (message, [(field name, number, type, repeated, message type name)]): scenario.proto's numbers
_D = descriptor_pb2.FieldDescriptorProto
_SCHEMA = {
    "ObjectState": [("center_x", 2, _D.TYPE_DOUBLE), ("center_y", 3, _D.TYPE_DOUBLE), ("center_z", 4, _D.TYPE_DOUBLE),
                    ("length", 5, _D.TYPE_FLOAT), ("width", 6, _D.TYPE_FLOAT), ("height", 7, _D.TYPE_FLOAT),
                    ("heading", 8, _D.TYPE_FLOAT), ("velocity_x", 9, _D.TYPE_FLOAT),
                    ("velocity_y", 10, _D.TYPE_FLOAT), ("valid", 11, _D.TYPE_BOOL)],
    "Track": [("id", 1, _D.TYPE_INT32), ("object_type", 2, _D.TYPE_INT32), ("states", 3, "ObjectState")],
    "RequiredPrediction": [("track_index", 1, _D.TYPE_INT32), ("difficulty", 2, _D.TYPE_INT32)],
    "Scenario": [("timestamps_seconds", 1, _D.TYPE_DOUBLE), ("tracks", 2, "Track"),
                 ("objects_of_interest", 4, _D.TYPE_INT32), ("scenario_id", 5, _D.TYPE_STRING),
                 ("sdc_track_index", 6, _D.TYPE_INT32), ("current_time_index", 10, _D.TYPE_INT32),
                 ("tracks_to_predict", 11, "RequiredPrediction")],
}
_REPEATED = {("Scenario", "timestamps_seconds"), ("Scenario", "tracks"), ("Scenario", "objects_of_interest"),
             ("Scenario", "tracks_to_predict"), ("Track", "states")}
_PACKAGE = "mftraj.womd"
_VALID = attrgetter("valid")


def _build_schema() -> dict[str, type]:
    """The message classes, from a proto2 file descriptor (object_type and difficulty are enums in
    scenario.proto; an enum is a varint on the wire, read here as int32)."""
    fd = descriptor_pb2.FileDescriptorProto(name="mftraj_womd_scenario.proto", package=_PACKAGE, syntax="proto2")
    for msg, fields in _SCHEMA.items():
        m = fd.message_type.add(name=msg)
        for name, number, kind in fields:
            f = m.field.add(name=name, number=number)
            f.label = _D.LABEL_REPEATED if (msg, name) in _REPEATED else _D.LABEL_OPTIONAL
            if isinstance(kind, str):
                f.type, f.type_name = _D.TYPE_MESSAGE, f".{_PACKAGE}.{kind}"
            else:
                f.type = kind
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return {msg: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{_PACKAGE}.{msg}")) for msg in _SCHEMA}


MESSAGES = _build_schema()
Scenario = MESSAGES["Scenario"]


def is_shard(name: str) -> bool:
    """A file name of a TFRecord shard (``training.tfrecord-00000-of-01000``, ``x.tfrecord``)."""
    return ".tfrecord" in name and not name.endswith((".md", ".json", ".txt"))


def _check_rate(cfg: ParseConfig) -> None:
    if cfg.rate_hz is not None and cfg.rate_hz != RATE_HZ:
        raise ConfigError(f"Waymo Open Motion is read at its {RATE_HZ:g} Hz step grid only, not rate_hz={cfg.rate_hz}")


def scenario_id_of(data: bytes) -> str | None:
    """The ``scenario_id`` (field 5) of a serialized Scenario, by a scan of its top-level fields
    only (a listing must not decode every track of 487,000 scenarios); None if absent."""
    i, n = 0, len(data)
    while i < n:
        key, i = _varint(data, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            _, i = _varint(data, i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            size, i = _varint(data, i)
            if field == 5:
                return data[i : i + size].decode("utf-8", "replace")
            i += size
        else:
            return None
    return None


def _varint(data: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        b = data[i]
        out |= (b & 0x7F) << shift
        i += 1
        if b < 0x80:
            return out, i
        shift += 7


def list_scenes(raw_dir: Path, cfg: ParseConfig) -> list[SceneRef]:
    """One scene per record of every shard under ``raw_dir`` (recursive; hidden entries skipped).

    Reads every shard once (framing, both CRCs, the scenario id of each record): a bad record is
    an error here already. The scene name is the scenario id; two records of one id are an error.
    """
    _check_rate(cfg)
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise InputError(f"{raw_dir}: raw folder does not exist")
    refs, seen = [], {}
    for base, _, files in walk_tree(raw_dir):
        for f in files:
            if not is_shard(f):
                continue
            rel = (base / f).as_posix() if base != PurePosixPath(".") else f
            for index, offset, data in iter_records(raw_dir / rel):
                sid = scenario_id_of(data)
                if not sid:
                    raise InputError(f"{raw_dir / rel}: record {index} (byte {offset}): not a Scenario (no scenario_id)")
                if sid in seen:
                    raise InputError(f"{raw_dir / rel}: record {index}: scenario {sid!r} again (first in {seen[sid]})")
                seen[sid] = f"{rel} record {len(refs)}"
                refs.append(SceneRef(sid, (rel,), (index, offset)))
    if not refs:
        raise InputError(f"{raw_dir}: no Waymo Open Motion shards (<split>/<split>.tfrecord-NNNNN-of-MMMMM)")
    return refs


def decode(data: bytes, where: str):
    """One record as a Scenario message; :class:`InputError` naming ``where`` if it is not one."""
    msg = Scenario()
    try:
        msg.ParseFromString(data)
    except DecodeError as e:
        raise InputError(f"{where}: not a Scenario protobuf ({e})") from None
    return msg


def scenario_columns(msg, where: str) -> tuple[dict[str, np.ndarray], dict]:
    """The valid states of one Scenario as numpy columns (track-major, steps in order) and its stats."""
    n_steps = len(msg.timestamps_seconds)
    if msg.current_time_index != T_STEP:
        raise InputError(f"{where}: current_time_index is {msg.current_time_index}, not {T_STEP} (WOMD's protocol)")
    if not T_STEP < n_steps <= STEPS:
        raise InputError(f"{where}: {n_steps} timestamps; a WOMD scenario has {T_STEP + 1} (testing) to {STEPS}")
    tracks = msg.tracks
    ids = [t.id for t in tracks]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"{where}: track id {dup} appears twice")
    # column by column over each track's valid states: one attribute read per value, no per-row appends
    fields = {"x": "center_x", "y": "center_y", "heading": "heading", "vx": "velocity_x", "vy": "velocity_y",
              "length": "length", "width": "width"}
    cols: dict[str, list] = {k: [] for k in ("agent", "frame", "track", *fields)}
    for k, t in enumerate(tracks):
        states = t.states
        if len(states) != n_steps:
            raise InputError(f"{where}: track {t.id} has {len(states)} states for {n_steps} timestamps")
        if t.object_type not in OBJECT_TYPES:
            raise InputError(f"{where}: track {t.id}: unknown object_type {t.object_type} (0..4)")
        steps = list(compress(range(len(states)), map(_VALID, states)))
        valid = [states[i] for i in steps]
        cols["frame"] += steps
        cols["agent"] += [t.id] * len(steps)
        cols["track"] += [k] * len(steps)
        for col, name in fields.items():
            cols[col] += map(attrgetter(name), valid)
    out = {k: np.asarray(v, dtype=np.int64 if k in ("agent", "frame", "track") else np.float64) for k, v in cols.items()}
    n = len(tracks)

    def track_index(i: int, what: str) -> int:
        if not 0 <= i < n:
            raise InputError(f"{where}: {what} {i} is not a track index (0..{n - 1})")
        return i

    predict = [track_index(p.track_index, "tracks_to_predict track_index") for p in msg.tracks_to_predict]
    for i in predict:
        if not tracks[i].states[T_STEP].valid:
            raise InputError(f"{where}: track to predict {tracks[i].id} is not valid at current_time_index {T_STEP}")
    id_set = set(ids)
    interest = [i for i in msg.objects_of_interest if i in id_set]  # objects_of_interest holds track ids
    if len(interest) != len(msg.objects_of_interest):
        bad = next(i for i in msg.objects_of_interest if i not in id_set)
        raise InputError(f"{where}: objects_of_interest names track id {bad}, which is not in the scenario")
    sdc = track_index(msg.sdc_track_index, "sdc_track_index") if msg.HasField("sdc_track_index") else None
    role = np.full(n, "other", dtype=object)
    role[[ids.index(i) for i in interest]] = "interest"
    if sdc is not None:
        role[sdc] = "av"
    role[predict] = "target"
    bad = ~np.isfinite(out["x"]) | ~np.isfinite(out["y"])
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise InputError(f"{where}: track {out['agent'][j]}, step {out['frame'][j]}: center_x/y is not finite")
    out["agent_type"] = np.asarray([OBJECT_TYPES[t.object_type] for t in tracks], dtype=object)[out["track"]]
    out["role"] = role[out["track"]]
    stats = {
        "scenario_id": msg.scenario_id, "steps": n_steps, "tracks": n,
        "sdc_track_id": ids[sdc] if sdc is not None else None,
        "objects_of_interest": interest,
        "tracks_to_predict": [ids[i] for i in predict],
        "difficulty": [p.difficulty for p in msg.tracks_to_predict],
    }  # fmt: skip
    return out, stats


def _table(cols: dict[str, np.ndarray], scene: str) -> pl.DataFrame:
    frame = pl.Series("frame", cols["frame"])
    return pl.DataFrame({
        "dataset": pl.Series([DATASET] * len(frame), dtype=pl.String),
        "scene": pl.Series([scene] * len(frame), dtype=pl.String),
        "agent": cols["agent"], "source_id": pl.Series([None] * len(frame), dtype=pl.String), "frame": frame,
    }).with_columns(
        t=frame_time(pl.col("frame"), RATE_HZ), x=pl.Series(cols["x"]), y=pl.Series(cols["y"]),
        agent_type=pl.Series(cols["agent_type"], dtype=pl.String), role=pl.Series(cols["role"], dtype=pl.String),
        length=pl.Series(cols["length"], dtype=pl.Float32), width=pl.Series(cols["width"], dtype=pl.Float32),
        heading=pl.Series(cols["heading"]), vx=pl.Series(cols["vx"]), vy=pl.Series(cols["vy"]),
    )


def _read(raw_dir: Path, refs: list[SceneRef]) -> tuple[list[pl.DataFrame], dict[str, dict]]:
    """The scenes of ``refs``, all of one shard, by one pass over it from the first ref's offset."""
    path = Path(raw_dir) / refs[0].files[0]
    want = {ref.select[0]: ref for ref in refs}
    first = min(refs, key=lambda r: r.select[0])
    parts, stats = [], {}
    for index, offset, data in iter_records(path, offset=first.select[1], index=first.select[0]):
        ref = want.pop(index, None)
        if ref is not None:
            where = f"{path}: record {index} (scenario {ref.name})"
            msg = decode(data, where)
            if msg.scenario_id != ref.name:
                raise InputError(f"{where}: holds scenario {msg.scenario_id!r}; the file changed since it was listed")
            cols, st = scenario_columns(msg, where)
            parts.append(_table(cols, ref.name))
            stats[ref.name] = {"shard": refs[0].files[0], "record": index, **st}
        if not want:
            break
    if want:
        i = min(want)
        raise InputError(f"{path}: record {i} (scenario {want[i].name}) is missing: the file changed since it was listed")
    return parts, stats


def read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig) -> tuple[pl.DataFrame, dict]:
    """One scenario as the canonical table and its stats: ``scenario_id``, ``shard``, ``record``,
    ``steps``, ``tracks``, ``sdc_track_id``, ``objects_of_interest``, ``tracks_to_predict`` (track
    ids) and their ``difficulty``."""
    _check_rate(cfg)
    parts, stats = _read(raw_dir, [ref])
    return validate_tracks(conform(parts[0]), f"{raw_dir / ref.files[0]} (scenario {ref.name})"), stats[ref.name]


def read_scenes(raw_dir: Path, refs: list[SceneRef], cfg: ParseConfig) -> tuple[pl.DataFrame, dict[str, dict]]:
    """:func:`read_scene` of each of ``refs`` concatenated in order: one pass per shard, not one per scene."""
    _check_rate(cfg)
    if not refs:
        return pl.DataFrame(), {}
    by_shard: dict[str, list[SceneRef]] = {}
    for ref in refs:
        by_shard.setdefault(ref.files[0], []).append(ref)
    tables, stats = {}, {}
    for shard, group in by_shard.items():
        parts, st = _read(raw_dir, group)
        for ref, part in zip(sorted(group, key=lambda r: r.select[0]), parts):
            tables[ref.name] = validate_tracks(conform(part), f"{raw_dir / shard} (scenario {ref.name})")
        stats |= st
    return pl.concat([tables[r.name] for r in refs], rechunk=False), {r.name: stats[r.name] for r in refs}
