"""The drone family (inD, rounD, exiD, uniD) on files ``mftraj synth`` writes in each layout (no
real rows of these datasets may be shipped or are obtainable here): the layouts, every kept row
against the raw rows read with the csv module, the downsampling, every kind of bad input (one
line naming the file, line and column), the graph features against networkx, and the
by-recording split through the whole preprocess."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mftraj.config import FeaturesConfig, ImputeConfig, ParseConfig, SamplesConfig
from mftraj.pipeline import formats
from mftraj.pipeline.adapters import get_adapter, levelx
from mftraj.pipeline.features import compute_centralities
from mftraj.pipeline.impute import compute_imputed
from mftraj.pipeline.samples import recording_splits, resolve
from mftraj.pipeline.schema import TRACK_COLUMNS, InputError
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import SynthConfig, run_synth
from nx_reference import assert_matches_oracle, oracle_centralities

DRONE = ("ind", "round", "exid", "unid")
SYNTH = SynthConfig(n_recordings=2, duration_s=40.0, seed=3)


@pytest.fixture(scope="module")
def raw_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("drone")
    for d in DRONE:
        run_synth(d, root / d, SYNTH)
    return root


def header(path: Path) -> list[str]:
    return path.read_text().split("\n", 1)[0].split(",")


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def scenes(folder: Path, dataset: str) -> dict[str, tuple[pl.DataFrame, dict]]:
    ad = get_adapter(dataset)
    cfg = ParseConfig(dataset=dataset)
    return {ref.name: ad.read_scene(folder, ref, cfg) for ref in ad.list_scenes(folder, cfg)}


@pytest.mark.parametrize("dataset", DRONE)
def test_synth_writes_the_layout(raw_root: Path, dataset: str) -> None:
    data = raw_root / dataset / "data"
    assert sorted(p.name for p in data.iterdir()) == [f"{i:02d}_{s}.csv" for i in range(2)
                                                      for s in ("recordingMeta", "tracks", "tracksMeta")]
    extra = formats.EXID_TRACKS_EXTRA if dataset == "exid" else ()
    assert header(data / "00_tracks.csv") == [*formats.LEVELX_TRACKS, *extra]
    assert header(data / "01_tracksMeta.csv") == list(formats.LEVELX_TRACKS_META)
    assert header(data / "01_recordingMeta.csv") == list(formats.LEVELX_RECORDING_META)
    (rec,) = rows(data / "01_recordingMeta.csv")
    assert rec["recordingId"] == "1" and float(rec["frameRate"]) == 25.0
    classes = {r["class"] for i in range(2) for r in rows(data / f"{i:02d}_tracksMeta.csv")}
    assert classes <= set(formats.LEVELX_CLASSES)
    if dataset in ("ind", "unid"):
        assert {"pedestrian", "bicycle"} & classes  # the vulnerable road users these sites are about
    # the same seed gives the same bytes; one recording does not depend on how many are written
    again = run_synth(dataset, raw_root / f"{dataset}-again", SynthConfig(n_recordings=1, duration_s=40.0, seed=3))
    assert again[0].read_bytes() == (data / again[0].name).read_bytes()


@pytest.mark.parametrize("dataset", DRONE)
def test_against_raw_rows(raw_root: Path, dataset: str) -> None:
    """Every 5th frame from frame 0, centre positions unchanged, trackId, sizes and the class map."""
    folder = raw_root / dataset
    got = scenes(folder, dataset)
    assert list(got) == ["00", "01"]
    for name, (df, stats) in got.items():
        assert df.columns == list(TRACK_COLUMNS)
        raw = rows(folder / "data" / f"{name}_tracks.csv")
        meta = {r["trackId"]: r["class"] for r in rows(folder / "data" / f"{name}_tracksMeta.csv")}
        kept = sorted((r for r in raw if int(r["frame"]) % 5 == 0), key=lambda r: (int(r["trackId"]), int(r["frame"])))
        assert 0 < df.height == len(kept) < len(raw)
        df = df.sort("agent", "frame")
        assert df["agent"].to_list() == [int(r["trackId"]) for r in kept]
        assert df["frame"].to_list() == [int(r["frame"]) // 5 for r in kept]
        np.testing.assert_allclose(df["t"].to_numpy(), [int(r["frame"]) / 25 for r in kept], rtol=1e-6)
        np.testing.assert_array_equal(df["x"].to_numpy(), [float(r["xCenter"]) for r in kept])
        np.testing.assert_array_equal(df["y"].to_numpy(), [float(r["yCenter"]) for r in kept])
        np.testing.assert_allclose(df["length"].to_numpy(), [float(r["length"]) for r in kept], rtol=1e-6)
        assert df["agent_type"].to_list() == [formats.LEVELX_CLASSES[meta[r["trackId"]]] for r in kept]
        assert set(df["dataset"]) == {dataset} and set(df["scene"]) == {name} and set(df["role"]) == {"other"}
        assert df["lane"].null_count() == df.height
        assert stats["step"] == 5 and stats["frame_rate_hz"] == 25.0 and stats["recording"] == int(name)
        assert stats["duplicates_dropped"] == 0
        # what is not read is said so, per file (exiD's lanelet columns among them)
        title = levelx.TITLES[dataset]
        extra = formats.EXID_TRACKS_EXTRA if dataset == "exid" else ()
        assert stats["ignored_columns"] == {
            f"{title} {role}": [c for c in layout if c not in needed] for role, layout, needed in (
                ("recordingMeta", formats.LEVELX_RECORDING_META, formats.LEVELX_RECORDING_META_NEEDED),
                ("tracksMeta", formats.LEVELX_TRACKS_META, formats.LEVELX_TRACKS_META_NEEDED),
                ("tracks", (*formats.LEVELX_TRACKS, *extra), formats.LEVELX_TRACKS_NEEDED))}


def test_the_family_shares_one_reader_under_four_names() -> None:
    for d in DRONE:
        ad = get_adapter(d)
        assert ad.DATASET == d and ad.RATE_HZ == levelx.RATE_HZ == 5.0
    assert get_adapter("roundd") is get_adapter("round")


def test_rate_option(raw_root: Path) -> None:
    (df, stats), _ = scenes(raw_root / "ind", "ind").values()
    ad = get_adapter("ind")
    ref = ad.list_scenes(raw_root / "ind", ParseConfig(dataset="ind"))[0]
    fine, fine_stats = ad.read_scene(raw_root / "ind", ref, ParseConfig(dataset="ind", rate_hz=25.0))
    assert fine_stats["step"] == 1 and fine.height > 4 * df.height
    with pytest.raises(InputError, match=r"01_recordingMeta.csv: line 2, column frameRate: 25 Hz is not an integer "
                                         r"multiple of the canonical rate 10.5 Hz"):
        ad.read_scene(raw_root / "ind", ad.list_scenes(raw_root / "ind", ParseConfig())[1],
                      ParseConfig(dataset="ind", rate_hz=10.5))


# ------------------------------------------------------------------------------ bad input


@pytest.fixture
def raw(tmp_path: Path, raw_root: Path) -> Path:
    shutil.copytree(raw_root / "round" / "data", tmp_path / "raw")
    return tmp_path / "raw"


def edit(path: Path, line: int, column: str, value: str) -> None:
    """Set ``column`` of physical line ``line`` (1 = header) of a CSV."""
    lines = path.read_text().split("\n")
    col = lines[0].split(",").index(column)
    cells = lines[line - 1].split(",")
    cells[col] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines))


def error(folder: Path, match: str, scene: str = "00", dataset: str = "round") -> str:
    ad = get_adapter(dataset)
    cfg = ParseConfig(dataset=dataset)
    ref = {r.name: r for r in ad.list_scenes(folder, cfg)}[scene]
    with pytest.raises(InputError) as e:
        ad.read_scene(folder, ref, cfg)
    msg = str(e.value)
    assert "\n" not in msg and str(folder) in msg, msg
    assert match in msg, msg
    return msg


def test_bad_folders(tmp_path: Path, raw: Path) -> None:
    ad, cfg = get_adapter("round"), ParseConfig(dataset="round")
    with pytest.raises(InputError, match="does not exist"):
        ad.list_scenes(tmp_path / "nope", cfg)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="raw folder is empty"):
        ad.list_scenes(tmp_path / "empty", cfg)
    (tmp_path / "empty" / "x.csv").write_text("a\n")
    with pytest.raises(InputError, match=r"no rounD recordings \(\*_tracks.csv\) among 1 files"):
        ad.list_scenes(tmp_path / "empty", cfg)
    (raw / "01_tracksMeta.csv").unlink()
    with pytest.raises(InputError, match="01_tracks.csv: recording 01 has no 01_tracksMeta.csv beside it"):
        ad.list_scenes(raw, cfg)


def test_bad_headers(raw: Path, raw_root: Path) -> None:
    p = raw / "00_tracks.csv"
    text = p.read_text()
    p.write_text(text.replace("xCenter", "xCentre", 1))
    error(raw, "00_tracks.csv: line 1: missing columns ['xCenter']")
    # a highD tracks file where a drone one belongs is named for what it is
    shutil.copy(Path(__file__).resolve().parent / "data" / "highd" / "01_tracks.csv", p)
    error(raw, "00_tracks.csv: line 1: wrong dataset: the header matches the highD tracks layout")
    p.write_text(text)
    (raw / "00_recordingMeta.csv").write_text("recordingId,locationId,frameRate\n")
    error(raw, "00_recordingMeta.csv: no data rows after the header")


def test_bad_values(raw: Path, raw_root: Path) -> None:
    src = raw_root / "round" / "data"
    cases = [
        ("00_tracks.csv", 5, "xCenter", "abc", "00_tracks.csv: line 5, column xCenter: 'abc' is not a number"),
        ("00_tracks.csv", 7, "yCenter", "nan", "00_tracks.csv: line 7, column yCenter: nan is not a finite number"),
        ("00_tracks.csv", 4, "recordingId", "3", "00_tracks.csv: line 4, column recordingId: 3 is not the recording "
                                                 "of 00_recordingMeta.csv (0)"),
        ("00_tracks.csv", 6, "trackId", "999", "00_tracks.csv: line 6, column trackId: trackId 999 is not in "
                                               "00_tracksMeta.csv"),
        ("00_tracks.csv", 3, "frame", "-5", "00_tracks.csv: line 3, column frame: frame -5 < 0"),
        ("00_tracksMeta.csv", 3, "class", "spaceship", "00_tracksMeta.csv: line 3, column class: unknown class "
                                                       "'spaceship'"),
        ("00_tracksMeta.csv", 3, "trackId", "0", "00_tracksMeta.csv: line 3, column trackId: trackId 0 is listed "
                                                 "twice"),
        ("00_recordingMeta.csv", 2, "frameRate", "24", "00_recordingMeta.csv: line 2, column frameRate: 24 Hz is not "
                                                       "an integer multiple of the canonical rate 5 Hz"),
        ("00_recordingMeta.csv", 2, "frameRate", "0", "00_recordingMeta.csv: line 2, column frameRate: 0.0 is not a "
                                                      "positive frame rate"),
    ]
    for name, line, col, value, msg in cases:
        edit(raw / name, line, col, value)
        error(raw, msg)
        shutil.copy(src / name, raw / name)


def test_frames_must_increase_and_duplicates_are_dropped(raw: Path) -> None:
    p = raw / "00_tracks.csv"
    lines = p.read_text().split("\n")
    p.write_text("\n".join([*lines[:3], lines[2], *lines[3:]]))  # line 3 repeated as line 4
    (df, stats) = scenes(raw, "round")["00"]
    assert stats["duplicates_dropped"] == 1
    lines[2], lines[3] = lines[3], lines[2]  # the first track's 2nd and 3rd frames swapped
    p.write_text("\n".join(lines))
    msg = error(raw, "00_tracks.csv: line 4, column frame: frame ")
    assert msg.endswith("does not increase over the earlier rows of its id"), msg


# ------------------------------------------------------------------------------ features, protocol, splits


def test_graph_features_match_networkx(raw_root: Path) -> None:
    """The centralities of every road user at a few frames, against networkx on the same positions."""
    parsed = pl.concat([df for df, _ in scenes(raw_root / "ind", "ind").values()])
    tracks = compute_imputed(parsed, ImputeConfig(), 5.0)
    cfg = FeaturesConfig()
    obs = tracks.filter(pl.col("observed")).sort("scene", "frame", "agent")
    ours = compute_centralities(obs, cfg)
    busiest = obs.group_by("scene", "frame").len().sort("len", "scene", "frame", descending=True).head(4)
    for scene, frame, n in busiest.iter_rows():
        rows_ = ((obs["scene"] == scene) & (obs["frame"] == frame)).to_numpy()
        pos = obs.filter(pl.Series(rows_)).select("x", "y").to_numpy()
        ref, graph, eig_atol = oracle_centralities(pos, cfg.radius_m, 0, cfg.d_min_m, cfg.katz_alpha_rel, lattice=False)
        assert n >= 5 and graph.number_of_edges() > 0
        assert_matches_oracle(ours[rows_], ref, eig_atol)


def test_protocol_defaults() -> None:
    for d in DRONE:
        p = resolve(SamplesConfig(), d, 5.0)
        assert (p.history, p.future, p.split, p.neighbours, p.per_scenario) == (11, 25, "recording", "radius", False)
    assert resolve(SamplesConfig(split="vehicle-id"), "ind", 5.0).split == "vehicle-id"  # still possible


def test_recording_splits_are_whole_recordings_spread_over_the_list() -> None:
    scenes_ = {f"{i:02d}": [f"data/{i:02d}_tracks.csv"] for i in range(33)}  # inD's 33 recordings
    got = recording_splits(scenes_, (0.7, 0.8))
    counts = {s: sum(v == s for v in got.values()) for s in ("train", "val", "test")}
    assert counts == {"train": 23, "val": 3, "test": 7}
    # inD numbers its recordings location by location (7-17, 18-29, 30-32, 0-6): every block of
    # 12 holds a test recording
    test = sorted(int(k) for k, v in got.items() if v == "test")
    assert all(any(a <= t < a + 12 for t in test) for a in range(0, 22))
    assert recording_splits(scenes_, (0.7, 0.8)) == got  # a pure function of the names
    # rounD's 24, exiD's 93: the counts of a plain 70 / 10 / 20 cut
    for n, want in ((24, (17, 2, 5)), (93, (65, 9, 19)), (10, (7, 1, 2)), (4, (2, 1, 1)), (3, (1, 1, 1)), (2, (2, 0, 0))):
        s = recording_splits({f"{i:02d}": [f"{i:02d}_tracks.csv"] for i in range(n)}, (0.7, 0.8))
        assert tuple(sum(v == sp for v in s.values()) for sp in ("train", "val", "test")) == want, n
    # highD's two scenes of a recording go to one split
    hd = {"01-upper": ["01_tracks.csv"], "01-lower": ["01_tracks.csv"], "02-upper": ["02_tracks.csv"],
          "02-lower": ["02_tracks.csv"]}
    s = recording_splits(hd, (0.5, 0.5))
    assert s["01-upper"] == s["01-lower"] and s["02-upper"] == s["02-lower"]


def test_preprocess_splits_by_recording(tmp_path: Path) -> None:
    """Ten recordings through the whole preprocess: 7 / 1 / 2 recordings, no road user in two splits."""
    raw = tmp_path / "raw"
    run_synth("unid", raw, SynthConfig(n_recordings=10, duration_s=20.0, seed=5))
    out = tmp_path / "out"
    run_preprocess("unid", raw, out, workers=1, progress=False)
    samples = pl.read_parquet(out / "samples")
    per_scene = samples.group_by("scene").agg(pl.col("split").unique())
    assert per_scene["split"].list.len().max() == 1  # a recording is in one split
    by_split = per_scene.with_columns(split=pl.col("split").list.first()).group_by("split").len()
    assert dict(by_split.iter_rows()) == {"train": 7, "val": 1, "test": 2}
    assert samples.select(pl.struct("scene", "agent").n_unique()).item() == (
        samples.group_by("scene", "agent").agg(pl.col("split").n_unique()).height)
    assert samples.group_by("scene", "agent").agg(pl.col("split").n_unique())["split"].max() == 1
    tracks = pl.read_parquet(out / "tracks")
    assert set(tracks["dataset"]) == {"unid"} and tracks["frame"].max() == 20 * 5 - 1
    # info names the protocol the folder was built with
    from mftraj.flows.report import folder_info, format_info

    info = folder_info(out)
    assert info["protocol"] == ("levelX drone recordings: dronalize's 2 s / 5 s windows at highD's 5 Hz, split by "
                                "recording: 2 s history (11 steps with t), 5 s future (25 steps) at 5 Hz, split "
                                "recording, neighbours radius")
    assert format_info(info).splitlines()[1] == f"protocol: {info['protocol']}"


def test_protocol_named_modified_where_options_change_it() -> None:
    from mftraj.pipeline.samples import describe_protocol

    assert ", modified:" not in describe_protocol(SamplesConfig(), "exid", 5.0)
    for cfg, rate in ((SamplesConfig(split="vehicle-id"), 5.0), (SamplesConfig(history_s=3.0), 5.0),
                      (SamplesConfig(split_fractions=(0.6, 0.8)), 5.0), (SamplesConfig(), 25.0)):
        assert ", modified:" in describe_protocol(cfg, "exid", rate), (cfg, rate)
    assert describe_protocol(SamplesConfig(history_s=3.0), "exid", 5.0).endswith(
        "3 s history (16 steps with t), 5 s future (25 steps) at 5 Hz, split recording, neighbours radius")


def test_drone_files_given_as_highd(raw: Path) -> None:
    """The four datasets share their meta layouts: a drone file where highD's belongs names them all."""
    from mftraj.pipeline.adapters import highd

    cfg = ParseConfig(dataset="highd")
    ref = highd.list_scenes(raw, cfg)[0]
    with pytest.raises(InputError) as e:
        highd.read_scene(raw, ref, cfg)
    assert str(e.value) == (f"{raw / '00_recordingMeta.csv'}: line 1: wrong dataset: the header matches the exiD, "
                            "inD, rounD or uniD recordingMeta layout, not the highD recordingMeta layout")
