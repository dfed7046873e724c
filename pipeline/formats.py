"""The column lists of every raw format, declared once for the adapters, ``synth`` and ``check``.

Each list is in the order the real files have. Where an adapter reads a file with an explicit
schema the list is that schema (column -> polars dtype; ``tuple(SCHEMA)`` is the column list);
NGSIM's layouts are plain name tuples because its readers parse every field as a float and
check integers afterwards. ``data_manifests/*.json`` documents the same columns with units and
descriptions; ``tests/test_check.py`` fails when the two disagree.
"""

from __future__ import annotations

import polars as pl
import pyarrow as pa

_F, _I, _S = pl.Float64(), pl.Int64(), pl.String()

# ------------------------------------------------------------------------------------ NGSIM

# The original whitespace ``trajectories-*.txt`` files: 18 fields a line, no header.
NGSIM_TXT_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
    "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding",
    "Following", "Space_Headway", "Time_Headway",
)  # fmt: skip
# The six arterial columns the data.transportation.gov export inserts after Lane_ID.
NGSIM_ZONE_COLUMNS: tuple[str, ...] = ("O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement")
# The export, spelled as it is published (``v_length`` in lower case; names are compared without
# case, so the adapter accepts either spelling). ``Location`` is absent from single-site excerpts.
NGSIM_CSV_COLUMNS: tuple[str, ...] = (
    *NGSIM_TXT_COLUMNS[:8], "v_length", *NGSIM_TXT_COLUMNS[9:14], *NGSIM_ZONE_COLUMNS,
    *NGSIM_TXT_COLUMNS[14:], "Location",
)  # fmt: skip
NGSIM_LOCATIONS: tuple[str, ...] = ("us-101", "i-80", "peachtree", "lankershim")
NGSIM_RATE_HZ = 10.0  # Frame_ID steps, and Global_Time advances 100 ms a frame

# ------------------------------------------------------------------------------------ highD

HIGHD_TRACKS: dict[str, pl.DataType] = {
    "frame": _I, "id": _I, "x": _F, "y": _F, "width": _F, "height": _F,
    "xVelocity": _F, "yVelocity": _F, "xAcceleration": _F, "yAcceleration": _F,
    "frontSightDistance": _F, "backSightDistance": _F, "dhw": _F, "thw": _F, "ttc": _F,
    "precedingXVelocity": _F, "precedingId": _I, "followingId": _I, "leftPrecedingId": _I,
    "leftAlongsideId": _I, "leftFollowingId": _I, "rightPrecedingId": _I, "rightAlongsideId": _I,
    "rightFollowingId": _I, "laneId": _I,
}  # fmt: skip
HIGHD_TRACKS_META: dict[str, pl.DataType] = {
    "id": _I, "width": _F, "height": _F, "initialFrame": _I, "finalFrame": _I, "numFrames": _I,
    "class": _S, "drivingDirection": _I, "traveledDistance": _F, "minXVelocity": _F,
    "maxXVelocity": _F, "meanXVelocity": _F, "minDHW": _F, "minTHW": _F, "minTTC": _F,
    "numLaneChanges": _I,
}  # fmt: skip
HIGHD_RECORDING_META: dict[str, pl.DataType] = {
    "id": _I, "frameRate": _F, "locationId": _I, "speedLimit": _F, "month": _S, "weekDay": _S,
    "startTime": _S, "duration": _F, "totalDrivenDistance": _F, "totalDrivenTime": _F,
    "numVehicles": _I, "numCars": _I, "numTrucks": _I, "upperLaneMarkings": _S,
    "lowerLaneMarkings": _S,
}  # fmt: skip
# The file suffixes of one recording, in the order of the three schemas above.
HIGHD_SUFFIXES: tuple[str, ...] = ("_tracks.csv", "_tracksMeta.csv", "_recordingMeta.csv")
HIGHD_RATE_HZ = 25.0  # the frameRate of every released recording (the adapter reads it per file)

# ----------------------------------------------------- the drone family: inD, rounD, exiD, uniD

# levelXdata's later datasets keep highD's triplet (``XX_tracks.csv``, ``XX_tracksMeta.csv``,
# ``XX_recordingMeta.csv``) but not its columns. What the adapter needs of each file, the same in
# all four (``docs/datasets.md`` gives the source of every name); any further column is ignored
# and listed in the manifest of the preprocessed folder. ``frame`` counts from 0.
LEVELX_TRACKS_NEEDED: dict[str, pl.DataType] = {
    "recordingId": _I, "trackId": _I, "frame": _I, "xCenter": _F, "yCenter": _F, "heading": _F,
    "width": _F, "length": _F,
}  # fmt: skip
LEVELX_TRACKS_META_NEEDED: dict[str, pl.DataType] = {"trackId": _I, "class": _S}
LEVELX_RECORDING_META_NEEDED: dict[str, pl.DataType] = {"recordingId": _I, "locationId": _I, "frameRate": _F}
# The whole layouts as synth writes them: inD's, which rounD and uniD share (ika-rwth-aachen/
# drone-dataset-tools reads these names). exiD adds lane-level columns, several semicolon-separated
# where a vehicle is on two lanelets; their names are those public exiD readers use, but their full
# list and order could not be established from public sources: synth writes these, in this order.
LEVELX_TRACKS: tuple[str, ...] = (
    "recordingId", "trackId", "frame", "trackLifetime", "xCenter", "yCenter", "heading", "width",
    "length", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration", "lonVelocity",
    "latVelocity", "lonAcceleration", "latAcceleration",
)  # fmt: skip
EXID_TRACKS_EXTRA: tuple[str, ...] = (
    "traveledDistance", "latLaneCenterOffset", "laneWidth", "laneletId", "laneChange", "lonLaneletPos",
    "laneletLength", "leadId", "rearId", "leftLeadId", "leftRearId", "leftAlongsideId", "rightLeadId",
    "rightRearId", "rightAlongsideId",
)  # fmt: skip
LEVELX_TRACKS_META: tuple[str, ...] = (
    "recordingId", "trackId", "initialFrame", "finalFrame", "numFrames", "width", "length", "class",
)  # fmt: skip
LEVELX_RECORDING_META: tuple[str, ...] = (
    "recordingId", "locationId", "frameRate", "speedLimit", "weekday", "startTime", "duration",
    "numTracks", "numVehicles", "numVRUs", "latLocation", "lonLocation", "xUtmOrigin", "yUtmOrigin",
    "orthoPxToMeter",
)  # fmt: skip
# class -> canonical agent_type: the union of the four datasets' classes, as davaxe/dronalize's
# levelX loader maps them (inD: car, truck_bus, pedestrian, bicycle; rounD and exiD add van,
# truck, trailer, bus, motorcycle; animal is a class there too)
LEVELX_CLASSES: dict[str, str] = {
    "car": "car", "van": "car", "truck": "truck", "truck_bus": "truck", "trailer": "truck", "bus": "bus",
    "motorcycle": "motorcycle", "bicycle": "cyclist", "pedestrian": "pedestrian", "animal": "unknown",
}  # fmt: skip
LEVELX_RATE_HZ = 25.0  # the frameRate of the released recordings (read per file)

# ------------------------------------------------------------------------------ INTERACTION

# ``recorded_trackfiles/<location>/vehicle_tracks_NNN.csv``; the pedestrian files have the first
# eight columns (ids ``P1``...). The prediction challenge's CSVs put ``case_id`` first (written as
# a float, ``1.0``); its test files hold 10 frames and add ``track_to_predict`` and
# ``interesting_agent``. psi_rad, length and width are empty for pedestrians/bicycles.
INTERACTION_VEHICLE: tuple[str, ...] = (
    "track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length", "width",
)  # fmt: skip
INTERACTION_PEDESTRIAN: tuple[str, ...] = INTERACTION_VEHICLE[:8]
INTERACTION_CASES: tuple[str, ...] = ("case_id", *INTERACTION_VEHICLE)
INTERACTION_TEST_EXTRA: tuple[str, ...] = ("track_to_predict", "interesting_agent")
INTERACTION_RATE_HZ = 10.0  # timestamp_ms advances 100 ms a frame

# ------------------------------------------------------------------------------ Argoverse 1

ARGOVERSE1: dict[str, pl.DataType] = {
    "TIMESTAMP": _F,  # s
    "TRACK_ID": _S,
    "OBJECT_TYPE": _S,
    "X": _F,  # m, city frame
    "Y": _F,  # m, city frame
    "CITY_NAME": _S,
}
ARGOVERSE1_RATE_HZ = 10.0  # nominal; the adapter snaps the irregular timestamps to this grid

# ------------------------------------------------------------------------------ Argoverse 2

# ``scenario_<id>.parquet`` as released (Arrow types as the files store them); the last two
# columns are not in every release. The adapter checks kinds (any integer, float or string type),
# ``synth argoverse2`` writes exactly this schema.
ARGOVERSE2: pa.Schema = pa.schema([
    ("observed", pa.bool_()),  # timestep < 50; redundant with timestep and not kept
    ("track_id", pa.string()), ("object_type", pa.string()), ("object_category", pa.int64()),
    ("timestep", pa.int64()),
    ("position_x", pa.float64()), ("position_y", pa.float64()),  # m, city frame
    ("heading", pa.float64()),  # rad
    ("velocity_x", pa.float64()), ("velocity_y", pa.float64()),  # m/s
    ("scenario_id", pa.string()),
    ("start_timestamp", pa.float64()), ("end_timestamp", pa.float64()),  # ns
    ("num_timestamps", pa.int64()), ("focal_track_id", pa.string()), ("city", pa.string()),
    ("map_id", pa.uint64()), ("slice_id", pa.string()),
])  # fmt: skip
ARGOVERSE2_OPTIONAL: tuple[str, ...] = ("map_id", "slice_id")
ARGOVERSE2_RATE_HZ = 10.0  # timestep is already a regular 10 Hz grid


def arrow_kind(t: pa.DataType) -> str:
    """The kind a column of an Arrow type has in a manifest and in the adapters' checks."""
    if pa.types.is_boolean(t):
        return "bool"
    if pa.types.is_integer(t):
        return "int"
    if pa.types.is_floating(t):
        return "float"
    return "str" if pa.types.is_string(t) or pa.types.is_large_string(t) else str(t)
