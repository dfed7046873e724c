"""highD adapter on the hand-made triple in tests/data/highd (no real highD rows may be shipped):
centres, downsampling, the direction flip, lanes and classes, checked against the raw rows read
with the csv module; then every kind of bad input, on mutated copies in tmp_path."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import polars as pl
import pytest
from mftraj.config import ParseConfig
from mftraj.pipeline.adapters import highd
from mftraj.pipeline.schema import TRACK_COLUMNS, InputError, validate_tracks
from mftraj.pipeline.synth import SynthConfig, run_synth

DATA = Path(__file__).resolve().parent / "data" / "highd"
CFG = ParseConfig(dataset="highd")
ROLE_DIR = {"01-upper": 1, "01-lower": 2}


def raw_rows(folder: Path = DATA) -> tuple[list[dict], dict[int, dict]]:
    with open(folder / "01_tracks.csv", newline="") as f:
        tracks = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    with open(folder / "01_tracksMeta.csv", newline="") as f:
        meta = {int(r["id"]): r for r in csv.DictReader(f)}
    return tracks, meta


def scenes(folder: Path = DATA, cfg: ParseConfig = CFG) -> dict[str, tuple[pl.DataFrame, dict]]:
    return {ref.name: highd.read_scene(folder, ref, cfg) for ref in highd.list_scenes(folder, cfg)}


def test_listing() -> None:
    refs = highd.list_scenes(DATA, CFG)
    assert [r.name for r in refs] == ["01-lower", "01-upper"]
    assert refs[0].files == ("01_tracks.csv", "01_tracksMeta.csv", "01_recordingMeta.csv")
    assert [r.select for r in refs] == [(2,), (1,)]


def test_against_raw_rows() -> None:
    """Centre, downsampling (frame 1 kept, then every 5th), canonical frame/t, lane, size, class."""
    tracks, meta = raw_rows()
    x_off = max(r["x"] + r["width"] for r in tracks)  # the documented upper-scene offsets
    y_off = 16.43  # max(upperLaneMarkings) of 01_recordingMeta.csv
    got = scenes()
    for name, (df, stats) in got.items():
        direction = ROLE_DIR[name]
        kept = [
            r
            for r in tracks
            if int(meta[int(r["id"])]["drivingDirection"]) == direction and (r["frame"] - 1) % 5 == 0
        ]
        kept.sort(key=lambda r: (r["id"], r["frame"]))
        assert df.height == len(kept)
        cx = [r["x"] + r["width"] / 2 for r in kept]
        cy = [r["y"] + r["height"] / 2 for r in kept]
        if direction == 1:
            cx, cy = [x_off - v for v in cx], [y_off - v for v in cy]
        assert df["x"].to_list() == cx and df["y"].to_list() == cy
        assert df["agent"].to_list() == [int(r["id"]) for r in kept]
        assert df["frame"].to_list() == [int(r["frame"] - 1) // 5 for r in kept]
        assert df["t"].to_list() == [(int(r["frame"] - 1) // 5) / 5 for r in kept]
        assert df["lane"].to_list() == [int(r["laneId"]) for r in kept]
        assert df["length"].to_list() == pytest.approx([r["width"] for r in kept])  # float32
        assert df["width"].to_list() == pytest.approx([r["height"] for r in kept])
        cls = {"Car": "car", "Truck": "truck"}
        assert df["agent_type"].to_list() == [cls[meta[int(r["id"])]["class"]] for r in kept]
        assert (
            (df["role"] == "other").all() and (df["dataset"] == "highd").all() and (df["scene"] == name).all()
        )
        assert list(df.columns) == TRACK_COLUMNS
        validate_tracks(df)
        assert stats["step"] == 5 and stats["frame_rate_hz"] == 25.0 and stats["duplicates_dropped"] == 0
        assert stats["flipped"] == (direction == 1)
        assert stats["x_offset_m"] == (x_off if direction == 1 else 0.0)


def test_downsampling_counts() -> None:
    # vehicle frames: 1: 1-30, 2: 5-27, 3: 1-25, 4: 10-40; kept frames are 1, 6, 11, ...
    counts = {name: dict(df.group_by("agent").len().iter_rows()) for name, (df, _) in scenes().items()}
    assert counts == {"01-lower": {1: 6, 2: 5}, "01-upper": {3: 5, 4: 6}}
    df2 = scenes(cfg=ParseConfig(dataset="highd", rate_hz=12.5))["01-lower"][0]
    assert dict(df2.group_by("agent").len().iter_rows()) == {1: 15, 2: 12}  # step 2: odd frames
    full = scenes(cfg=ParseConfig(dataset="highd", rate_hz=25.0))
    assert full["01-lower"][0].height == 30 + 23 and full["01-upper"][0].height == 25 + 31
    assert full["01-upper"][0]["t"].to_list()[:3] == [0.0, 1 / 25, 2 / 25]


def test_direction_flip_forward_and_right() -> None:
    got = scenes()
    for name, (df, _) in got.items():
        # +x forward in both scenes: x strictly increases along every track
        inc = df.group_by("agent").agg((pl.col("x").diff().drop_nulls() > 0).all().alias("up"))
        assert inc["up"].all(), name
        assert (df["x"] >= 0).all() and (df["y"] >= 0).all(), name
    # +y is the driver's right: the truck lane (rightmost) lies at larger y than the car lane
    upper = got["01-upper"][0]
    assert upper.filter(pl.col("lane") == 2)["y"].min() > upper.filter(pl.col("lane") == 3)["y"].max()
    lower = got["01-lower"][0]
    assert (
        lower.filter(pl.col("agent") == 2)["y"].min()
        > lower.filter((pl.col("agent") == 1) & (pl.col("lane") == 5))["y"].max()
    )
    assert got["01-upper"][1]["lane_markings_m"] == pytest.approx([0.0, 3.84, 7.92])


def test_lane_change_and_classes() -> None:
    df = scenes()["01-lower"][0]
    car = df.filter(pl.col("agent") == 1)
    assert car["lane"].to_list() == [5, 5, 5, 5, 6, 6]  # the hand-made lane change at frame 21
    assert car["y"].to_list() == sorted(car["y"].to_list())  # moving right: y grows
    types = dict(
        pl.concat([d for d, _ in scenes().values()]).select("agent", "agent_type").unique().iter_rows()
    )
    assert types == {1: "car", 2: "truck", 3: "car", 4: "truck"}


def test_synth_output_parses(tmp_path: Path) -> None:
    """The simulator's highD triple (mftraj.pipeline.synth) goes through the adapter unchanged."""
    run_synth("highd", tmp_path, SynthConfig(duration_s=8.0, warmup_s=20.0))
    got = scenes(tmp_path)
    assert sorted(got) == ["01-lower", "01-upper"]
    for name, (df, stats) in got.items():
        assert df.height > 0 and stats["duplicates_dropped"] == 0, name
        validate_tracks(df)
        assert (
            df.group_by("agent").agg((pl.col("x").diff().drop_nulls() > 0).all().alias("up"))["up"].all()
        ), name
        assert (df["frame"] <= 8.0 * 5).all()


# ------------------------------------------------------------------------------ bad input


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    folder = tmp_path / "raw"
    shutil.copytree(DATA, folder)
    return folder


def lines_of(path: Path) -> list[str]:
    return path.read_text().splitlines()


def put(path: Path, lines: list[str], final_newline: bool = True) -> None:
    path.write_text("\n".join(lines) + ("\n" if final_newline else ""))


def edit(path: Path, line: int, column: str, value: str) -> None:
    """Set ``column`` of physical line ``line`` (1-based) to ``value``."""
    rows = lines_of(path)
    header = rows[0].split(",")
    fields = rows[line - 1].split(",")
    fields[header.index(column)] = value
    rows[line - 1] = ",".join(fields)
    put(path, rows)


def error(folder: Path, match: str, scene: str = "01-lower", cfg: ParseConfig = CFG) -> str:
    ref = {r.name: r for r in highd.list_scenes(folder, cfg)}[scene]
    with pytest.raises(InputError) as e:
        highd.read_scene(folder, ref, cfg)
    msg = str(e.value)
    assert "\n" not in msg and str(folder) in msg, msg
    assert match in msg, msg
    return msg


def test_bad_folders(tmp_path: Path, raw: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        highd.list_scenes(tmp_path / "nope", CFG)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="raw folder is empty"):
        highd.list_scenes(tmp_path / "empty", CFG)
    (tmp_path / "empty" / "1.csv").write_text("TIMESTAMP\n")
    with pytest.raises(InputError, match=r"no highD recordings \(\*_tracks.csv\) among 1 files"):
        highd.list_scenes(tmp_path / "empty", CFG)
    (raw / "01_tracksMeta.csv").unlink()
    with pytest.raises(InputError, match="01_tracks.csv: recording 01 has no 01_tracksMeta.csv"):
        highd.list_scenes(raw, CFG)


def test_wrong_dataset(raw: Path) -> None:
    put(raw / "01_tracks.csv", ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME", "1.0,a,AV,1.0,2.0,PIT"])
    error(raw, "01_tracks.csv: line 1: wrong dataset: the header matches the Argoverse 1 scenario layout")
    shutil.copy(raw / "01_recordingMeta.csv", raw / "01_tracksMeta.csv")  # a meta file in the wrong place
    error(raw, "01_tracksMeta.csv: line 1: wrong dataset: the header matches the highD recordingMeta layout")


def test_missing_and_extra_columns(raw: Path) -> None:
    p = raw / "01_tracks.csv"
    put(p, [",".join(ln.split(",")[:-1]) for ln in lines_of(p)])
    error(raw, "01_tracks.csv: line 1: missing columns ['laneId']")
    shutil.copy(DATA / "01_tracks.csv", p)
    put(p, [ln + (",extra" if i == 0 else ",0") for i, ln in enumerate(lines_of(p))])
    error(raw, "01_tracks.csv: line 1: extra columns ['extra']")


def test_non_numeric(raw: Path) -> None:
    edit(raw / "01_tracks.csv", 7, "x", "12;5")
    error(raw, "01_tracks.csv: line 7, column x: '12;5' is not a number")
    shutil.copy(DATA / "01_tracks.csv", raw / "01_tracks.csv")
    edit(raw / "01_tracks.csv", 9, "laneId", "5.0")
    error(raw, "line 9, column laneId: '5.0' is not an integer")


def test_truncated_last_line(raw: Path) -> None:
    p = raw / "01_tracks.csv"
    rows = lines_of(p)
    cut = rows[-1][:20]
    put(p, rows[:-1] + [cut], final_newline=False)
    n = cut.count(",") + 1
    error(raw, f"01_tracks.csv: line {len(rows)}: truncated last line ({n} of 25 fields)", scene="01-upper")


def test_duplicates_kept_first(raw: Path) -> None:
    p = raw / "01_tracks.csv"
    rows = lines_of(p)
    dup = rows[3].split(",")  # vehicle 1 (lower), frame 3
    dup[2] = "999.00"
    put(p, rows[:4] + [",".join(dup)] + rows[4:])
    got = scenes(raw)
    assert got["01-lower"][1]["duplicates_dropped"] == 1 and got["01-upper"][1]["duplicates_dropped"] == 0
    assert got["01-lower"][0].equals(
        scenes()["01-lower"][0]
    )  # the first row won (frame 3 is not kept anyway)
    put(p, rows[:2] + [rows[1].replace(",10.00,", ",999.00,")] + rows[2:])  # duplicate of kept frame 1
    df, stats = scenes(raw)["01-lower"]
    assert stats["duplicates_dropped"] == 1 and 999.0 + 2.25 not in df["x"].to_list()


def test_frames_not_increasing(raw: Path) -> None:
    p = raw / "01_tracks.csv"
    rows = lines_of(p)
    rows[5], rows[6] = rows[6], rows[5]  # vehicle 1: frames 4, 6, 5, 7
    put(p, rows)
    error(raw, "01_tracks.csv: line 7, column frame: frame 5 does not increase")


def test_nan_and_inf(raw: Path) -> None:
    edit(raw / "01_tracks.csv", 4, "x", "NaN")
    error(raw, "01_tracks.csv: line 4, column x: nan is not a finite number")
    shutil.copy(DATA / "01_tracks.csv", raw / "01_tracks.csv")
    upper_line = next(i for i, ln in enumerate(lines_of(raw / "01_tracks.csv"), 1) if ln.split(",")[1] == "3")
    edit(raw / "01_tracks.csv", upper_line + 2, "height", "inf")
    error(raw, f"line {upper_line + 2}, column height: inf is not a finite number", scene="01-upper")
    lower = next(r for r in highd.list_scenes(raw, CFG) if r.name == "01-lower")
    assert highd.read_scene(raw, lower, CFG)[0].height == 11  # the other direction is unaffected


def test_meta_values(raw: Path) -> None:
    edit(raw / "01_tracksMeta.csv", 3, "class", "Bus")
    error(raw, "01_tracksMeta.csv: line 3, column class: unknown class 'Bus'")
    shutil.copy(DATA / "01_tracksMeta.csv", raw / "01_tracksMeta.csv")
    edit(raw / "01_tracksMeta.csv", 4, "drivingDirection", "3")
    error(raw, "01_tracksMeta.csv: line 4, column drivingDirection: 3 is not a driving direction")
    shutil.copy(DATA / "01_tracksMeta.csv", raw / "01_tracksMeta.csv")
    put(raw / "01_tracksMeta.csv", lines_of(raw / "01_tracksMeta.csv")[:-1])  # vehicle 4 gone
    error(raw, "column id: id 4 is not in 01_tracksMeta.csv")


def test_recording_meta(raw: Path) -> None:
    p = raw / "01_recordingMeta.csv"
    edit(p, 2, "frameRate", "24")
    error(
        raw,
        "01_recordingMeta.csv: line 2, column frameRate: 24 Hz is not an integer multiple of the canonical rate 5 Hz",
    )
    shutil.copy(DATA / "01_recordingMeta.csv", p)
    error(
        raw,
        "not an integer multiple of the canonical rate 10 Hz",
        cfg=ParseConfig(dataset="highd", rate_hz=10.0),
    )
    edit(p, 2, "upperLaneMarkings", "8.51;x;16.43")
    error(raw, "line 2, column upperLaneMarkings: '8.51;x;16.43' is not a ';'-separated list of numbers")
    shutil.copy(DATA / "01_recordingMeta.csv", p)
    rows = lines_of(p)
    put(p, rows + rows[1:])
    error(raw, "01_recordingMeta.csv: 2 data rows")
