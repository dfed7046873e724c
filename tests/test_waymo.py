"""Waymo Open Motion: the real scenario (../shared/data/waymo-motion) row for row against an independent
wire-format decoding written here, the TFRecord framing and its CRCs, bad input, the 18 features against
networkx, the tracks_to_predict protocol, and generated shards (``synth waymo``) through preprocess.
Raw folders are laid out in tmp_path."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import struct
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from conftest import SHARED_DATA
from mftraj.config import FeaturesConfig, ImputeConfig, ParseConfig, SamplesConfig
from mftraj.pipeline import tfrecord
from mftraj.pipeline.adapters import waymo
from mftraj.pipeline.features import FEATURE_COLUMNS, compute_features
from mftraj.pipeline.impute import compute_imputed
from mftraj.pipeline.samples import compute_samples, resolve, scene_splits
from mftraj.pipeline.schema import InputError, validate_tracks
from nx_reference import assert_matches_oracle, oracle_centralities

REAL = SHARED_DATA / "waymo-motion" / "motion_data_one_scenario.tfrecord"
SID = "637f20cafde22ff8"
CFG = ParseConfig(dataset="waymo")
SHARD = "validation.tfrecord-00000-of-00001"


def lay_out(root: Path, split: str = "validation", data: bytes | None = None, name: str = SHARD) -> Path:
    """``root/<split>/<name>``: the real shard (symlinked) or ``data`` written there."""
    (root / split).mkdir(parents=True, exist_ok=True)
    if data is None:
        os.symlink(REAL, root / split / name)
    else:
        (root / split / name).write_bytes(data)
    return root


# ------------------------------------------------------------------ an independent decoding: the wire format
def _varint(b: bytes, i: int) -> tuple[int, int]:
    v = s = 0
    while True:
        v |= (b[i] & 0x7F) << s
        s += 7
        i += 1
        if not b[i - 1] & 0x80:
            return v, i


def _fields(b: bytes) -> list[tuple[int, int, object]]:
    """(field number, wire type, value) of every field of one message: varints as ints, fixed64 / fixed32
    as their 8 / 4 bytes, length-delimited as bytes."""
    out, i = [], 0
    while i < len(b):
        key, i = _varint(b, i)
        f, w = key >> 3, key & 7
        if w == 0:
            v, i = _varint(b, i)
        elif w == 1:
            v, i = b[i : i + 8], i + 8
        elif w == 5:
            v, i = b[i : i + 4], i + 4
        elif w == 2:
            n, i = _varint(b, i)
            v, i = b[i : i + n], i + n
        else:
            raise AssertionError(f"wire type {w}")
        out.append((f, w, v))
    return out


def _wire_records(path: Path) -> list[bytes]:
    data, i, out = path.read_bytes(), 0, []
    while i < len(data):
        (n,) = struct.unpack_from("<Q", data, i)
        out.append(data[i + 12 : i + 12 + n])
        i += 12 + n + 4
    return out


def wire_scenario(b: bytes) -> dict:
    """scenario.proto's fields by number: 1 timestamps, 2 tracks (1 id, 2 type, 3 states: 2/3 center
    x/y double, 5/6 length/width float, 8 heading, 9/10 velocity, 11 valid), 4 objects of interest,
    5 id, 6 sdc index, 10 current time index, 11 tracks to predict (1 index, 2 difficulty)."""
    sc = {"tracks": [], "interest": [], "predict": []}
    for f, w, v in _fields(b):
        if f == 5:
            sc["id"] = v.decode()
        elif f == 6:
            sc["sdc"] = v
        elif f == 10:
            sc["t"] = v
        elif f == 4:
            sc["interest"] += [v] if w == 0 else [x for x in _packed_varints(v)]
        elif f == 11:
            sc["predict"].append({g: x for g, _, x in _fields(v)}.get(1, 0))
        elif f == 2:
            tr = {"states": []}
            for g, _, x in _fields(v):
                if g in (1, 2):
                    tr[g] = x
                elif g == 3:
                    st = {h: y for h, _, y in _fields(x)}  # an unset field (invalid states) reads as 0
                    d, fl = (lambda h: struct.unpack("<d", st.get(h, bytes(8)))[0]), \
                        (lambda h: struct.unpack("<f", st.get(h, bytes(4)))[0])
                    tr["states"].append({"x": d(2), "y": d(3), "length": fl(5), "width": fl(6), "heading": fl(8),
                                         "vx": fl(9), "vy": fl(10), "valid": bool(st.get(11, 0))})
            sc["tracks"].append(tr)
    return sc


def _packed_varints(b: bytes) -> list[int]:
    out, i = [], 0
    while i < len(b):
        v, i = _varint(b, i)
        out.append(v)
    return out


def read_one(root: Path) -> tuple[pl.DataFrame, dict]:
    (ref,) = waymo.list_scenes(root, CFG)
    return waymo.read_scene(root, ref, CFG)


# ----------------------------------------------------------------------------------------- the reader
def test_real_scenario_parses_row_for_row(tmp_path) -> None:
    df, stats = read_one(lay_out(tmp_path))
    (rec,) = _wire_records(REAL)
    sc = wire_scenario(rec)
    types = {1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}
    assert sc["id"] == SID == stats["scenario_id"] and sc["t"] == 10 and len(sc["tracks"]) == 83
    ids = [t[1] for t in sc["tracks"]]
    assert stats["tracks_to_predict"] == [ids[i] for i in sc["predict"]] and len(sc["predict"]) == 3
    assert stats["sdc_track_id"] == ids[sc["sdc"]] and stats["objects_of_interest"] == sc["interest"]
    rows = [(t[1], k, s) for t in sc["tracks"] for k, s in enumerate(t["states"]) if s["valid"]]
    assert df.height == len(rows) and df["scene"].unique().to_list() == [SID]
    assert sorted(df["agent"].unique().to_list()) == sorted(ids)
    got = df.sort("agent", "frame")
    want = sorted(rows, key=lambda r: (r[0], r[1]))
    assert got["frame"].to_list() == [r[1] for r in want]
    assert got["agent"].to_list() == [r[0] for r in want]
    by_type = dict(zip(ids, (types[t.get(2, 0)] for t in sc["tracks"])))
    assert got["agent_type"].to_list() == [by_type[r[0]] for r in want]
    assert df.group_by("agent").agg(pl.col("agent_type").first())["agent_type"].value_counts().sort("agent_type").rows() \
        == [("cyclist", 3), ("pedestrian", 10), ("vehicle", 70)]
    pick = np.random.default_rng(0).choice(len(want), 300, replace=False)
    for j in pick:
        a, k, s = want[j]
        row = got.row(j, named=True)
        assert (row["agent"], row["frame"]) == (a, k)
        assert row["x"] == s["x"] and row["y"] == s["y"] and row["t"] == k / 10
        assert row["heading"] == pytest.approx(s["heading"], abs=0) and row["vx"] == pytest.approx(s["vx"], abs=0)
        assert row["length"] == pytest.approx(s["length"], abs=0) and row["width"] == pytest.approx(s["width"], abs=0)
        assert row["vy"] == pytest.approx(s["vy"], abs=0)
    roles = dict(got.group_by("agent").agg(pl.col("role").first()).iter_rows())
    assert {a for a, r in roles.items() if r == "target"} == {ids[i] for i in sc["predict"]}
    assert [a for a, r in roles.items() if r == "av"] == [ids[sc["sdc"]]]


def test_no_tensorflow_and_no_waymo_package_and_the_reader_works(tmp_path) -> None:
    assert importlib.util.find_spec("tensorflow") is None
    assert importlib.util.find_spec("waymo_open_dataset") is None
    df, _ = read_one(lay_out(tmp_path))
    assert df.height > 4000


def test_crc_of_the_real_file_and_framing_round_trip(tmp_path) -> None:
    (rec,) = _wire_records(REAL)
    assert tfrecord.frame(rec) == REAL.read_bytes()  # our framing gives the file's own CRCs, byte for byte
    # CRC-32C's check value (RFC 3720): the package is the Castagnoli polynomial
    import google_crc32c

    assert google_crc32c.value(b"123456789") == 0xE3069283
    path = tmp_path / "two.tfrecord"
    assert tfrecord.write_records(path, [b"a", b"bc" * 1000]) == 2
    assert [(i, o, d) for i, o, d in tfrecord.iter_records(path)] == [(0, 0, b"a"), (1, 17, b"bc" * 1000)]


def _broken(kind: str) -> bytes:
    data = bytearray(REAL.read_bytes())
    good = bytes(tfrecord.frame(b"\x2a\x03abc"))  # a first record (scenario_id "abc") before the broken one
    if kind == "length crc":
        data[9] ^= 1
    elif kind == "data crc":
        data[5000] ^= 1
    elif kind == "truncated":
        data = data[:-100]
    elif kind == "header":
        data = data + b"\x01\x02"
    return good + bytes(data)


@pytest.mark.parametrize("kind,what", [("length crc", "bad CRC of the record length"),
                                       ("data crc", "bad CRC of the record data"),
                                       ("truncated", "truncated record"), ("header", "record 2 (byte ")])
def test_corrupt_records_are_one_line_errors_naming_file_and_record(tmp_path, kind, what) -> None:
    root = lay_out(tmp_path, data=_broken(kind))
    with pytest.raises(InputError) as e:
        waymo.list_scenes(root, CFG)
    msg = str(e.value)
    assert "\n" not in msg and what in msg and f"{root / 'validation' / SHARD}: record" in msg
    if kind != "header":
        assert ": record 1 (byte 21)" in msg  # after the 21-byte first record


def _bad_scenario(change) -> bytes:
    msg = waymo.decode(_wire_records(REAL)[0], "x")
    change(msg)
    return tfrecord.frame(msg.SerializeToString())


@pytest.mark.parametrize("case,what", [
    ("time index", "current_time_index is 9, not 10"),
    ("states", "states for 91 timestamps"),
    ("type", "unknown object_type 7"),
    ("duplicate id", "appears twice"),
    ("predict index", "tracks_to_predict track_index 500 is not a track index"),
    ("predict invalid", "is not valid at current_time_index 10"),
    ("nan", "center_x/y is not finite"),
    ("not a scenario", "not a Scenario protobuf"),
])
def test_bad_scenarios_are_one_line_errors(tmp_path, case, what) -> None:
    def change(m):
        if case == "time index":
            m.current_time_index = 9
        elif case == "states":
            del m.tracks[3].states[-1]
        elif case == "type":
            m.tracks[5].object_type = 7
        elif case == "duplicate id":
            m.tracks[1].id = m.tracks[0].id
        elif case == "predict index":
            m.tracks_to_predict[0].track_index = 500
        elif case == "predict invalid":
            m.tracks[m.tracks_to_predict[0].track_index].states[10].valid = False
        elif case == "nan":
            m.tracks[2].states[[s.valid for s in m.tracks[2].states].index(True)].center_x = float("nan")
    data = _bad_scenario(change) if case != "not a scenario" else tfrecord.frame(b"\x2a\x03abc\x12\x05\xff\xff")
    root = lay_out(tmp_path, data=data)
    with pytest.raises(InputError) as e:
        read_one(root)
    assert "\n" not in str(e.value) and what in str(e.value) and f"{SHARD}: record 0 (scenario " in str(e.value)


def test_listing_finds_shards_and_refuses_a_repeated_scenario(tmp_path) -> None:
    root = lay_out(tmp_path)
    (root / "validation" / "README.md").write_text("not a shard")
    (root / "validation" / ".hidden.tfrecord").write_bytes(b"junk")
    (ref,) = waymo.list_scenes(root, CFG)
    assert ref == waymo.SceneRef(SID, (f"validation/{SHARD}",), (0, 0))
    lay_out(tmp_path, split="training", name="training.tfrecord-00000-of-00001")
    with pytest.raises(InputError, match=f"scenario '{SID}' again"):
        waymo.list_scenes(root, CFG)
    (tmp_path / "empty" / "validation").mkdir(parents=True)
    (tmp_path / "empty" / "validation" / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="no Waymo Open Motion shards"):
        waymo.list_scenes(tmp_path / "empty", CFG)


# ---------------------------------------------------------------------------------- features and protocol
def _tracks(root: Path) -> pl.DataFrame:
    refs = waymo.list_scenes(root, CFG)
    return validate_tracks(compute_imputed(waymo.read_scenes(root, refs, CFG)[0], ImputeConfig(), waymo.RATE_HZ))


@pytest.mark.slow
def test_all_18_features_match_networkx_on_every_frame(tmp_path) -> None:
    """Every row's 18 criteria against networkx centralities of each of the 91 frames (observed rows),
    linear interpolation in time for imputed rows, and numpy backward differences along each segment."""
    tracks = _tracks(lay_out(tmp_path))
    cfg = FeaturesConfig()
    feats = compute_features(tracks, cfg).select(FEATURE_COLUMNS).to_numpy()
    cent = np.full((tracks.height, 6), np.nan)
    obs = tracks["observed"].to_numpy()
    frame, xy = tracks["frame"].to_numpy(), tracks.select("x", "y").to_numpy()
    for f in range(91):
        rows = np.flatnonzero(obs & (frame == f))
        rows = rows[np.argsort(tracks["agent"].to_numpy()[rows])]
        ref, _, eig_atol = oracle_centralities(xy[rows], cfg.radius_m, 0, cfg.d_min_m, cfg.katz_alpha_rel, lattice=False)
        cent[rows] = ref
    t = tracks["t"].to_numpy()
    key = tracks.select(pl.struct("agent", "segment").rank("dense"))[:, 0].to_numpy()
    expected = np.zeros((tracks.height, 18))
    for k in np.unique(key):
        r = np.flatnonzero(key == k)
        j = cent[r].copy()
        have = obs[r]
        for c in range(6):  # imputed rows: linear in time between the observed ones around them
            j[~have, c] = np.interp(t[r][~have], t[r][have], j[have, c])
        h = np.diff(t[r])[:, None]
        g = np.diff(j, axis=0) / h
        expected[r, :6] = np.abs(j)
        expected[r[1:], 6:12] = np.abs(g)
        expected[r[2:], 12:] = np.abs(2 * (g[1:] - g[:-1]) / (h[1:] + h[:-1]))
    assert (~obs).sum() > 0 and tracks.height > 4000
    np.testing.assert_allclose(feats, expected, rtol=1e-7, atol=1e-9)
    # and each frame's six centralities as the kernel tests compare them
    for f in (0, 10, 50, 90):
        rows = np.flatnonzero(obs & (frame == f))
        ref, _, eig_atol = oracle_centralities(xy[rows], cfg.radius_m, 0, cfg.d_min_m, cfg.katz_alpha_rel, lattice=False)
        assert_matches_oracle(feats[rows, :6], np.abs(ref), eig_atol)


def test_tracks_to_predict_at_step_10_with_radius_neighbours(tmp_path) -> None:
    root = lay_out(tmp_path)
    tracks = _tracks(root)
    refs = waymo.list_scenes(root, CFG)
    scfg = SamplesConfig()
    proto = resolve(scfg, "waymo", 10.0)
    assert (proto.history, proto.future, proto.t_step, proto.target_role, proto.neighbours) == (11, 80, 10, "target", "radius")
    splits = scene_splits({r.name: list(r.files) for r in refs}, proto, scfg)
    assert splits == {SID: "val"}
    s = compute_samples(tracks, proto, scfg, splits)
    _, stats = read_one(root)
    assert s["agent"].to_list() == sorted(stats["tracks_to_predict"]) and set(s["frame"]) == {10}
    assert set(s["split"]) == {"val"}
    seen = tracks.filter(pl.col("available") <= 10).group_by("agent").agg(pl.col("x").last(), pl.col("y").last())
    for row in s.iter_rows(named=True):
        fx, fy = seen.filter(pl.col("agent") == row["agent"]).select("x", "y").row(0)
        near = seen.filter(((pl.col("x") - fx) ** 2 + (pl.col("y") - fy) ** 2 <= 50.0**2) & (pl.col("agent") != row["agent"]))
        assert set(row["neighbours"]) == set(near["agent"].to_list())
    for folder, split in (("training", "train"), ("testing", "test"), ("validation_interactive", "val")):
        assert scene_splits({"a": [f"{folder}/x.tfrecord-00000-of-00001"]}, proto, scfg) == {"a": split}
    with pytest.raises(ValueError, match="at most 11 steps"):
        resolve(SamplesConfig(history_s=2.0), "waymo", 10.0)


def test_real_scenario_preprocesses_and_checks(tmp_path) -> None:
    from mftraj.cli import app
    from typer.testing import CliRunner

    raw = lay_out(tmp_path / "raw")
    runner = CliRunner()
    res = runner.invoke(app, ["preprocess", "womd", str(raw), str(tmp_path / "out"), "--workers", "1", "--no-progress"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["check", "waymo", str(raw)])
    assert res.exit_code == 0 and res.output.strip().endswith("OK"), res.output
    broken = lay_out(tmp_path / "bad", data=_broken("data crc"))
    res = runner.invoke(app, ["check", "waymo", str(broken)])
    assert res.exit_code != 0 and "bad CRC of the record data" in res.output, res.output


# ------------------------------------------------------------------------- generated shards (synth waymo)
def _synth(root: Path, n: int = 20, seed: int = 3, per_shard: int = 8) -> list[Path]:
    from mftraj.pipeline.synth import PRESETS, run_synth

    cfg = dataclasses.replace(PRESETS["small"], n_scenarios=n, seed=seed, shard_scenarios=per_shard)
    return run_synth("waymo", root, cfg)


def test_synth_writes_multi_scenario_shards_the_reader_and_the_wire_format_agree_on(tmp_path) -> None:
    files = _synth(tmp_path / "a")
    assert [f.relative_to(tmp_path / "a").as_posix() for f in files] == [
        "training/training.tfrecord-00000-of-00002", "training/training.tfrecord-00001-of-00002",
        "validation/validation.tfrecord-00000-of-00001", "testing/testing.tfrecord-00000-of-00001"]
    assert [f.read_bytes() for f in _synth(tmp_path / "b")] == [f.read_bytes() for f in files]  # seeded
    refs = waymo.list_scenes(tmp_path / "a", CFG)
    assert len(refs) == 20 and len({r.name for r in refs}) == 20
    df, stats = waymo.read_scenes(tmp_path / "a", refs, CFG)
    wire = [wire_scenario(r) for f in files for r in _wire_records(f)]
    # each scenario named by its id, found at its shard and record index (shards front to back)
    where = {w["id"]: (f.relative_to(tmp_path / "a").as_posix(), i) for f in files
             for i, w in enumerate(wire_scenario(r) for r in _wire_records(f))}
    assert {r.name: (r.files[0], r.select[0]) for r in refs} == where
    for w in wire:
        st = stats[w["id"]]
        ids = [t[1] for t in w["tracks"]]
        assert st["tracks_to_predict"] == [ids[i] for i in w["predict"]] and 1 <= len(w["predict"]) <= 8
        assert st["sdc_track_id"] == ids[w["sdc"]] and st["objects_of_interest"] == w["interest"]
        rows = df.filter(pl.col("scene") == w["id"]).sort("agent", "frame")
        want = sorted((t[1], k, s["x"]) for t in w["tracks"] for k, s in enumerate(t["states"]) if s["valid"])
        assert rows.select("agent", "frame", "x").rows() == want
        assert len(w["tracks"][0]["states"]) == (11 if st["shard"].startswith("testing/") else 91)
    types = set(df["agent_type"])
    assert {"vehicle", "pedestrian", "cyclist"} <= types
    targets = df.filter(pl.col("role") == "target")
    assert {"vehicle", "pedestrian", "cyclist"} <= set(targets["agent_type"])
    # dropped steps inside tracks: holes for the imputation stage
    spans = df.group_by("scene", "agent").agg(n=pl.len(), span=pl.col("frame").max() - pl.col("frame").min() + 1)
    assert (spans["span"] > spans["n"]).sum() > 0


def _lateral_predictions(raw: Path, path: Path, offsets: tuple[float, ...]) -> list[dict]:
    """A predictions file for every validation target, read from the raw shards by the wire format:
    mode m = the truth moved ``offsets[m]`` to the left of the truth's heading at each step; and per
    target its speed at t, type and which future steps are valid (the independent truth)."""
    rows, targets = [], []
    types = {1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}
    for f in sorted((raw / "validation").iterdir()):
        for rec in _wire_records(f):
            w = wire_scenario(rec)
            for i in w["predict"]:
                tr = w["tracks"][i]
                st = tr["states"]
                targets.append({"speed": float(np.hypot(st[10]["vx"], st[10]["vy"])), "type": types[tr[2]],
                                "valid": [s["valid"] for s in st[11:]]})
                for m, d in enumerate(offsets):
                    for step in range(1, 81):
                        s = st[10 + step]
                        x, y = s["x"] - d * np.sin(s["heading"]), s["y"] + d * np.cos(s["heading"])
                        rows.append((w["id"], tr[1], 10, m, step, x, y, 0.5 if m == 0 else 0.1))
    pl.DataFrame(rows, schema={"scene": pl.String, "agent": pl.Int64, "t_frame": pl.Int64, "mode": pl.Int64,
                               "step": pl.Int64, "x": pl.Float64, "y": pl.Float64, "probability": pl.Float64},
                 orient="row").write_parquet(path)
    return targets


def test_challenge_metrics_of_shifted_truths_equal_the_raw_scenarios_hand_count(tmp_path) -> None:
    """Predictions keyed by (scenario_id, track id): the truth shifted 2.5 m sideways (mode 0, the most
    probable) and 20 m (modes 1-5). At 8 s the lateral threshold is 3.0 m x the speed scale, so a
    target misses iff 2.5 > 3.0 * scale(speed at t), i.e. below 1.4 + (2.5 / 3 - 0.5) / 0.5 * 9.6 m/s;
    at 3 and 5 s (1.0 and 1.8 m) every target misses; minFDE = minADE = 2.5 m wherever measured."""
    from mftraj.model.predictions import run_evaluate_predictions
    from mftraj.pipeline.stages.preprocess import run_preprocess

    raw, out = tmp_path / "raw", tmp_path / "out"
    _synth(raw)
    run_preprocess("waymo", raw, out, workers=1, progress=False)
    targets = _lateral_predictions(raw, tmp_path / "p.parquet", (2.5, 20, 20, 20, 20, 20))
    res = run_evaluate_predictions(out, tmp_path / "p.parquet", split="val", progress=False)
    m = res.metrics
    assert m["n_scored"] == sum(t["valid"][-1] for t in targets) and m["k"] == 6
    slow = 1.4 + (2.5 / 3 - 0.5) / 0.5 * 9.6
    for k in ("k1", "k6"):
        womd = m["challenge"][k]
        for kind in ["all", *sorted({t["type"] for t in targets})]:
            mine = [t for t in targets if kind in ("all", t["type"])]
            at8 = [t for t in mine if t["valid"][79]]
            r = womd[kind]
            assert r["8s"]["n_MR"] == r["8s"]["n_FDE"] == len(at8) and r["3s"]["n_FDE"] == sum(t["valid"][29] for t in mine)
            assert r["8s"]["MR"] == pytest.approx(np.mean([t["speed"] < slow for t in at8]))
            assert r["3s"]["MR"] == r["5s"]["MR"] == 1.0
            for sec in ("3s", "5s", "8s"):
                assert r[sec]["minFDE"] == pytest.approx(2.5, abs=2e-3) and r[sec]["minADE"] == pytest.approx(2.5, abs=2e-3)
            assert r["3s"]["mAP"] == 0.0 and 0 <= r["8s"]["mAP"] <= 1  # no true positive before 8 s
    assert 0 < m["challenge"]["k6"]["all"]["8s"]["MR"] < 1  # the set holds slow and fast targets
    assert "challenge" in m["baseline_cv"] and "k6" in m["baseline_knn"]["challenge"]
    md = (res.folder / "metrics.md").read_text()
    assert "Waymo Open Motion challenge metrics" in md and "| 6 | pedestrian |" in md


@pytest.mark.slow
def test_short_k6_training_and_predict_keyed_by_scenario_and_track(tmp_path) -> None:
    """A one-epoch K = 6 run on generated scenes: its evaluation carries the challenge keys, and
    ``predict`` on the raw shards writes one row per (scenario_id, track id of tracks_to_predict, mode,
    step), which ``evaluate --predictions`` scores exactly as the run."""
    import torch
    from mftraj.config import ModelConfig, TrainConfig
    from mftraj.flows.predict import run_predict
    from mftraj.flows.run import evaluate_run
    from mftraj.model.predictions import run_evaluate_predictions
    from mftraj.model.train import run_train
    from mftraj.pipeline.stages.preprocess import run_preprocess

    torch.set_num_threads(1)
    raw, out = tmp_path / "raw", tmp_path / "out"
    _synth(raw, n=30)
    run_preprocess("waymo", raw, out, workers=1, progress=False)
    small = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                        gn_groups=4, n_modes=6)
    run_train(out, small, TrainConfig(epochs=1, batch_size=16), run="k6", progress=False)
    by_run = evaluate_run(out, "k6", split="val", progress=False, device="cpu").metrics
    assert by_run["k"] == 6 and set(by_run["challenge"]) == {"k1", "k6"}
    assert set(by_run["challenge"]["k6"]["all"]) == {"3s", "5s", "8s"}
    run_predict(out / "runs" / "k6" / "best.pt", raw / "validation", tmp_path / "p.parquet", workers=1,
                progress=False, device="cpu")
    p = pl.read_parquet(tmp_path / "p.parquet")
    want = {(w["id"], w["tracks"][i][1]) for f in (raw / "validation").iterdir() for r in _wire_records(f)
            for w in [wire_scenario(r)] for i in w["predict"]}
    assert set(p.select("scene", "agent").unique().rows()) == want
    assert p.group_by("scene", "agent").len()["len"].unique().to_list() == [6 * 80]
    by_file = run_evaluate_predictions(out, tmp_path / "p.parquet", split="val", progress=False).metrics
    assert {k: v for k, v in by_file.items() if k != "model"} == {k: v for k, v in by_run.items() if k != "model"}


def test_chunks_follow_the_shards_and_read_from_their_first_record(tmp_path) -> None:
    """A chunk is a run of consecutive records of one shard, never two; reading a chunk that starts
    inside a shard seeks to its first record and gives the rows the whole shard's read gives."""
    from mftraj.pipeline.stages.preprocess import plan_chunks

    _synth(tmp_path, n=20, per_shard=8)
    refs = waymo.list_scenes(tmp_path, CFG)
    chunks = plan_chunks(refs, 3, by_file=True)
    for c in chunks:
        assert len({s.files for s in c.scenes}) == 1 and len(c.scenes) <= 3
        assert [s.select[0] for s in c.scenes] == list(range(c.scenes[0].select[0], c.scenes[0].select[0] + len(c.scenes)))
    assert sorted(s.name for c in chunks for s in c.scenes) == sorted(r.name for r in refs)
    whole, _ = waymo.read_scenes(tmp_path, refs, CFG)
    inner = next(c for c in chunks if c.scenes[0].select[0] > 0)
    part, stats = waymo.read_scenes(tmp_path, list(inner.scenes), CFG)
    want = whole.filter(pl.col("scene").is_in([s.name for s in inner.scenes])).sort("scene", "agent", "frame")
    assert part.height > 0 and part.sort("scene", "agent", "frame").equals(want)
    assert [stats[s.name]["record"] for s in inner.scenes] == [s.select[0] for s in inner.scenes]


def test_train_targets_moving_widens_training_only(tmp_path) -> None:
    _synth(tmp_path, n=20)
    refs = waymo.list_scenes(tmp_path, CFG)
    tracks = validate_tracks(compute_imputed(waymo.read_scenes(tmp_path, refs, CFG)[0], ImputeConfig(), waymo.RATE_HZ))
    splits = scene_splits({r.name: list(r.files) for r in refs}, resolve(SamplesConfig(), "waymo", 10.0), SamplesConfig())
    base = compute_samples(tracks, resolve(SamplesConfig(), "waymo", 10.0), SamplesConfig(), splits)
    wide_cfg = SamplesConfig(train_targets="moving")
    wide = compute_samples(tracks, resolve(wide_cfg, "waymo", 10.0), wide_cfg, splits)
    targets = tracks.filter(pl.col("role") == "target").select("scene", "agent").unique()
    assert base.select("scene", "agent").sort("scene", "agent").equals(targets.sort("scene", "agent"))
    assert set(base["frame"]) == set(wide["frame"]) == {10}
    extra = wide.join(base, on=["scene", "agent"], how="anti")
    assert extra.height > 0 and set(extra["split"]) == {"train"}
    assert wide.filter(pl.col("split") != "train").select("scene", "agent").sort("scene", "agent").equals(
        base.filter(pl.col("split") != "train").select("scene", "agent").sort("scene", "agent"))


def test_make_missing_on_womd_drops_k_history_steps_and_scores(tmp_path) -> None:
    """``make-missing`` on a WOMD folder: every val target keeps at most 11 - K of its 11 observed steps
    (exactly 11 - K where all were observed), its step at t always, and the derived set is scored."""
    from mftraj.config import MissingConfig
    from mftraj.model.evaluate import run_evaluate
    from mftraj.pipeline.stages.make_missing import run_make_missing
    from mftraj.pipeline.stages.manifest import read_manifest
    from mftraj.pipeline.stages.preprocess import run_preprocess

    raw, out = tmp_path / "raw", tmp_path / "out"
    _synth(raw, n=20)
    run_preprocess("waymo", raw, out, workers=1, progress=False)
    res = run_make_missing(out, MissingConfig(drop=3, seed=1, splits=("val",)), progress=False)
    n_val = read_manifest(out).split_counts()["val"]
    tracks = pl.concat([pl.read_parquet(p) for p in sorted((res.folder / "tracks").glob("*.parquet"))])
    samples = pl.concat([pl.read_parquet(p) for p in sorted((res.folder / "samples").glob("*.parquet"))])
    assert samples.height == n_val > 0 and set(samples["split"]) == {"val"}
    hist = tracks.join(samples.select("scene", "agent"), on=["scene", "agent"]).filter(pl.col("frame") <= 10)
    per = hist.sort("frame").group_by("scene", "agent").agg(n=pl.col("observed").sum(), last=pl.col("observed").last())
    assert per.height == n_val and per["last"].all() and (per["n"] <= 8).all() and (per["n"] == 8).any()
    r = run_evaluate(res.folder, baselines=("cv",), split="val", progress=False).metrics
    assert r["baseline_cv"]["n_samples"] == n_val
