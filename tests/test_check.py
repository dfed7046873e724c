"""``mftraj check``'s library side: data manifests, and run_check collecting every problem of a raw
folder (missing files, wrong headers, empty files, each adapter InputError) as one line each."""

from __future__ import annotations

import shutil
from pathlib import Path

import polars as pl
import pytest
from conftest import ARGO_REAL
from mftraj.config import SamplesConfig
from mftraj.pipeline import formats
from mftraj.pipeline.adapters import argoverse1 as av1
from mftraj.pipeline.adapters import argoverse2 as av2
from mftraj.pipeline.adapters import get_adapter, highd, ngsim, waymo
from mftraj.pipeline.check import identify_header, load_manifest, manifest_names, run_check
from mftraj.pipeline.samples import resolve
from mftraj.pipeline.schema import FEET_TO_M
from mftraj.pipeline.synth import argoverse2 as av2_synth

TESTS = Path(__file__).resolve().parent
HIGHD = TESTS / "data" / "highd"
REAL_AV = ARGO_REAL
AV_HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"
NGSIM_24 = (
    "Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_length,v_Width,"
    "v_Class,v_Vel,v_Acc,Lane_ID,O_Zone,D_Zone,Int_ID,Section_ID,Direction,Movement,Preceding,"
    "Following,Space_Headway,Time_Headway"
)


def av_scenario(steps: int = 20) -> list[str]:
    """A small Argoverse-shaped scenario: AV, AGENT, one OTHERS, 10 Hz, PIT."""
    lines = [AV_HEADER]
    for k in range(steps):
        t = 315970000.0 + 0.1 * k
        lines += [
            f"{t!r},av,AV,{1.0 + k},0.0,PIT",
            f"{t!r},ag,AGENT,{2.0 + k},3.5,PIT",
            f"{t!r},o1,OTHERS,5.0,{k * 0.5},PIT",
        ]
    return lines


def ngsim_rows(location: str | None) -> list[str]:
    """Two vehicles, 6 frames at 10 Hz, in feet, in the data.transportation.gov CSV layout."""
    header = NGSIM_24.replace("Time_Headway", "Time_Headway" + (",Location" if location else ""))
    rows = [header]
    for vid, lane, x in ((1, 2, 18.0), (2, 3, 30.0)):
        for f in range(100, 106):
            y = 50.0 + 4.0 * (f - 100) + 10.0 * vid
            row = (f"{vid},{f},6,{1118846980000 + 100 * f},{x},{y},6451000.0,1873000.0,15.0,6.0,2,40.0,0.0,{lane},"
                   f"0,0,0,0,0,0,0,0,0.0,0.0")  # fmt: skip
            rows.append(row + (f",{location}" if location else ""))
    return rows


def write(path: Path, lines: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def highd_raw(tmp_path: Path) -> Path:
    shutil.copytree(HIGHD, tmp_path / "raw")
    return tmp_path / "raw"


# ------------------------------------------------------------------------------ manifests


def test_manifests_are_complete() -> None:
    assert manifest_names() == ["argoverse1", "argoverse2", "exid", "highd", "ind", "interaction", "mocad", "ngsim",
                                "round", "tracks", "unid", "waymo"]
    for name in manifest_names():
        m = load_manifest(name)
        assert m["dataset"] == name and m["license"]["name"] and "access" in m["source"]
        assert (
            m["raw_rate_hz"] > 0
            and m["canonical_rate_hz"] > 0
            and m["protocol"]["rate_hz"] == m["canonical_rate_hz"]
        )
        for layout in m["layouts"]:
            for spec in layout["files"]:
                assert spec["glob"].startswith("**/") and spec["columns"]
                assert all({"name", "unit", "type"} <= set(c) for c in spec["columns"]), (name, spec["role"])
    av = load_manifest("argoverse")  # alias
    assert av["dataset"] == "argoverse1"
    assert any("8ect-6jqj" in u for u in load_manifest("ngsim")["source"]["urls"])
    assert any("levelxdata.com" in u for u in load_manifest("highd")["source"]["urls"])
    assert any("highd-dataset.com" in u for u in load_manifest("highd")["source"]["urls"])
    assert any("argoverse.org" in u for u in av["source"]["urls"])
    for name in ("ind", "round", "exid", "unid"):  # the drone family: levelXdata's pages and tools
        assert any("levelxdata.com" in u for u in load_manifest(name)["source"]["urls"])
        assert any("drone-dataset-tools" in u for u in load_manifest(name)["source"]["urls"])
    assert any("interaction-dataset" in u for u in load_manifest("interaction")["source"]["urls"])
    mocad = load_manifest("mocad")
    assert (
        mocad["adapter"] == "ngsim" and mocad["source"]["urls"] == [] and "NOT public" in mocad["description"]
    )


def _columns(name: str, role: str) -> list[dict]:
    (spec,) = [s for lay in load_manifest(name)["layouts"] for s in lay["files"] if s["role"] == role]
    return spec["columns"]


_TYPE = {"int": pl.Int64(), "float": pl.Float64(), "str": pl.String()}


def test_manifests_match_the_code() -> None:
    """Columns, types, units, rates and protocol windows of every manifest, against what the code uses."""
    schemas = {
        ("highd", "tracks"): formats.HIGHD_TRACKS,
        ("highd", "tracksMeta"): formats.HIGHD_TRACKS_META,
        ("highd", "recordingMeta"): formats.HIGHD_RECORDING_META,
        ("argoverse1", "scenario"): formats.ARGOVERSE1,
    }
    for (name, role), schema in schemas.items():
        cols = _columns(name, role)
        assert {c["name"]: _TYPE[c["type"]] for c in cols} == schema, (name, role)
        assert [c["name"] for c in cols] == list(schema), (name, role)  # the same order too
    # the drone family: the columns read are the manifests' required ones, the whole layouts in order
    for name in ("ind", "round", "exid", "unid"):
        for role, needed, layout in (("tracks", formats.LEVELX_TRACKS_NEEDED, formats.LEVELX_TRACKS),
                                     ("tracksMeta", formats.LEVELX_TRACKS_META_NEEDED, formats.LEVELX_TRACKS_META),
                                     ("recordingMeta", formats.LEVELX_RECORDING_META_NEEDED,
                                      formats.LEVELX_RECORDING_META)):
            cols = _columns(name, role)
            assert {c["name"]: _TYPE[c["type"]] for c in cols if not c.get("optional")} == needed, (name, role)
            extra = formats.EXID_TRACKS_EXTRA if (name, role) == ("exid", "tracks") else ()
            assert tuple(c["name"] for c in cols) == (*layout, *extra), (name, role)
    # INTERACTION: the challenge's case files and the recordings
    from mftraj.pipeline.adapters import interaction

    assert tuple(c["name"] for c in _columns("interaction", "train cases")) == formats.INTERACTION_CASES
    assert tuple(c["name"] for c in _columns("interaction", "test cases")) == (
        *formats.INTERACTION_CASES, *formats.INTERACTION_TEST_EXTRA)
    assert tuple(c["name"] for c in _columns("interaction", "vehicle tracks")) == formats.INTERACTION_VEHICLE
    assert tuple(c["name"] for c in _columns("interaction", "pedestrian tracks")) == formats.INTERACTION_PEDESTRIAN
    read = {c["name"] for c in _columns("interaction", "train cases") if not c.get("optional")}
    assert read == set(interaction.CASES)
    assert highd.TRACKS_SCHEMA is formats.HIGHD_TRACKS and av1.SCHEMA is formats.ARGOVERSE1
    # Argoverse 2: the manifest's columns are the released schema, in order, with its optional two
    av2_cols = _columns("argoverse2", "scenario")
    assert [(c["name"], c["type"]) for c in av2_cols] == [(f.name, formats.arrow_kind(f.type)) for f in formats.ARGOVERSE2]
    assert [c["name"] for c in av2_cols if c.get("optional")] == list(formats.ARGOVERSE2_OPTIONAL)
    assert {c["name"]: c["type"] for c in av2_cols} == {**av2.COLUMNS, **av2.OPTIONAL_COLUMNS}
    assert av2_synth.SCHEMA is formats.ARGOVERSE2
    assert tuple(s["glob"][len("**/*") :] for lay in load_manifest("highd")["layouts"] for s in lay["files"]) == (
        formats.HIGHD_SUFFIXES
    )
    # NGSIM: names (the CSV spelled as published), the optional Location, and the feet the adapter converts
    txt, csv = _columns("ngsim", "trajectories"), _columns("ngsim", "CSV export")
    assert tuple(c["name"] for c in txt) == formats.NGSIM_TXT_COLUMNS == ngsim.TXT_COLUMNS
    assert tuple(c["name"] for c in csv) == formats.NGSIM_CSV_COLUMNS
    assert [c["name"] for c in csv if c.get("optional")] == ["Location"]
    assert tuple(c["name"] for c in _columns("mocad", "NGSIM-layout CSV")) == formats.NGSIM_CSV_COLUMNS[:-1]
    assert [c["name"].lower() for c in csv] == [c.lower() for c in ngsim.CSV_COLUMNS]
    units = {c["name"]: c["unit"] for c in txt}
    assert FEET_TO_M == 0.3048 and all(units[c] == "ft" for c in ("Local_X", "Local_Y", "v_Length", "v_Width"))
    assert units["Frame_ID"] == f"frame ({1 / ngsim.NATIVE_HZ:g} s)" and units["Global_Time"] == "ms"
    for name, role, xy in (("highd", "tracks", ("x", "y")), ("argoverse1", "scenario", ("x", "y")),
                           ("argoverse2", "scenario", ("position_x", "position_y"))):
        assert {c["unit"] for c in _columns(name, role) if c["name"].lower() in xy} == {"m"}
    # rates: the raw rate the code assumes, the canonical rate of each adapter and its protocol
    adapters = {"ngsim": ngsim, "highd": highd, "argoverse1": av1, "argoverse2": av2, "mocad": ngsim}
    adapters |= {d: get_adapter(d) for d in ("interaction", "ind", "round", "exid", "unid")}
    raw = {"ngsim": formats.NGSIM_RATE_HZ, "highd": formats.HIGHD_RATE_HZ, "argoverse1": formats.ARGOVERSE1_RATE_HZ,
           "argoverse2": formats.ARGOVERSE2_RATE_HZ, "interaction": formats.INTERACTION_RATE_HZ}
    raw |= {d: formats.LEVELX_RATE_HZ for d in ("ind", "round", "exid", "unid")}
    adapters["waymo"], raw["waymo"] = waymo, waymo.RATE_HZ
    adapters["tracks"], raw["tracks"] = get_adapter("tracks"), 10.0  # the default of --rate-hz, raw and canonical
    for name in manifest_names():
        m = load_manifest(name)
        assert get_adapter(m["adapter"]) is adapters[name]
        assert m["raw_rate_hz"] == raw[m["adapter"]] and m["canonical_rate_hz"] == adapters[name].RATE_HZ
        assert m["protocol"]["rate_hz"] == m["canonical_rate_hz"]
        # the protocol windows and split the sample stage uses by default
        p = m["protocol"]
        proto = resolve(SamplesConfig(), m["adapter"], m["canonical_rate_hz"])
        if m["adapter"] == "waymo":  # t = step 10: 11 observed steps including t, 80 predicted
            assert (p["observed_steps"], p["predicted_steps"], p["reference_step"]) == (proto.history, proto.future,
                                                                                       proto.t_step) == (11, 80, 10)
            assert p["split"]["folders"] == {"train": "training", "val": "validation", "test": "testing"}
        elif m["adapter"] in ("argoverse1", "argoverse2", "interaction"):
            assert (p["observed_steps"], p["predicted_steps"]) == (proto.history, proto.future)
            assert p["observed_s"] * p["rate_hz"] == proto.history and proto.split == "folder"
            assert (p["split"]["folders"]["train"], p["split"]["folders"]["val"]) == ("train", "val")
        elif m["adapter"] == "tracks":  # t = the last history step: 2 s = 20 steps including t, 3 s after it
            assert (p["observed_steps"], p["predicted_steps"], p["reference_step"]) == (
                proto.history, proto.future, proto.t_step) == (20, 30, 19)
            assert p["observed_s"] * p["rate_hz"] == proto.history and proto.split == "folder"
        elif m["adapter"] in ("ind", "round", "exid", "unid"):
            assert (p["history_steps"], p["future_steps"]) == (proto.history, proto.future)
            assert p["future_s"] * p["rate_hz"] == proto.future and proto.split == p["split"]["kind"] == "recording"
            assert (p["split"]["train_upto"], p["split"]["val_upto"]) == SamplesConfig().split_fractions
        else:
            assert (p["history_steps"], p["future_steps"]) == (proto.history, proto.future)
            assert p["future_s"] * p["rate_hz"] == proto.future and proto.split == "vehicle-id"
            assert (p["split"]["train_upto"], p["split"]["val_upto"]) == SamplesConfig().split_fractions


def test_identify_header() -> None:
    assert identify_header(AV_HEADER.split(",")) == "Argoverse 1 scenario"
    assert identify_header((NGSIM_24 + ",Location").split(",")) == "NGSIM CSV export"
    assert identify_header(NGSIM_24.lower().split(",")) == "NGSIM CSV export"  # 24 of 25 columns
    assert (
        identify_header((HIGHD / "01_tracksMeta.csv").read_text().splitlines()[0].split(","))
        == "highD tracksMeta"
    )
    assert identify_header(["a", "b"]) is None


# ------------------------------------------------------------------------------ highD


def test_highd_ok() -> None:
    assert run_check("highd", HIGHD) == []


def test_folder_problems(tmp_path: Path) -> None:
    assert run_check("highd", tmp_path / "nope") == [f"{tmp_path / 'nope'}: raw folder does not exist"]
    assert run_check("highd", tmp_path) == [f"{tmp_path}: raw folder is empty"]
    write(tmp_path / "1.csv", av_scenario())
    (problem,) = run_check("highd", tmp_path)
    assert "no highD files (expected **/*_recordingMeta.csv, **/*_tracks.csv, **/*_tracksMeta.csv)" in problem


def test_highd_missing_member(highd_raw: Path) -> None:
    (highd_raw / "01_tracksMeta.csv").unlink()
    problems = run_check("highd", highd_raw)
    assert problems[0] == f"{highd_raw}: recording '01' has no *_tracksMeta.csv file"
    assert "01_tracks.csv: recording 01 has no 01_tracksMeta.csv beside it" in problems[1]
    assert len(problems) == 2


def test_highd_header_and_empty(highd_raw: Path) -> None:
    meta = highd_raw / "01_tracksMeta.csv"
    lines = meta.read_text().splitlines()
    write(meta, [lines[0] + ",colour"] + [ln + ",red" for ln in lines[1:]])
    (highd_raw / "01_recordingMeta.csv").write_text("")
    problems = run_check("highd", highd_raw)
    assert problems == [
        f"{meta}: line 1: extra columns ['colour'] (the highD tracksMeta header is {lines[0]})",
        f"{highd_raw / '01_recordingMeta.csv'}: empty file",
    ]  # and the two scenes reading these files are not read again


def test_highd_scene_errors_and_duplicates(highd_raw: Path) -> None:
    tracks = highd_raw / "01_tracks.csv"
    lines = tracks.read_text().splitlines()
    upper = next(i for i, ln in enumerate(lines) if ln.split(",")[1] == "3")
    bad = lines[upper].split(",")
    bad[2] = "nan"
    lines[upper] = ",".join(bad)
    lines.insert(2, lines[1])  # a duplicated lower row
    write(tracks, lines)
    problems = run_check("highd", highd_raw)
    assert problems == [
        "01-lower: duplicates dropped: 1",
        f"{tracks}: line {upper + 2}, column x: nan is not a finite number",
    ]


# ------------------------------------------------------------------------------ Argoverse


def test_argoverse_collects_every_file(tmp_path: Path) -> None:
    write(tmp_path / "good.csv", av_scenario())
    nan = av_scenario()
    nan[5] = nan[5].replace(",3.5,", ",nan,")
    write(tmp_path / "sub" / "nan.csv", nan)
    write(tmp_path / "noagent.csv", [ln.replace(",AGENT,", ",OTHERS,") for ln in av_scenario()])
    dup = av_scenario()
    write(tmp_path / "dup.csv", dup[:3] + dup[2:])
    write(tmp_path / "cols.csv", [",".join(ln.split(",")[:5]) for ln in av_scenario()])
    problems = run_check("argoverse", tmp_path)
    assert problems == [
        f"{tmp_path / 'cols.csv'}: line 1: missing columns ['CITY_NAME'] (the Argoverse 1 scenario header is {AV_HEADER})",
        "dup: duplicates dropped: 1",
        f"{tmp_path / 'sub' / 'nan.csv'}: line 6, column Y: nan is not a finite coordinate",
        f"{tmp_path / 'noagent.csv'}: 0 AGENT tracks; an Argoverse 1 scenario has exactly one",
    ]


def test_argoverse_real_subset(tmp_path: Path) -> None:
    """100 of the real files, linked (not copied) into a train/ and a val/ folder."""
    files = sorted(REAL_AV.glob("*.csv"))[::12]
    for i, f in enumerate(files):
        link = tmp_path / ("train" if i % 2 else "val") / "data" / f.name
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(f)
    assert files
    assert run_check("argoverse1", tmp_path) == []


def test_argoverse_given_ngsim(tmp_path: Path) -> None:
    write(tmp_path / "ngsim.csv", ngsim_rows("us-101"))
    (problem,) = run_check("argoverse1", tmp_path)
    assert problem.startswith(
        f"{tmp_path / 'ngsim.csv'}: line 1: wrong dataset: the header matches the NGSIM CSV export layout"
    )


# ------------------------------------------------------------------------------ NGSIM, MoCAD


def test_ngsim_headers(tmp_path: Path) -> None:
    txt = tmp_path / "trajectories-0400-0415.txt"
    txt.write_text("3 613 1153 1113437524500 53.0 64.0 6042842.0 2133408.0 14.3 6.4 2 3.9 0.0 3 0 0 0\n")
    write(
        tmp_path / "NGSIM.csv",
        [ln.replace("Lane_ID", "Lane") for ln in ngsim_rows("i-80")[:1]] + ngsim_rows("i-80")[1:],
    )
    problems = run_check("ngsim", tmp_path)
    assert (
        problems[0]
        == f"{txt}: line 1: 17 fields, expected 18 ("
        + " ".join(load_manifest("ngsim")["layouts"][0]["files"][0]["columns"][i]["name"] for i in range(18))
        + ")"
    )
    assert problems[1].startswith(
        f"{tmp_path / 'NGSIM.csv'}: line 1: missing columns ['lane_id']; extra columns ['lane']"
    )
    # then the adapter's own listing fails on the bad CSV, and says so (naming the file)
    assert len(problems) == 3 and "NGSIM.csv" in problems[2] and "\n" not in problems[2]


def test_ngsim_ok_through_adapter(tmp_path: Path) -> None:
    write(tmp_path / "NGSIM.csv", ngsim_rows("us-101"))
    write(tmp_path / "site" / "veh.csv", ngsim_rows(None))  # 24 columns: Location is optional
    assert run_check("ngsim", tmp_path) == []


def test_mocad_bring_your_own(tmp_path: Path) -> None:
    write(tmp_path / "recording-a.csv", ngsim_rows(None))
    assert run_check("mocad", tmp_path) == []
    write(tmp_path / "recording-b.csv", ngsim_rows("i-80"))
    (problem,) = run_check("mocad", tmp_path)
    assert "recording-b.csv: line 1: extra columns ['location']" in problem
