"""INTERACTION on files in its exact layouts (its licence forbids shipping real rows): the
prediction challenge's case files that ``mftraj synth interaction`` writes, and recordings in the
layout of the official devkit's own public test file (``recorded_trackfiles/.TestScenarioForScripts/
vehicle_tracks_000.csv``: two cars, frames from 1, 100 ms a frame). Every row against the raw rows
read with the csv module, the targets, every kind of bad input, the graph features against
networkx, and the challenge protocol through preprocess and evaluate (K = 6)."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mftraj.config import FeaturesConfig, ImputeConfig, ParseConfig, SamplesConfig
from mftraj.pipeline import formats
from mftraj.pipeline.adapters import interaction
from mftraj.pipeline.features import compute_centralities
from mftraj.pipeline.impute import compute_imputed
from mftraj.pipeline.samples import resolve
from mftraj.pipeline.schema import TRACK_COLUMNS, InputError
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import SynthConfig, run_synth
from nx_reference import assert_matches_oracle, oracle_centralities

CFG = ParseConfig(dataset="interaction")
SYNTH = SynthConfig(n_scenarios=8, seed=2)
LOCS = ("DR_USA_Intersection_EP0", "DR_USA_Roundabout_FT")


@pytest.fixture(scope="module")
def challenge(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("interaction")
    run_synth("interaction", root, SYNTH)
    return root


def header(path: Path) -> list[str]:
    return path.read_text().split("\n", 1)[0].split(",")


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def read_all(folder: Path) -> tuple[pl.DataFrame, dict]:
    return interaction.read_scenes(folder, interaction.list_scenes(folder, CFG), CFG)


def test_synth_writes_the_challenge_layout(challenge: Path) -> None:
    files = sorted(p.relative_to(challenge).as_posix() for p in challenge.rglob("*.csv"))
    assert files == sorted([f"train/{loc}_train.csv" for loc in LOCS] + [f"val/{loc}_val.csv" for loc in LOCS]
                           + [f"test_multi-agent/{loc}_obs.csv" for loc in LOCS])
    assert header(challenge / "train" / f"{LOCS[0]}_train.csv") == list(formats.INTERACTION_CASES)
    assert header(challenge / "test_multi-agent" / f"{LOCS[0]}_obs.csv") == [*formats.INTERACTION_CASES,
                                                                            *formats.INTERACTION_TEST_EXTRA]
    train = rows(challenge / "train" / f"{LOCS[0]}_train.csv")
    assert train[0]["case_id"] == "1.0"  # written as a float, as the challenge's files are
    assert {r["agent_type"] for r in train} == {"car", "pedestrian/bicycle"}
    ped = [r for r in train if r["agent_type"] != "car"]
    assert ped and all(r["psi_rad"] == r["length"] == r["width"] == "" for r in ped)  # empty for pedestrians
    assert all(int(r["timestamp_ms"]) == 100 * int(r["frame_id"]) for r in train)
    test = rows(challenge / "test_multi-agent" / f"{LOCS[0]}_obs.csv")
    assert max(int(r["frame_id"]) for r in test) == 10  # 1 s observed only
    for case in {r["case_id"] for r in test}:  # one interesting agent per case, itself a target
        ego = {r["track_id"] for r in test if r["case_id"] == case and r["interesting_agent"] == "1"}
        assert len(ego) == 1 and all(r["track_to_predict"] == "1" for r in test if r["track_id"] in ego
                                     and r["case_id"] == case)


def test_cases_against_raw_rows(challenge: Path) -> None:
    refs = interaction.list_scenes(challenge, CFG)
    assert len({r.name for r in refs}) == len(refs) > 6
    table, stats = read_all(challenge)
    assert table.columns == list(TRACK_COLUMNS)
    for path in sorted(challenge.rglob("*.csv")):
        raw = rows(path)
        for case in sorted({int(float(r["case_id"])) for r in raw}):
            mine = [r for r in raw if int(float(r["case_id"])) == case]
            scene = f"{path.stem}-{case}"
            got = table.filter(pl.col("scene") == scene).sort("source_id", "frame")
            ids = sorted({r["track_id"] for r in mine})
            mine.sort(key=lambda r: (r["track_id"], int(r["frame_id"])))
            first = min(int(r["frame_id"]) for r in mine)
            assert got.height == len(mine) and stats[scene]["duplicates_dropped"] == 0
            assert got["source_id"].to_list() == [r["track_id"] for r in mine]
            assert got["agent"].to_list() == [ids.index(r["track_id"]) for r in mine]  # rank within the case
            assert got["frame"].to_list() == [int(r["frame_id"]) - first for r in mine]
            np.testing.assert_allclose(got["t"].to_numpy(), [(int(r["frame_id"]) - first) / 10 for r in mine],
                                       rtol=1e-6)
            np.testing.assert_array_equal(got["x"].to_numpy(), [float(r["x"]) for r in mine])
            np.testing.assert_array_equal(got["y"].to_numpy(), [float(r["y"]) for r in mine])
            assert got["agent_type"].to_list() == [interaction.TYPES[r["agent_type"]] for r in mine]
            frames = {t: {int(r["frame_id"]) for r in mine if r["track_id"] == t} for t in ids}
            kind = {r["track_id"]: r["agent_type"] for r in mine}
            if "track_to_predict" in mine[0]:  # test: the file's targets, the ego apart
                want = {r["track_id"]: "av" if r["interesting_agent"] == "1" else "agent"
                        if r["track_to_predict"] == "1" else "other" for r in mine}
                assert stats[scene]["frames"] == 10
            else:  # train / val: every car seen at all 40 frames
                want = {t: "agent" if kind[t] == "car" and len(frames[t]) == 40 else "other" for t in ids}
                assert stats[scene]["frames"] == 40
            assert got["role"].to_list() == [want[r["track_id"]] for r in mine]
            assert "agent" in want.values()


# The devkit's public test file has this header and 100 ms frames from 1; these are our own rows in
# its layout: car 1 over frames 1-100, car 2 over 31-100 (as there), pedestrians P1 and P2 beside.
def write_recording(folder: Path, frames_from: int = 1) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    veh = [",".join(formats.INTERACTION_VEHICLE)]
    for tid, (lo, y, vx) in {1: (1, 2.5, 10.0), 2: (31, 5.5, -10.0)}.items():
        for f in range(lo, 101):
            veh.append(f"{tid},{f - 1 + frames_from},{(f - 1 + frames_from) * 100},car,{f * vx / 10:g},{y},{vx:g},0,0,4,1.8")
    (folder / "vehicle_tracks_000.csv").write_text("\n".join(veh) + "\n")
    ped = [",".join(formats.INTERACTION_PEDESTRIAN)]
    for tid, lo in (("P1", 5), ("P2", 60)):
        for f in range(lo, lo + 30):
            ped.append(f"{tid},{f - 1 + frames_from},{(f - 1 + frames_from) * 100},pedestrian/bicycle,{50 + f / 10:g},8,1,0")
    (folder / "pedestrian_tracks_000.csv").write_text("\n".join(ped) + "\n")
    return folder


def test_recordings_in_the_devkit_layout(tmp_path: Path) -> None:
    root = tmp_path / "raw"
    write_recording(root / "recorded_trackfiles" / "DR_TEST")
    refs = interaction.list_scenes(root, CFG)
    assert [r.name for r in refs] == ["DR_TEST-000-0000", "DR_TEST-000-0001", "DR_TEST-000-0002"]
    assert refs[0].files == ("recorded_trackfiles/DR_TEST/vehicle_tracks_000.csv",
                             "recorded_trackfiles/DR_TEST/pedestrian_tracks_000.csv")
    table, stats = interaction.read_scenes(root, refs, CFG)
    first = table.filter(pl.col("scene") == "DR_TEST-000-0000")
    # frames 1-40: car 1 throughout (the only target), car 2 from frame 31, P1 from frame 5
    assert sorted(set(first["source_id"])) == ["1", "2", "P1"]
    assert first.filter(pl.col("role") == "agent")["source_id"].unique().to_list() == ["1"]
    p1 = first.filter(pl.col("source_id") == "P1").sort("frame")
    assert p1["frame"].to_list() == list(range(4, 34)) and set(p1["agent_type"]) == {"pedestrian"}
    # a car ids "1" and a pedestrian "P1" are different agents
    assert first.select(pl.struct("agent", "source_id").n_unique()).item() == first["agent"].n_unique() == 3
    second = table.filter(pl.col("scene") == "DR_TEST-000-0001")
    assert set(second.filter(pl.col("role") == "agent")["source_id"]) == {"1", "2"}
    c2 = second.filter((pl.col("source_id") == "2") & (pl.col("frame") == 0))
    assert c2["x"].to_list() == [-41.0]  # frame_id 41: x = 41 * -10 / 10
    last = table.filter(pl.col("scene") == "DR_TEST-000-0002")
    assert last["frame"].max() == 19 and stats["DR_TEST-000-0002"]["frames"] == 20
    # a README-style file counting from 0 is cut the same way
    zero = write_recording(tmp_path / "zero" / "DR_TEST", frames_from=0).parent
    t0, _ = interaction.read_scenes(zero, interaction.list_scenes(zero, CFG), CFG)
    assert t0.equals(table)


def test_synth_recorded_layout(tmp_path: Path) -> None:
    run_synth("interaction", tmp_path, SynthConfig(n_scenarios=3, seed=1), layout="recorded")
    folder = tmp_path / "recorded_trackfiles" / LOCS[0]
    assert header(folder / "vehicle_tracks_000.csv") == list(formats.INTERACTION_VEHICLE)
    assert header(folder / "pedestrian_tracks_000.csv") == list(formats.INTERACTION_PEDESTRIAN)
    veh = rows(folder / "vehicle_tracks_000.csv")
    keys = [(int(r["track_id"]), int(r["frame_id"])) for r in veh]
    assert keys == sorted(keys) and min(f for _, f in keys) == 1  # sorted by track, frames from 1
    assert all(r["track_id"].startswith("P") for r in rows(folder / "pedestrian_tracks_000.csv"))
    refs = interaction.list_scenes(tmp_path, CFG)
    assert [r.name for r in refs if r.name.startswith(LOCS[0])] == [f"{LOCS[0]}-000-{k:04d}" for k in range(3)]


# ------------------------------------------------------------------------------ bad input


@pytest.fixture
def raw(tmp_path: Path, challenge: Path) -> Path:
    shutil.copytree(challenge, tmp_path / "raw")
    return tmp_path / "raw"


def edit(path: Path, line: int, column: str, value: str) -> None:
    lines = path.read_text().split("\n")
    col = lines[0].split(",").index(column)
    cells = lines[line - 1].split(",")
    cells[col] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines))


def error(folder: Path, match: str) -> str:
    with pytest.raises(InputError) as e:
        read_all(folder)
    msg = str(e.value)
    assert "\n" not in msg and str(folder) in msg, msg
    assert match in msg, msg
    return msg


def test_bad_folders(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        interaction.list_scenes(tmp_path / "nope", CFG)
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "notes.csv").write_text("x,y\n1,2\n")
    with pytest.raises(InputError, match=r"no INTERACTION files .* among 1 files"):
        interaction.list_scenes(tmp_path / "a", CFG)
    with pytest.raises(Exception, match="10 Hz only"):
        interaction.list_scenes(tmp_path / "a", ParseConfig(dataset="interaction", rate_hz=5.0))


def test_bad_values(raw: Path, challenge: Path) -> None:
    train = f"train/{LOCS[0]}_train.csv"
    test = f"test_multi-agent/{LOCS[0]}_obs.csv"
    cases = [
        (train, 4, "agent_type", "bus", f"{train}: line 4, column agent_type: unknown agent_type 'bus'"),
        (train, 5, "x", "abc", f"{train}: line 5, column x: 'abc' is not a number"),
        (train, 6, "y", "inf", f"{train}: line 6, column y: inf is not a finite number"),
        (train, 3, "case_id", "1.5", f"{train}: line 3, column case_id: 1.5 is not a whole number"),
        (train, 3, "frame_id", "90", f"{train}: line 3, column frame_id: frame_id 90 is past the 40 frames of case 1, "
                                      "which starts at frame_id 1"),
        (test, 2, "track_to_predict", "2", f"{test}: line 2, column track_to_predict: 2.0 is not 0 or 1"),
    ]
    for name, line, col, value, msg in cases:
        edit(raw / name, line, col, value)
        error(raw, msg)
        shutil.copy(challenge / name, raw / name)
    p = raw / train
    p.write_text(p.read_text().replace(",x,", ",X,", 1))
    error(raw, f"{train}: line 1: missing columns ['x']")


def test_recordings_bad_values(tmp_path: Path) -> None:
    root = tmp_path / "raw"
    folder = write_recording(root / "recorded_trackfiles" / "DR_TEST")
    edit(folder / "vehicle_tracks_000.csv", 3, "frame_id", "-1")
    error(root, "vehicle_tracks_000.csv: line 3, column frame_id: frame -1 < 0")
    write_recording(folder)
    p = folder / "pedestrian_tracks_000.csv"
    text = p.read_text()
    p.write_text(text.replace(",agent_type,x,", ",agent_type,xpos,", 1))
    error(root, "pedestrian_tracks_000.csv: line 1: missing columns ['x']")
    lines = text.split("\n")
    lines[2] += ",1"
    p.write_text("\n".join(lines))
    error(root, "pedestrian_tracks_000.csv: line 3: 9 fields, expected 8")


# ------------------------------------------------------------------------------ features, protocol


def test_graph_features_match_networkx(challenge: Path) -> None:
    table, _ = read_all(challenge)
    tracks = compute_imputed(table, ImputeConfig(), 10.0)
    cfg = FeaturesConfig()
    obs = tracks.filter(pl.col("observed")).sort("scene", "frame", "agent")
    ours = compute_centralities(obs, cfg)
    picks = obs.group_by("scene", "frame").len().sort("len", "scene", "frame", descending=True).head(4)
    for scene, frame, n in picks.iter_rows():
        sel = ((obs["scene"] == scene) & (obs["frame"] == frame)).to_numpy()
        pos = obs.filter(pl.Series(sel)).select("x", "y").to_numpy()
        ref, graph, eig_atol = oracle_centralities(pos, cfg.radius_m, 0, cfg.d_min_m, cfg.katz_alpha_rel, lattice=False)
        assert n >= 4 and graph.number_of_edges() > 0
        assert_matches_oracle(ours[sel], ref, eig_atol)


def test_protocol() -> None:
    p = resolve(SamplesConfig(), "interaction", 10.0)
    assert (p.per_scenario, p.history, p.future, p.t_step, p.split, p.target_role) == (
        True, 10, 30, 9, "folder", "agent")


def test_preprocess_and_evaluate_k6(tmp_path: Path, challenge: Path) -> None:
    """Samples at frame 9 of every case, one per target; splits by folder; the test cases (no
    future) are samples too but never scored; the nearest-futures baseline is scored at K = 6."""
    from mftraj.model.evaluate import run_evaluate

    out = tmp_path / "out"
    run_preprocess("interaction", challenge, out, workers=1, progress=False)
    samples = pl.read_parquet(out / "samples")
    table, _ = read_all(challenge)
    targets = table.filter((pl.col("role") == "agent") & (pl.col("frame") == 9)).select("scene", "agent")
    assert samples.select("scene", "agent").sort("scene", "agent").equals(targets.sort("scene", "agent"))
    assert set(samples["frame"]) == {9}
    split_of = samples.group_by("scene").agg(pl.col("split").unique())
    assert split_of["split"].list.len().max() == 1
    for scene, (split,) in split_of.iter_rows():
        kind = scene.rsplit("-", 1)[0].rsplit("_", 1)[1]
        assert split == {"train": "train", "val": "val", "obs": "test"}[kind]
    assert samples.filter(pl.col("split") == "test")["n_future"].max() == 0
    assert samples.filter(pl.col("split") != "test")["n_future"].min() == 30
    res = run_evaluate(out, split="val", baselines=("cv", "knn"), progress=False)
    knn = res.metrics["baseline_knn"]
    assert knn["k"] == 6 and knn["n_samples"] == samples.filter(pl.col("split") == "val").height
    assert knn["minFDE_k6"] <= knn["minFDE"]
    named = ("INTERACTION prediction challenge (1 s observed, 3 s predicted): 1 s history (10 steps), 3 s future "
             "(30 steps) at 10 Hz, split folder, neighbours radius, targets: role agent at step 9")
    assert res.metrics["protocol"] == named
    assert (res.folder / "metrics.md").read_text().splitlines()[0] == f"interaction, val split; protocol: {named}"


def test_many_cases_at_once_are_the_cases_one_by_one(challenge: Path) -> None:
    """read_scenes reads each file once for all its cases: the same rows and stats as read_scene on
    each, in the order asked, whatever that order."""
    refs = interaction.list_scenes(challenge, CFG)
    picked = refs[::3][:6][::-1] + refs[1:3]  # several files, not in name order
    table, stats = interaction.read_scenes(challenge, picked, CFG)
    one = [interaction.read_scene(challenge, r, CFG) for r in picked]
    assert table.equals(pl.concat([t for t, _ in one]))
    assert list(stats) == [r.name for r in picked] and [stats[r.name] for r in picked] == [s for _, s in one]
    assert all("ignored_columns" in s for s in stats.values())  # vx, vy, ... are not read, in every case
