"""The sample index: CS-LSTM windows, split and grid; Argoverse's one sample per scenario."""

import polars as pl
import pytest
from mftraj.config import SamplesConfig
from mftraj.pipeline.samples import compute_samples, resolve, scene_fold, scene_splits
from mftraj.pipeline.schema import conform

RATE = 5.0


def recording(tracks: dict[int, tuple[range, float, float, int]], scene="rec") -> pl.DataFrame:
    """agent -> (frames, x0, speed per frame, lane); y = 3.7 * lane (m)."""
    rows = [{"dataset": "ngsim", "scene": scene, "agent": a, "frame": f, "t": f / RATE, "x": x0 + v * f,
             "y": 3.7 * lane, "agent_type": "car", "role": "other", "lane": lane}
            for a, (frames, x0, v, lane) in tracks.items() for f in frames]
    return conform(pl.DataFrame(rows))


def test_protocol_defaults():
    p = resolve(SamplesConfig(), "ngsim", 5.0)
    assert (p.history, p.future, p.split, p.neighbours) == (16, 25, "vehicle-id", "grid")
    p = resolve(SamplesConfig(history_s=2.0, future_s=4.0), "highd", 5.0)
    assert (p.history, p.future) == (11, 20)
    p = resolve(SamplesConfig(), "argoverse1", 10.0)
    assert (p.history, p.future, p.split, p.neighbours, p.per_scenario) == (20, 30, "folder", "radius", True)
    with pytest.raises(ValueError, match="highway"):
        resolve(SamplesConfig(split="vehicle-id"), "argoverse1", 10.0)


def test_cs_lstm_split_by_vehicle_id_no_vehicle_in_two_splits():
    tr = recording({a: (range(40), 10.0 * a, 1.0, 1 + a % 3) for a in range(1, 11)})
    s = compute_samples(tr, resolve(SamplesConfig(), "ngsim", RATE), SamplesConfig())
    per_vehicle = s.group_by("agent").agg(pl.col("split").unique())
    assert per_vehicle["split"].list.len().max() == 1
    split = dict(zip(per_vehicle["agent"], per_vehicle["split"].list.first()))
    # max id 10: train <= round(7.0) = 7, val <= round(8.0) = 8, test the rest
    assert split == {**{a: "train" for a in range(1, 8)}, 8: "val", 9: "test", 10: "test"}


def test_history_and_future_windows():
    tr = recording({1: (range(20), 0.0, 1.0, 2), 2: (range(15), 50.0, 1.0, 2), 3: (range(60), 200.0, 1.0, 2)})
    s = compute_samples(tr, resolve(SamplesConfig(), "ngsim", RATE), SamplesConfig())
    a1 = s.filter(pl.col("agent") == 1)
    # 16 steps of history including t: the first sample is at frame 15; the last needs one future step
    assert a1["frame"].to_list() == [15, 16, 17, 18]
    assert a1["n_future"].to_list() == [4, 3, 2, 1]
    assert s.filter(pl.col("agent") == 2).height == 0  # 15 frames: never 3 s of history
    full = compute_samples(tr, resolve(SamplesConfig(full_future=True), "ngsim", RATE), SamplesConfig(full_future=True))
    assert full.filter(pl.col("agent") == 1).height == 0
    assert (full["n_future"] == 25).all() and full.filter(pl.col("agent") == 3)["frame"].to_list() == list(range(15, 35))


def test_history_must_be_one_segment():
    tr = recording({1: (list(range(10)) + list(range(20, 45)), 0.0, 1.0, 2)})
    tr = tr.with_columns(segment=pl.when(pl.col("frame") >= 20).then(1).otherwise(0).cast(pl.Int32))
    s = compute_samples(tr, resolve(SamplesConfig(), "ngsim", RATE), SamplesConfig())
    assert s["frame"].min() == 35  # 16 steps of the second segment: frames 20..35


def test_grid_neighbours():
    # target agent 1 in lane 2 at x = 100 + f; neighbours placed relative to it
    tr = recording({
        1: (range(30), 100.0, 1.0, 2),
        2: (range(30), 120.0, 1.0, 2),   # same lane, 20 m ahead: in
        3: (range(30), 130.0, 1.0, 2),   # same lane, 30 m ahead (> 90 ft): out
        4: (range(30), 90.0, 1.0, 3),    # right lane, 10 m behind: in
        5: (range(30), 105.0, 1.0, 4),   # two lanes away: out
        6: (range(30), 75.0, 1.0, 1),    # left lane, 25 m behind: in
    })
    cfg = SamplesConfig(split_fractions=(1.0, 1.0))
    s = compute_samples(tr, resolve(cfg, "ngsim", RATE), cfg).filter(pl.col("agent") == 1)
    assert s["neighbours"].to_list()[0] == [4, 2, 6]  # nearest first
    cfg = SamplesConfig(neighbours="radius", neighbour_radius_m=12.0, split_fractions=(1.0, 1.0))
    s = compute_samples(tr, resolve(cfg, "ngsim", RATE), cfg).filter(pl.col("agent") == 1)
    assert s["neighbours"].to_list()[0] == [5, 4]
    cfg = SamplesConfig(max_neighbours=1, split_fractions=(1.0, 1.0))
    s = compute_samples(tr, resolve(cfg, "ngsim", RATE), cfg).filter(pl.col("agent") == 1)
    assert s["neighbours"].to_list()[0] == [4]


def test_stdan_split_is_by_row_and_seeded():
    tr = recording({a: (range(40), 10.0 * a, 1.0, 2) for a in range(1, 6)})
    cfg = SamplesConfig(split="stdan", seed=3)
    a = compute_samples(tr, resolve(cfg, "ngsim", RATE), cfg)
    b = compute_samples(tr, resolve(cfg, "ngsim", RATE), cfg)
    assert a.equals(b) and set(a["split"]) == {"train", "val", "test"}
    assert a.group_by("agent").agg(pl.col("split").n_unique())["split"].max() > 1  # vehicles leak: by design


def test_scene_splits_by_folder_and_order():
    scenes = {"1": ["train/data/1.csv"], "2": ["val/data/2.csv"], "3": ["test_obs/data/3.csv"]}
    p = resolve(SamplesConfig(), "argoverse1", 10.0)
    assert scene_splits(scenes, p, SamplesConfig()) == {"1": "train", "2": "val", "3": "test"}
    with pytest.raises(ValueError, match="--split ordered"):
        scene_splits({"9": ["9.csv"]}, p, SamplesConfig())
    cfg = SamplesConfig(split="ordered", split_counts=(1, 1))
    assert scene_splits({"b": ["b.csv"], "a": ["a.csv"], "c": ["c.csv"]}, resolve(cfg, "argoverse1", 10.0), cfg) == \
        {"a": "train", "b": "val", "c": "test"}


def test_kfold_scores_every_scene_once():
    """--split kfold: over the folds every scene is test exactly once; a fold's train and val come
    from the other folds only; the assignment is the scene name's hash, not its place in the folder."""
    names = [str(i) for i in range(0, 3000, 7)] + ["a/b", "scénario"]
    scenes = {s: [f"{s}.csv"] for s in names}
    runs = []
    for fold in range(5):
        cfg = SamplesConfig(split="kfold", folds=5, fold=fold)
        runs.append(scene_splits(scenes, resolve(cfg, "argoverse1", 10.0), cfg))
    for s in names:
        roles = [r[s] for r in runs]
        assert roles.count("test") == 1  # scored once, by the fold that held it out
        f, val = scene_fold(s, 5)
        assert runs[f][s] == "test"
        # trained on (or validated on) in every other fold, and the same role in each of them
        assert set(roles[:f] + roles[f + 1:]) == {"val" if val else "train"}
    sizes = [sum(v == "test" for v in r.values()) for r in runs]
    assert sum(sizes) == len(names) and min(sizes) > 0.7 * len(names) / 5
    n_val = sum(v == "val" for v in runs[0].values())
    assert 0.5 < n_val / (len(names) - sizes[0]) * 5 < 1.5  # val is about a fifth of the other folds
    # the fold of a scene does not depend on the other scenes or their order
    cfg = SamplesConfig(split="kfold", folds=5, fold=2)
    few = {s: scenes[s] for s in reversed(names[:9])}
    assert scene_splits(few, resolve(cfg, "argoverse1", 10.0), cfg) == {s: runs[2][s] for s in names[:9]}
    # SHA-256 of the name, fixed across processes and machines: values recorded once, so a change of
    # the assignment (which would mix the folds of earlier runs) fails here
    assert [scene_fold(s, 5) for s in ("10", "1000", "abc")] == [(0, False), (1, False), (4, False)]


def test_kfold_options_are_checked():
    with pytest.raises(ValueError, match="the folds are 0 to 4"):
        SamplesConfig(split="kfold", folds=5, fold=5)
    with pytest.raises(ValueError, match="options of --split kfold"):
        SamplesConfig(split="ordered", fold=1)
    with pytest.raises(ValueError, match="folds"):
        SamplesConfig(split="kfold", folds=1)
    with pytest.raises(ValueError, match="Argoverse"):
        resolve(SamplesConfig(split="kfold"), "ngsim", 5.0)


@pytest.mark.slow
def test_real_argoverse_index(argo_out):
    s = pl.concat([pl.read_parquet(p) for p in sorted((argo_out / "samples").glob("*.parquet"))])
    from conftest import ARGO_REAL, ARGO_SPLIT

    n = len(list(ARGO_REAL.glob("*.csv")))  # the real folder's scenarios
    assert s.height == n and s["scene"].n_unique() == n  # one sample per scenario
    assert (s["frame"] == 19).all() and (s["n_future"] == 30).all()
    tracks = pl.concat([pl.read_parquet(p) for p in sorted((argo_out / "tracks").glob("*.parquet"))])
    roles = s.join(tracks.select("scene", "agent", "frame", "role"), on=["scene", "agent", "frame"])
    assert (roles["role"] == "agent").all() and roles.height == n
    n_train = ARGO_SPLIT.split_counts[0]
    assert s["split"].value_counts().sort("split").rows() == [("train", n_train), ("val", n - n_train)]
    # neighbours: seen by step 19 and within 50 m of the AGENT at step 19, never the AGENT itself
    row = s.row(0, named=True)
    sc = tracks.filter((pl.col("scene") == row["scene"]) & (pl.col("available") <= 19))
    me = sc.filter((pl.col("agent") == row["agent"]) & (pl.col("frame") == 19)).row(0, named=True)
    last = sc.group_by("agent").agg(pl.col("x").last(), pl.col("y").last())
    near = (last.with_columns(d=((pl.col("x") - me["x"]) ** 2 + (pl.col("y") - me["y"]) ** 2).sqrt())
            .filter((pl.col("agent") != row["agent"]) & (pl.col("d") <= 50.0)).sort("d"))
    assert row["neighbours"] == near["agent"].to_list()[:38]
    assert row["agent"] not in row["neighbours"]
    assert s["neighbours"].list.len().max() <= 38


@pytest.mark.slow
def test_moving_training_targets_on_real_argoverse(argo_out):
    """--train-targets moving: extra targets only in training scenes, each complete and moving."""
    tracks = pl.concat([pl.read_parquet(p) for p in sorted((argo_out / "tracks").glob("*.parquet"))])
    scenes = sorted(tracks["scene"].unique())
    cfg = SamplesConfig(split="ordered", split_counts=(1000, 200), train_targets="moving")
    proto = resolve(cfg, "argoverse1", 10.0)
    splits = scene_splits({s: [f"{s}.csv"] for s in scenes}, proto, cfg)
    s = compute_samples(tracks, proto, cfg, splits)
    roles = s.join(tracks.select("scene", "agent", "frame", "role"), on=["scene", "agent", "frame"])
    assert (roles.filter(pl.col("split") != "train")["role"] == "agent").all()
    assert roles.filter(pl.col("split") != "train").height == len(scenes) - 1000
    extra = roles.filter(pl.col("role") != "agent")
    assert extra.height > 2000 and (extra["split"] == "train").all() and (extra["n_future"] == 30).all()
    assert (s["frame"] == 19).all() and s.select("scene", "agent").is_unique().all()
    one = extra.row(0, named=True)
    own = tracks.filter((pl.col("scene") == one["scene"]) & (pl.col("agent") == one["agent"]) & pl.col("observed"))
    assert own.height == 50
    assert ((own["x"][-1] - own["x"][0]) ** 2 + (own["y"][-1] - own["y"][0]) ** 2) ** 0.5 > 2.0
    assert one["agent"] not in one["neighbours"]
