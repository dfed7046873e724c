"""``mftraj preprocess tracks``: the plain tracks table (``pipeline/adapters/tracks.py``).

The real Argoverse 1 scenarios converted to one table give the tracks, features and samples of
``preprocess argoverse1``; the options (rate, history, future, split) and every refusal of a bad
table (one line naming the file, the column and the row).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from conftest import ARGO_REAL, ARGO_SPLIT
from mftraj.cli import app
from mftraj.config import ParseConfig, PreprocessConfig, SamplesConfig, TracksOptions
from mftraj.pipeline.adapters import tracks as adapter
from mftraj.pipeline.schema import InputError
from mftraj.pipeline.stages.manifest import read_manifest
from mftraj.pipeline.stages.preprocess import run_preprocess
from typer.testing import CliRunner


def argoverse1_table(folder: Path) -> pl.DataFrame:
    """Every Argoverse 1 scenario CSV of ``folder`` as one tracks table, as a user would write it: the
    scenario's stem as scene, TRACK_ID as agent, the step (rank of the TIMESTAMP among the file's
    distinct ones: Argoverse's timestamps drift off a 10 Hz grid, so ``t`` would not be on it) as
    frame, the AGENT as the target, every actor a vehicle."""
    parts = []
    for f in sorted(folder.glob("*.csv")):
        d = pl.read_csv(f, schema_overrides={"TRACK_ID": pl.String})
        parts.append(d.select(
            pl.lit(f.stem).alias("scene"), pl.col("TRACK_ID").alias("agent"),
            (pl.col("TIMESTAMP").rank("dense") - 1).cast(pl.Int64).alias("frame"),
            pl.col("X").alias("x"), pl.col("Y").alias("y"), pl.lit("vehicle").alias("type"),
            (pl.col("OBJECT_TYPE") == "AGENT").alias("target")))
    return pl.concat(parts)


def table_bytes(df: pl.DataFrame) -> bytes:
    """The Parquet bytes of a table written plainly: equal bytes, equal values (float bits included),
    dtypes, order and chunking of pages."""
    buf = io.BytesIO()
    df.write_parquet(buf, statistics=False)
    return buf.getvalue()


def stage(out: Path, name: str) -> list[pl.DataFrame]:
    m = read_manifest(out)
    return [pl.read_parquet(out / c.outputs[name]) for c in m.chunks]


@pytest.mark.slow
def test_argoverse1_as_a_tracks_table_gives_its_tracks_features_and_samples_byte_for_byte(argo_out, tmp_path):
    table = tmp_path / "argoverse1.parquet"
    argoverse1_table(ARGO_REAL).write_parquet(table)
    out = tmp_path / "tracks-out"
    run_preprocess("tracks", table, out, PreprocessConfig(samples=ARGO_SPLIT), progress=False)
    ours, theirs = read_manifest(out), read_manifest(argo_out)
    assert [list(c.scenes) for c in ours.chunks] == [list(c.scenes) for c in theirs.chunks]  # 5 chunks of 256
    assert ours.config["parse"]["options"]["tracks_file"] == "argoverse1.parquet"
    for a, b in zip(stage(out, "tracks"), stage(argo_out, "tracks")):
        # what the table cannot say: the adapter's name, and Argoverse's AV (an "other" here, a non-target)
        assert set(a["dataset"]) == {"tracks"} and (b["role"] == "av").any()
        b = b.with_columns(dataset=pl.lit("tracks"), role=pl.col("role").replace({"av": "other"}))
        assert table_bytes(a) == table_bytes(b)
    for name in ("features", "samples"):
        for a, b in zip(stage(out, name), stage(argo_out, name)):
            assert table_bytes(a) == table_bytes(b), name
    assert [c.train_feature_stats for c in ours.chunks] == [c.train_feature_stats for c in theirs.chunks]
    assert [c.samples for c in ours.chunks] == [c.samples for c in theirs.chunks]


def small_table(n_scenes: int = 4, rate: float = 5.0, steps: int = 20, seed: int = 0) -> pl.DataFrame:
    """Scenes of three agents driving along x at 10 m/s with a little noise; agent 0 the target."""
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_scenes):
        for a in range(3):
            for k in range(steps):
                rows.append({"scene": f"s{s}", "agent": a, "t": 100.0 + k / rate, "x": 10.0 * k / rate + 5 * a,
                             "y": 3.5 * a + rng.normal(0, 0.05), "type": "car", "target": a == 0,
                             "split": ("train", "train", "val", "test")[s % 4]})
    return pl.DataFrame(rows)


def test_options_rate_history_future_and_split(tmp_path):
    table = tmp_path / "mine.csv"
    small_table().write_csv(table)
    out = tmp_path / "out"
    cfg = PreprocessConfig(parse=ParseConfig(dataset="tracks", rate_hz=5.0),
                           samples=SamplesConfig(history_s=1.0, future_s=2.0))
    run_preprocess("tracks", table, out, cfg, progress=False, workers=1)
    m = read_manifest(out)
    assert m.rate_hz == 5.0
    tracks = pl.concat(stage(out, "tracks"))
    # t from each scene's first time (100 s here), frames on the 5 Hz grid
    assert tracks["frame"].min() == 0 and tracks["frame"].max() == 19 and tracks["t"].max() == 19 / 5
    assert set(tracks.filter(pl.col("agent") == 0)["role"]) == {"agent"} and set(tracks["agent_type"]) == {"car"}
    samples = pl.concat(stage(out, "samples"))
    # history 1 s = 5 steps (t included): one sample per scene, its target at frame 4; the split column's splits
    assert samples.select("scene", "agent", "frame", "split").rows() == [
        ("s0", 0, 4, "train"), ("s1", 0, 4, "train"), ("s2", 0, 4, "val"), ("s3", 0, 4, "test")]
    from mftraj.model.reader import ShardReader

    proto = ShardReader(out).protocol
    assert (proto.history, proto.future) == (5, 10)
    # --split given wins over the column
    out2 = tmp_path / "out2"
    cfg2 = PreprocessConfig(parse=cfg.parse, samples=SamplesConfig(history_s=1.0, future_s=2.0, split="ordered",
                                                                   split_counts=(1, 1)))
    run_preprocess("tracks", table, out2, cfg2, progress=False, workers=1)
    assert pl.concat(stage(out2, "samples"))["split"].to_list() == ["train", "val", "test", "test"]


def test_folder_of_tables_and_the_command_line(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    t = small_table(n_scenes=4)
    t.filter(pl.col("scene") < "s2").drop("split").write_parquet(raw / "a.parquet")
    t.filter(pl.col("scene") >= "s2").drop("split").write_csv(raw / "b.csv")
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["preprocess", "tracks", str(raw), str(out), "--rate-hz", "5", "--history-s", "1",
                                 "--future-s", "2", "--split", "ordered", "--split-counts", "2,1", "--no-progress",
                                 "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert r.output.startswith("4 scenes, 240 track rows")
    m = json.loads((out / "manifest.json").read_text())
    assert m["dataset"] == "tracks" and m["config"]["parse"]["options"] == {"tracks_max_speed_mps": 100.0,
                                                                          "tracks_file": None}
    # a table's own option, typed: refused as another dataset's, checked as its own
    r = CliRunner().invoke(app, ["preprocess", "ngsim", str(raw), str(out), "--tracks-max-speed-mps", "5"])
    assert r.exit_code == 2 and "--tracks-max-speed-mps is an option of the dataset tracks, not ngsim" in r.output
    r = CliRunner().invoke(app, ["check", "tracks", str(raw), "--rate-hz", "5"])
    assert r.exit_code == 0 and r.output.strip().endswith(": OK"), r.output


def bad(tmp_path: Path, df: pl.DataFrame, suffix: str = ".csv", rate: float = 5.0, **opts) -> str:
    """The one-line error of preprocessing ``df`` written as a table."""
    path = tmp_path / f"bad{suffix}"
    df.write_csv(path) if suffix == ".csv" else df.write_parquet(path)
    cfg = ParseConfig(dataset="tracks", rate_hz=rate, options=TracksOptions(tracks_file=path.name, **opts))
    with pytest.raises(InputError) as e:
        refs = adapter.list_scenes(tmp_path, cfg)
        adapter.read_scenes(tmp_path, refs, cfg)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{path}: ")
    return msg[len(f"{path}: "):]


def test_bad_tables_are_one_line_naming_file_column_and_row(tmp_path):
    t = small_table(n_scenes=2, steps=6).drop("split")
    assert bad(tmp_path, t.drop("y")) == "column y: missing (a tracks table has scene, agent, t or frame, x, y)"
    assert bad(tmp_path, t.drop("t")) == "column t: missing: give t (seconds) or frame (steps)"
    assert bad(tmp_path, t.with_columns(frame=pl.lit(0))) == "column t: both t and frame: give one"
    # row 7 (0-based; line 9 of the CSV) repeats row 6's time
    dup = t.with_columns(t=pl.when(pl.int_range(pl.len()) == 7).then(pl.col("t").shift(1)).otherwise("t"))
    assert bad(tmp_path, dup) == "line 9, column t: agent 1 of scene 's0' has a row at this time already (line 8)"
    assert bad(tmp_path, dup, ".parquet") == "row 7, column t: agent 1 of scene 's0' has a row at this time already (row 6)"
    back = pl.concat([t.slice(0, 3), t.slice(4, 1), t.slice(3, 1), t.slice(5)])
    assert bad(tmp_path, back) == ("line 6, column t: time goes back for agent 0 of scene 's0': each agent's rows come "
                                   "in time order")
    nan = t.with_columns(x=pl.when(pl.int_range(pl.len()) == 10).then(float("nan")).otherwise("x"))
    assert bad(tmp_path, nan, ".parquet") == "row 10, column x: nan is not a finite position"
    empty = t.with_columns(y=pl.when(pl.int_range(pl.len()) == 4).then(None).otherwise("y"))
    assert bad(tmp_path, empty) == "line 6, column y: empty"
    text = t.with_columns(x=pl.col("x").cast(pl.String)).with_columns(
        x=pl.when(pl.int_range(pl.len()) == 3).then(pl.lit("12,5")).otherwise("x"))
    assert bad(tmp_path, text) == "line 5, column x: '12,5' is not a number"
    # mixed units: one scene's times in milliseconds, another's positions in millimetres
    ms = t.with_columns(t=pl.when(pl.col("scene") == "s1").then(pl.col("t") * 1000).otherwise("t"))
    assert bad(tmp_path, ms) == ("line 20, column t: scene 's1': its agents' median step is 1000 steps at 5 Hz, not 1: "
                                 "t is in another unit or at another rate (--rate-hz)")
    off = t.with_columns(t=pl.when(pl.int_range(pl.len()) == 4).then(pl.col("t") + 0.1).otherwise("t"))
    assert bad(tmp_path, off) == ("line 6, column t: 100.9 s is 4.50 steps after the scene's first time at 5 Hz, off "
                                  "the step grid: t is in seconds at --rate-hz (milliseconds? another rate?)")
    mm = t.with_columns(x=pl.when(pl.col("scene") == "s1").then(pl.col("x") * 1000).otherwise("x"))
    assert bad(tmp_path, mm) == ("line 21, column x: scene 's1' moves at a median 10000 m/s (over "
                                 "--tracks-max-speed-mps 100): positions are not in metres?")
    split = small_table(n_scenes=1, steps=4).with_columns(
        split=pl.when(pl.int_range(pl.len()) == 5).then(pl.lit("val")).otherwise("split"))
    assert bad(tmp_path, split) == "line 7, column split: scene 's0' is in two splits"
    flip = t.with_columns(target=pl.when(pl.int_range(pl.len()) == 2).then(False).otherwise("target"))
    assert bad(tmp_path, flip) == "line 4, column target: agent 0 of scene 's0' is a target in some rows and not in others"
    kind = t.with_columns(type=pl.when(pl.int_range(pl.len()) == 1).then(pl.lit("lorry")).otherwise("type"))
    assert bad(tmp_path, kind).startswith("line 3, column type: 'lorry' is not one of car, truck")


def test_speed_check_can_be_turned_off_and_a_table_in_metres_passes(tmp_path):
    t = small_table(n_scenes=1, steps=6).drop("split")
    mm = t.with_columns(x=pl.col("x") * 1000)
    path = tmp_path / "mm.parquet"
    mm.write_parquet(path)
    cfg = ParseConfig(dataset="tracks", rate_hz=5.0, options=TracksOptions(tracks_file=path.name, tracks_max_speed_mps=0))
    df, _ = adapter.read_scenes(tmp_path, adapter.list_scenes(tmp_path, cfg), cfg)
    assert df.height == 18 and df["x"].max() == mm["x"].max()


@pytest.mark.slow
def test_a_model_trained_on_a_table_predicts_another_table_file(tmp_path):
    """predict takes a table file itself (the adapter's from_raw): not the training table's name, which
    the checkpoint's preprocessing config records."""
    train = tmp_path / "train.parquet"
    small_table(n_scenes=8).with_columns(split=pl.lit("train")).with_columns(
        split=pl.when(pl.col("scene") == "s7").then(pl.lit("val")).otherwise("split")).write_parquet(train)
    new = tmp_path / "new.csv"
    small_table(n_scenes=2, seed=1).drop("split").write_csv(new)
    out = tmp_path / "out"
    common = ["--rate-hz", "5", "--history-s", "1", "--future-s", "2", "--no-progress"]
    r = CliRunner().invoke(app, ["preprocess", "tracks", str(train), str(out), *common, "--workers", "1"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["train", str(out), "--epochs", "1", "--run", "one", "--no-progress"])
    assert r.exit_code == 0, r.output
    preds = tmp_path / "preds.parquet"
    r = CliRunner().invoke(app, ["predict", str(out / "runs" / "one" / "best.pt"), str(new), "-o", str(preds),
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    p = pl.read_parquet(preds)
    assert sorted(p["scene"].unique().to_list()) == ["s0", "s1"] and set(p["agent"]) == {0}
    # one mode (K = 1), the 10 future steps (2 s at 5 Hz) of each scene's target
    assert p.height == 2 * 10 and sorted(set(p["step"])) == list(range(1, 11)) and set(p["mode"]) == {0}
