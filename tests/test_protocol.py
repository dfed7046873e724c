"""Leak-free and protocol-exact on every dataset: the perturbation test on Argoverse 1 and 2 through
the per-scenario branch (neighbours by ``available``, the heading rotation, ``moving`` and
``scored`` targets), Argoverse's t as the dataset's constant, the neighbours' "last position seen
by t" by frame, and ``predict`` at the last frames of a highway recording."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import ARGO_REAL
from mftraj.config import FeaturesConfig, ImputeConfig, ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig
from mftraj.model.reader import ShardReader
from mftraj.pipeline.impute import compute_imputed
from mftraj.pipeline.samples import compute_samples, resolve, scene_splits
from mftraj.pipeline.stages.manifest import read_manifest
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth
from mftraj.pipeline.synth.argoverse2 import write_argoverse2

INPUTS = ("hist", "disp", "rel", "feat", "mask", "agent_mask", "origin", "rotation")


def _av1_folders(root: Path, n: int = 24) -> tuple[Path, Path]:
    """Two Argoverse 1 folders of the first ``n`` real scenarios (rewritten, not copied as such):
    some OTHERS tracks lose steps 16..20, so that rows imputed at t are known only at step 21, and
    the second folder has every position after step 19 moved."""
    a, b = root / "av1-a", root / "av1-b"
    a.mkdir(), b.mkdir()
    rng = np.random.default_rng(7)
    for f in sorted(ARGO_REAL.glob("*.csv"))[:n]:
        df = pl.read_csv(f, schema_overrides={"TIMESTAMP": pl.Float64, "X": pl.Float64, "Y": pl.Float64})
        step = df["TIMESTAMP"].rank("dense") - 1
        others = df["TRACK_ID"].unique().sort().to_list()[1::3]
        gap = pl.col("TRACK_ID").is_in(others) & (pl.col("OBJECT_TYPE") == "OTHERS") & step.is_between(16, 20)
        df = df.with_columns(step=step).filter(~gap)
        df.drop("step").write_csv(a / f.name)
        late = (df["step"] > 19).to_numpy()
        moved = df.with_columns(X=pl.Series(df["X"].to_numpy() + np.where(late, rng.normal(0, 2, df.height), 0)),
                                Y=pl.Series(df["Y"].to_numpy() + np.where(late, rng.normal(0, 2, df.height), 0)))
        moved.drop("step").write_csv(b / f.name)
    return a, b


def _av2_folders(root: Path, n: int = 16) -> tuple[Path, Path]:
    """Two generated Argoverse 2 folders; the focal and scored tracks of every scenario lose some
    history steps (imputed, as the pipeline's premise has it); the second folder has every
    position, heading and velocity after step 49 changed."""
    a, b = root / "av2-a", root / "av2-b"
    write_argoverse2(a, n, seed=4, split_shares=(0.6, 0.4, 0.0))
    write_argoverse2(b, n, seed=4, split_shares=(0.6, 0.4, 0.0))
    rng = np.random.default_rng(9)
    for pa_, pb in zip(sorted(a.rglob("scenario_*.parquet")), sorted(b.rglob("scenario_*.parquet"))):
        t = pq.read_table(pa_)
        cat, step = t.column("object_category").to_numpy(), t.column("timestep").to_numpy()
        drop = (cat >= 2) & np.isin(step, [3, 4, 30, 47, 48])  # focal (3) and scored (2) history gaps
        t = t.filter(pa.array(~drop))
        pq.write_table(t, pa_)
        late = t.column("timestep").to_numpy() > 49
        for col, sd in (("position_x", 3.0), ("position_y", 3.0), ("heading", 0.5), ("velocity_x", 2.0), ("velocity_y", 2.0)):
            i = t.schema.get_field_index(col)
            v = t.column(col).to_numpy()
            t = t.set_column(i, col, pa.array(v + np.where(late, rng.normal(0, sd, len(v)), 0.0)))
        pq.write_table(t, pb)
    return a, b


def _same_inputs(out_a: Path, out_b: Path, min_common: int) -> None:
    """Every input of the samples present in both folders is bit-identical; the futures differ."""
    ra = ShardReader(out_a)
    rb = ShardReader(out_b, feature_stats=ra.manifest.feature_stats)  # dataset constants, not inputs (README)
    sa, sb = ra.chunk_tables("samples").with_row_index("i"), rb.chunk_tables("samples").with_row_index("j")
    both = sa.join(sb, on=["scene", "agent", "frame"], how="inner", maintain_order="left")
    assert both.height >= min_common
    assert both["split"].equals(both["split_right"], check_names=False)
    assert both["neighbours"].equals(both["neighbours_right"], check_names=False)
    ba, bb = ra.batch(both["i"].to_numpy()), rb.batch(both["j"].to_numpy())
    for k in INPUTS:
        np.testing.assert_array_equal(ba[k], bb[k], err_msg=k)
    assert ba["mask"][:, 1:].any() and not np.array_equal(ba["fut"], bb["fut"])


def test_perturbing_argoverse1_after_t_changes_no_input(tmp_path):
    a, b = _av1_folders(tmp_path)
    # moving targets (chosen by their future: only which actors are targets may differ), a 5-step heading
    cfg = PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(16, 8), train_targets="moving",
                                                 heading_steps=5))
    run_preprocess("argoverse1", a, tmp_path / "out-a", cfg, workers=1, progress=False)
    run_preprocess("argoverse1", b, tmp_path / "out-b", cfg, workers=1, progress=False)
    tracks = ShardReader(tmp_path / "out-a").chunk_tables("tracks")
    assert ((~tracks["observed"]) & (tracks["frame"] <= 19) & (tracks["available"] > 19)).sum() > 0
    samples = ShardReader(tmp_path / "out-a").chunk_tables("samples")
    assert (samples["frame"] == 19).all() and samples.height > 24  # the AGENTs and some moving actors
    _same_inputs(tmp_path / "out-a", tmp_path / "out-b", min_common=24)


def test_argoverse_feature_statistics_see_nothing_after_t(tmp_path):
    """With the AGENT as the target (chosen at t), the standardisation statistics are computed
    from rows up to t only (``--frames history``): perturbing every position after t leaves them
    bit-identical; ``--frames all`` sums the later rows too, which the perturbation moves."""
    a, b = _av1_folders(tmp_path)
    for frames in ("history", "all"):
        cfg = PreprocessConfig(features=FeaturesConfig(frames=frames),
                               samples=SamplesConfig(split="ordered", split_counts=(16, 8)))
        outs = [tmp_path / f"{frames}-{raw.name}" for raw in (a, b)]
        for raw, out in zip((a, b), outs):
            run_preprocess("argoverse1", raw, out, cfg, workers=1, progress=False)
        stats = [read_manifest(out).feature_stats for out in outs]
        assert (stats[0] == stats[1]) == (frames == "history"), frames


def test_perturbing_argoverse2_after_t_changes_no_input(tmp_path):
    a, b = _av2_folders(tmp_path)
    cfg = PreprocessConfig(samples=SamplesConfig(train_targets="scored", heading_steps=3))
    run_preprocess("argoverse2", a, tmp_path / "out-a", cfg, workers=1, progress=False)
    run_preprocess("argoverse2", b, tmp_path / "out-b", cfg, workers=1, progress=False)
    r = ShardReader(tmp_path / "out-a")
    tracks, samples = r.chunk_tables("tracks"), r.chunk_tables("samples")
    roles = samples.join(tracks.select("scene", "agent", "frame", "role"), on=["scene", "agent", "frame"])
    assert {"focal", "scored"} <= set(roles["role"]) and (samples["frame"] == 49).all()
    # the focal tracks' dropped history steps were imputed, not refused
    assert tracks.filter((pl.col("role") == "focal") & ~pl.col("observed") & (pl.col("frame") < 49)).height > 0
    _same_inputs(tmp_path / "out-a", tmp_path / "out-b", min_common=samples.height)


# ------------------------------------------------------------------------------ t is the dataset's step


def _av2_tracks(root: Path, n: int = 6) -> tuple[pl.DataFrame, dict]:
    from mftraj.config import ParseConfig
    from mftraj.pipeline.adapters import argoverse2 as av2

    write_argoverse2(root, n, seed=2, split_shares=(1.0, 0.0, 0.0))
    cfg = ParseConfig(dataset="argoverse2")
    refs = av2.list_scenes(root, cfg)
    tracks, _ = av2.read_scenes(root, refs, cfg)
    return compute_imputed(tracks, ImputeConfig(), 10.0), {r.name: list(r.files) for r in refs}


def test_argoverse2_predicts_at_step_49_whatever_the_history(tmp_path):
    tracks, scenes = _av2_tracks(tmp_path)
    for history_s, future_s in ((5.0, 6.0), (2.0, 6.0), (1.0, 3.0)):
        cfg = SamplesConfig(history_s=history_s, future_s=future_s, train_targets="moving")
        proto = resolve(cfg, "argoverse2", 10.0)
        s = compute_samples(tracks, proto, cfg, scene_splits(scenes, proto, cfg))
        assert proto.history == round(history_s * 10)
        assert s.height >= len(scenes) and (s["frame"] == 49).all(), history_s  # 19 for 2 s before
        assert (s["n_future"] == proto.future).all()
    with pytest.raises(ValueError, match="at most 50 steps"):
        resolve(SamplesConfig(history_s=6.0), "argoverse2", 10.0)
    with pytest.raises(ValueError, match="60 steps after t = step 49"):
        resolve(SamplesConfig(future_s=7.0), "argoverse2", 10.0)


def test_shorter_history_truncates_the_window_that_ends_at_t(tmp_path):
    """Argoverse 1 at --history-s 1 and Argoverse 2 at --history-s 2: the batch holds steps
    t - H + 1 .. t and the official future, the same positions as the default windows' batch."""
    raw1 = tmp_path / "av1"
    raw1.mkdir()
    for f in sorted(ARGO_REAL.glob("*.csv"))[:4]:
        (raw1 / f.name).symlink_to(f)
    raw2 = tmp_path / "av2"
    write_argoverse2(raw2, 4, seed=6, split_shares=(0.0, 1.0, 0.0))
    for dataset, raw, hist_s, t, full in (("argoverse1", raw1, 1.0, 19, 20), ("argoverse2", raw2, 2.0, 49, 50)):
        split = SamplesConfig(split="ordered", split_counts=(0, 4)) if dataset == "argoverse1" else SamplesConfig()
        short = dataclasses.replace(split, history_s=hist_s)
        run_preprocess(dataset, raw, tmp_path / f"{dataset}-full", PreprocessConfig(samples=split), workers=1,
                       progress=False)
        run_preprocess(dataset, raw, tmp_path / f"{dataset}-short", PreprocessConfig(samples=short), workers=1,
                       progress=False)
        rf, rs = ShardReader(tmp_path / f"{dataset}-full"), ShardReader(tmp_path / f"{dataset}-short")
        h = rs.protocol.history
        assert h == round(hist_s * 10) and rf.protocol.history == full
        assert (np.asarray(rs.a["s_t"]) == t).all() and rs.n_samples == rf.n_samples == 4
        bf, bs = rf.batch(np.arange(4)), rs.batch(np.arange(4))
        np.testing.assert_array_equal(bs["hist"][:, 0], bf["hist"][:, 0, full - h:])  # the target's last h steps
        np.testing.assert_array_equal(bs["fut"], bf["fut"])
        np.testing.assert_array_equal(bs["origin"], bf["origin"])
        assert bs["fut_mask"].all()


def test_argoverse1_windows_that_do_not_fit_are_errors():
    with pytest.raises(ValueError, match="at most 20 steps"):
        resolve(SamplesConfig(history_s=3.0), "argoverse1", 10.0)
    with pytest.raises(ValueError, match="30 steps after t = step 19"):
        resolve(SamplesConfig(future_s=4.0), "argoverse1", 10.0)
    assert resolve(SamplesConfig(history_s=1.0, future_s=2.0), "argoverse1", 10.0).history == 10


# ------------------------------------------------------------------------------ neighbours by frame


def test_last_position_seen_by_t_does_not_depend_on_row_order(tmp_path):
    """The neighbours' "last position seen by t" is the row of the largest frame, not the last row:
    a table whose rows come in another order gives the same samples."""
    tracks, scenes = _av2_tracks(tmp_path)
    cfg = SamplesConfig(neighbour_radius_m=30.0)
    proto = resolve(cfg, "argoverse2", 10.0)
    splits = scene_splits(scenes, proto, cfg)
    want = compute_samples(tracks, proto, cfg, splits)
    assert want["neighbours"].list.len().sum() > 0
    # rows of each track in descending frame order, scenes interleaved: what a join may return
    shuffled = tracks.sort(["agent", "frame"], descending=[False, True])
    got = compute_samples(shuffled, proto, cfg, splits)
    assert got.equals(want)


# ------------------------------------------------------------------------------ predict needs no future


def test_highway_samples_without_future_for_predict(tmp_path):
    raw = tmp_path / "raw"
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=20.0, seed=3))
    from mftraj.config import ParseConfig
    from mftraj.pipeline.adapters import get_adapter

    ad = get_adapter("ngsim")
    (ref,) = ad.list_scenes(raw, ParseConfig())
    tracks = compute_imputed(ad.read_scene(raw, ref, ParseConfig())[0], ImputeConfig(), 5.0)
    cfg = SamplesConfig()
    train = compute_samples(tracks, resolve(cfg, "ngsim", 5.0), cfg)
    cfg2 = dataclasses.replace(cfg, need_future=False)
    every = compute_samples(tracks, resolve(cfg2, "ngsim", 5.0), cfg2)
    last = tracks.filter(pl.col("observed")).group_by("scene", "agent").agg(pl.col("frame").max())
    # each target's last observed frame has no future: a sample for predict only
    at_end = every.join(last, on=["scene", "agent", "frame"], how="semi")
    assert at_end.height > 0 and (at_end["n_future"] == 0).all()
    assert train.join(last, on=["scene", "agent", "frame"], how="semi").height == 0
    assert every.filter(pl.col("n_future") > 0).equals(train)


@pytest.mark.slow
def test_predict_covers_the_last_frames_of_a_recording(tmp_path):
    from mftraj.flows.predict import run_predict
    from mftraj.model.train import run_train

    raw = tmp_path / "raw"
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=20.0, seed=3))
    out = tmp_path / "out"
    small = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                        gn_groups=4)
    run_preprocess("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=10)), workers=1, progress=False)
    run_train(out, small, TrainConfig(epochs=1, batch_size=32, max_minutes=0.01), run="p", progress=False)
    table = pl.read_parquet(run_predict(out / "runs" / "p" / "best.pt", raw, tmp_path / "p.parquet", workers=1,
                                        progress=False).path)
    tracks = ShardReader(out).chunk_tables("tracks").filter(pl.col("observed"))
    last = tracks.group_by("scene", "agent").agg(pl.col("frame").max().alias("t_frame"))
    hit = table.select("scene", "agent", "t_frame").unique().join(last, on=["scene", "agent", "t_frame"], how="semi")
    assert hit.height > 0  # targets predicted at their last frame, where nothing follows to score
    assert table["frame"].max() > tracks["frame"].max()  # predictions reach past the recording's end
