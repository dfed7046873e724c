"""The synthetic highway: physics, determinism and the exact raw layouts of every dataset."""

import dataclasses
import math
import re

import numpy as np
import polars as pl
import pytest
from mftraj.pipeline.synth import PRESETS, SynthConfig, run_synth
from mftraj.pipeline.synth.highway import _legacy_generator, _standard_normal, simulate_highway
from mftraj.pipeline.synth.writers import (
    ARGO_COLUMNS,
    FT,
    HIGHD_RECORDING_META_COLUMNS,
    HIGHD_TRACKS_COLUMNS,
    HIGHD_TRACKS_META_COLUMNS,
    NGSIM_CSV_COLUMNS,
    highd_config,
    recording_rng,
)
from numba import njit

TINY = dataclasses.replace(PRESETS["small"], duration_s=20.0, warmup_s=25.0, n_recordings=2, n_scenarios=6)
TXT_WIDTHS = [5, 6, 6, 15, 10, 10, 13, 13, 6, 5, 4, 7, 7, 4, 6, 6, 7, 10]  # of the real I-80 excerpt


@pytest.fixture(scope="module")
def sim() -> pl.DataFrame:
    return simulate_highway(PRESETS["small"], 0.1, np.random.default_rng(7))


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict:
    """Every dataset/layout written twice with the same config and once with another seed."""
    out = {}
    for ds, layout in (("ngsim", "txt"), ("ngsim", "csv"), ("highd", "txt"), ("argoverse1", "txt")):
        runs = []
        for k, cfg in enumerate((TINY, TINY, dataclasses.replace(TINY, seed=1))):
            d = tmp_path_factory.mktemp(f"{ds}-{layout}-{k}")
            runs.append(run_synth(ds, d, cfg, layout=layout if ds == "ngsim" else None))  # one layout elsewhere
        out[ds, layout] = runs
    return out


def _bytes(files) -> dict:
    return {p.name: p.read_bytes() for p in files}


# ------------------------------------------------------------------------------- physics


def test_no_overlap_speeds_and_ids(sim):
    assert sim["v_mps"].min() >= 0.0
    nxt = sim.sort("frame", "lane", "x_m").with_columns(
        nx=pl.col("x_m").shift(-1).over("frame", "lane"),
        nlen=pl.col("length_m").shift(-1).over("frame", "lane"),
    )
    gaps = (nxt["nx"] - nxt["nlen"] - nxt["x_m"]).drop_nulls()
    assert gaps.len() > 1000 and gaps.min() > 0.0
    first = sim.group_by("vehicle_id").agg(pl.col("frame").min()).sort("vehicle_id")
    assert first["vehicle_id"].to_list() == list(range(1, first.height + 1))
    assert (first["frame"].diff().drop_nulls() >= 0).all()  # ids increase with entry time
    # positions advance with the recorded speed (ballistic update) and never go backwards
    d = sim.with_columns(
        dx=pl.col("x_m").diff().over("vehicle_id"), vm=pl.col("v_mps").rolling_mean(2).over("vehicle_id")
    )
    d = d.drop_nulls("dx")
    assert d["dx"].min() >= 0.0 and (d["dx"] - 0.1 * d["vm"]).abs().max() < 0.05


def test_lane_changes_are_smooth(sim):
    s = sim.with_columns(
        dlane=pl.col("lane").cast(pl.Int32).diff().over("vehicle_id"),
        dlat=pl.col("lat_m").diff().over("vehicle_id"),
    )
    changes = s.filter(pl.col("dlane").is_not_null() & (pl.col("dlane") != 0))
    assert changes.height >= 5
    assert s["dlat"].drop_nulls().abs().max() < 0.25  # < 2.5 m/s sideways: no jumps
    # a change spreads over seconds: one second after the crossing the move is not over yet
    lc_frames = changes.select("vehicle_id", "frame")
    later = sim.join(lc_frames.with_columns(frame=pl.col("frame") + 10), on=["vehicle_id", "frame"])
    assert (later["vlat_mps"].abs() > 0.2).mean() > 0.8


def test_ramps_and_congested_full_preset_shape():
    full = PRESETS["full"]
    assert full.duration_s == 900.0 and full.n_lanes == 5 and full.aux_lane and full.road_length_m == 640.0
    short = dataclasses.replace(full, duration_s=20.0, warmup_s=200.0)
    df = simulate_highway(short, 0.1, np.random.default_rng(0))
    per_frame = df.group_by("frame").len()["len"]
    assert 120 <= per_frame.mean() <= 300
    assert 3.0 <= df["v_mps"].mean() <= 12.0
    assert set(df["lane"].unique()) >= {1, 2, 3, 4, 5, 6, 7}


def test_config_is_validated():
    with pytest.raises(ValueError):
        SynthConfig(n_lanes=0)
    with pytest.raises(ValueError):
        run_synth("kitti", __import__("pathlib").Path("."), TINY)


# ---------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("key", [("ngsim", "txt"), ("ngsim", "csv"), ("highd", "txt"), ("argoverse1", "txt")])
def test_deterministic_bytes(written, key):
    a, b, other = (_bytes(f) for f in written[key])
    assert a and a == b
    assert a != other


def test_argoverse_alias(written, tmp_path):
    files = run_synth("argoverse", tmp_path, TINY)  # the old name stays accepted
    assert _bytes(files) == _bytes(written["argoverse1", "txt"][0])


@njit
def _numba_seed(seed):
    np.random.seed(seed)


@njit
def _numba_draw():
    return np.random.random()


@njit
def _normals(rng, n):
    cache = np.zeros(2)
    return np.array([_standard_normal(rng, cache) for _ in range(n)])


def test_noise_is_the_legacy_stream_and_no_global_state():
    """The kernel's noise: the numbers np.random.seed gave, drawn from a generator passed in."""
    got = _normals(_legacy_generator(12345), 10_001)
    np.testing.assert_array_equal(got, np.random.RandomState(12345).standard_normal(10_001))
    _numba_seed(3)
    want = _numba_draw()
    _numba_seed(3)
    simulate_highway(dataclasses.replace(TINY, duration_s=2.0, warmup_s=2.0), 0.1, np.random.default_rng(1))
    assert _numba_draw() == want  # numba's global generator was not reseeded or drawn from


# ---------------------------------------------------------------------------------- NGSIM


def test_ngsim_txt_layout(written):
    files = written["ngsim", "txt"][0]
    assert [p.name for p in files] == ["trajectories-0750-0751.txt", "trajectories-0751-0752.txt"]
    for p in files:
        raw = p.read_bytes()
        assert not raw.endswith(b"\n") and raw.endswith(b" ")
        lines = raw.decode().split("\n")
        assert not lines[0].startswith(" ") and lines[1].startswith(" ")
        assert all(line.endswith(" ") for line in lines)
        ends = [m.end() for m in re.finditer(r"\S+", lines[1])]
        assert [b - a for a, b in zip([0] + ends, ends)] == TXT_WIDTHS
        assert all(len(line.split()) == 18 for line in lines)
        a = np.array([line.split() for line in lines], dtype=np.float64)
        vid, frame, total, gt = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
        assert np.unique(gt - 100 * frame).size == 1  # epoch ms = start + 100 * Frame_ID
        assert 1.1e12 < gt.min() < 1.2e12
        _, inv, counts = np.unique(vid, return_inverse=True, return_counts=True)
        assert np.array_equal(total, counts[inv])  # Total_Frames = the vehicle's rows
        local_y = a[:, 5]
        assert local_y.min() >= 0 and abs(local_y.max() - TINY.road_length_m / FT) < 60  # feet
        assert set(np.unique(a[:, 10])) <= {1, 2, 3} and a[:, 11].min() >= 0  # v_Class, v_Vel
        assert a[:, 13].min() == 1  # Lane_ID 1 = leftmost
        lanes, lx = a[:, 13], a[:, 4]
        main = lanes <= TINY.n_lanes + 1
        w_ft = TINY.lane_width_m / FT
        assert np.all(np.abs(lx[main] - (lanes[main] - 0.5) * w_ft) <= w_ft / 2)  # lateral from the left edge


def test_ngsim_csv_layout(written):
    (p,) = written["ngsim", "csv"][0]
    assert p.name == "NGSIM.csv"
    raw = p.read_bytes()
    assert raw.startswith(b"\xef\xbb\xbf")
    header = raw[3:].split(b"\n", 1)[0].decode()
    assert header == ",".join(NGSIM_CSV_COLUMNS) and len(NGSIM_CSV_COLUMNS) == 25
    assert b",4.0,1.0," in raw  # integer codes written as floats, as in the real export
    df = pl.read_csv(p)
    assert df.width == 25 and set(df["Location"].unique()) == {"us-101", "i-80"}
    us = df.filter(pl.col("Location") == "us-101")
    assert us["Lane_ID"].max() >= 6
    off = (
        df.with_columns(c=pl.col("Global_Time") - 100 * pl.col("Frame_ID"))
        .group_by("Location")
        .agg(pl.col("c").unique())
    )
    consts = [c for row in off["c"].to_list() for c in row]
    assert len(consts) == 2 and abs(consts[0] - consts[1]) > 60_000  # periods minutes apart
    for loc in ("us-101", "i-80"):  # ids and frames restart per period
        assert df.filter(pl.col("Location") == loc)["Vehicle_ID"].min() == 1
    keys = df.select(k=pl.col("Vehicle_ID") * 100_000 + pl.col("Frame_ID"))["k"]
    assert not keys.is_sorted()  # the real export is not sorted either


# ----------------------------------------------------------------------------------- highD


def test_highd_layout_and_bbox(written):
    files = written["highd", "txt"][0]
    assert [p.name for p in files] == [
        f"0{r}_{s}.csv" for r in (1, 2) for s in ("tracks", "tracksMeta", "recordingMeta")
    ]
    tracks, meta, rec = (pl.read_csv(p) for p in files[:3])
    assert tuple(tracks.columns) == HIGHD_TRACKS_COLUMNS
    assert tuple(meta.columns) == HIGHD_TRACKS_META_COLUMNS
    assert tuple(rec.columns) == HIGHD_RECORDING_META_COLUMNS
    assert rec["frameRate"][0] == 25 and rec["numVehicles"][0] == meta.height
    upper = [float(v) for v in rec["upperLaneMarkings"][0].split(";")]
    lower = [float(v) for v in rec["lowerLaneMarkings"][0].split(";")]
    n = TINY.highd_lanes_per_direction
    assert len(upper) == len(lower) == n + 1
    assert tracks["frame"].min() == 1
    agg = tracks.group_by("id").agg(
        initialFrame=pl.col("frame").min(), finalFrame=pl.col("frame").max(), numFrames=pl.len(),
        vx=pl.col("xVelocity").mean(), lane=pl.col("laneId").first(),
    ).sort("id")  # fmt: skip
    m = meta.sort("id")
    for c in ("initialFrame", "finalFrame", "numFrames"):
        assert agg[c].to_list() == m[c].to_list()
    assert ((agg["vx"] < 0) == (m["drivingDirection"] == 1)).all()  # upper lanes drive towards -x
    assert set(agg.filter(pl.col("vx") < 0)["lane"]) <= set(range(2, n + 2))
    assert set(agg.filter(pl.col("vx") > 0)["lane"]) <= set(range(n + 3, 2 * n + 3))
    assert set(m["class"]) <= {"Car", "Truck"}
    # (x, y) is the upper-left corner: the centre x + width/2 is the simulated centre
    hc = highd_config(TINY)
    down = simulate_highway(hc, 0.04, recording_rng(TINY, "highd", 0, 2))
    centre = (down["x_m"] - down["length_m"] / 2).sort()
    lower_tracks = tracks.filter(pl.col("xVelocity") > 0)
    assert np.allclose(
        np.sort((lower_tracks["x"] + lower_tracks["width"] / 2).to_numpy()), centre.to_numpy(), atol=0.011
    )
    yc = lower_tracks["y"] + lower_tracks["height"] / 2  # centre inside its lane's markings
    k = lower_tracks["laneId"] - (n + 3)
    lo, hi = np.array(lower)[k.to_numpy()], np.array(lower)[k.to_numpy() + 1]
    inside = ((yc.to_numpy() > lo - 0.5) & (yc.to_numpy() < hi + 0.5)).mean()
    assert inside == 1.0


# ------------------------------------------------------------------------------- Argoverse


def test_argoverse_layout(written):
    files = written["argoverse1", "txt"][0]
    assert len(files) == TINY.n_scenarios and all(re.fullmatch(r"\d+\.csv", p.name) for p in files)
    for p in files:
        assert p.read_text().split("\n", 1)[0] == ",".join(ARGO_COLUMNS)
        df = pl.read_csv(p)
        ts = df["TIMESTAMP"]
        assert ts.is_sorted() and ts.n_unique() == 50 and 3.1e8 < ts.min() < 3.2e8
        dts = np.diff(np.unique(ts.to_numpy()))
        assert dts.min() > 0.05
        counts = df.group_by("TRACK_ID", "OBJECT_TYPE").len()
        for kind in ("AGENT", "AV"):
            one = counts.filter(pl.col("OBJECT_TYPE") == kind)
            assert one.height == 1 and one["len"][0] == 50
        assert (
            counts.filter(pl.col("OBJECT_TYPE") == "AV")["TRACK_ID"][0]
            == "00000000-0000-0000-0000-000000000000"
        )
        assert df["TRACK_ID"].str.contains(r"^00000000-0000-0000-0000-\d{12}$").all()
        assert df["CITY_NAME"].n_unique() == 1 and df["CITY_NAME"][0] in ("PIT", "MIA")
        assert (counts.filter(pl.col("OBJECT_TYPE") == "OTHERS")["len"] < 50).any()  # OTHERS come and go
        av = df.filter(pl.col("OBJECT_TYPE") == "AV").sort("TIMESTAMP")
        step = np.hypot(np.diff(av["X"].to_numpy()), np.diff(av["Y"].to_numpy())) / np.diff(
            av["TIMESTAMP"].to_numpy()
        )
        assert step.max() < 40.0 and not math.isnan(step.max())  # plausible speeds in metres
