"""Reader, metrics, baselines and `mftraj evaluate`: hand-checked values, causality, real Argoverse."""

import dataclasses
import json
import shutil

import numpy as np
import polars as pl
import pytest
from mftraj.config import FeaturesConfig, PreprocessConfig
from mftraj.model.baselines import LinearBaseline, behavior_summary, predict_cv
from mftraj.model.evaluate import run_evaluate, score
from mftraj.model.metrics import (
    l2_errors,
    leaderboard_metrics,
    min_ade_fde,
    ranked_metrics,
    rmse_at_seconds,
    rmse_by_step,
)
from mftraj.model.reader import ShardReader
from mftraj.pipeline.stages.manifest import read_manifest
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth


def test_metrics_by_hand():
    # two samples, two steps; errors 3-4-5 triangles
    pred = np.zeros((2, 1, 2, 2))
    fut = np.array([[[3.0, 4.0], [6.0, 8.0]], [[0.0, 1.0], [0.0, 2.0]]])
    err = l2_errors(pred, fut)  # [[5, 10], [1, 2]]
    np.testing.assert_allclose(err[:, 0], [[5, 10], [1, 2]])
    mask = np.array([[True, True], [True, False]])
    # step 1: sqrt((25 + 1) / 2); step 2: only sample 0 -> 10
    np.testing.assert_allclose(rmse_by_step(err, mask), [np.sqrt(13.0), 10.0])
    assert rmse_at_seconds(err, mask, rate_hz=1.0) == pytest.approx([np.sqrt(13.0), 10.0])
    m = min_ade_fde(err, mask)  # sample 1's last step is unobserved: only sample 0 is scored
    assert m == {"minADE": 7.5, "minFDE": 10.0, "MR": 1.0, "n_scored": 1}


def test_paired_bootstrap():
    from mftraj.model.metrics import paired_bootstrap

    a = np.random.default_rng(1).normal(5, 2, 300)
    same = paired_bootstrap(a, a)
    assert same["mean"] == 0 and same["ci95"] == [0.0, 0.0] and same["share_positive"] == 0
    shifted = paired_bootstrap(a + 0.5, a)
    assert shifted["mean"] == pytest.approx(0.5) and shifted["ci95"] == pytest.approx([0.5, 0.5])
    noisy = paired_bootstrap(a + np.random.default_rng(2).normal(0.3, 1, 300), a)
    assert noisy["ci95"][0] < 0.3 < noisy["ci95"][1] and noisy["ci95"][1] - noisy["ci95"][0] < 0.5


def test_min_over_guesses_chooses_by_fde():
    fut = np.zeros((1, 3, 2))
    pred = np.zeros((1, 2, 3, 2))
    pred[0, 0, :, 0] = [0.1, 0.1, 3.0]  # good ADE, bad FDE
    pred[0, 1, :, 0] = [2.0, 2.0, 1.0]  # worse ADE, best FDE
    m = min_ade_fde(l2_errors(pred, fut), np.ones((1, 3), bool))
    assert m["minFDE"] == pytest.approx(1.0) and m["minADE"] == pytest.approx(5.0 / 3) and m["MR"] == 0.0


def test_leaderboard_metrics_by_hand():
    """Three samples, three guesses, three steps. Sample 0: probabilities 0.2, 0.1, 0.3 (sum 0.6, so
    normalised to 1/3, 1/6, 1/2). Sample 1: its middle step unobserved, a tie between guesses 0 and 1
    (the earlier is the most probable). Sample 2: last step unobserved, not scored."""
    err = np.array([
        [[1, 1, 4], [2, 2, 1], [0.5, 0.5, 3]],
        [[1, 100, 1.5], [3, 3, 3], [9, 9, 9]],
        [[50, 50, 50], [50, 50, 50], [50, 50, 50]],
    ], dtype=float)
    prob = np.array([[0.2, 0.1, 0.3], [0.5, 0.5, 0.0], [1.0, 0.0, 0.0]])
    mask = np.array([[True, True, True], [True, False, True], [True, True, False]])
    one = ranked_metrics(err, prob, mask, 1)
    # K = 1: sample 0 takes guess 2 (FDE 3, ADE 4/3, a miss); sample 1 guess 0 (FDE 1.5, ADE (1 + 1.5) / 2)
    assert one["minFDE"] == pytest.approx((3 + 1.5) / 2) and one["MR"] == 0.5
    assert one["minADE"] == pytest.approx((4 / 3 + 1.25) / 2)
    six = ranked_metrics(err, prob, mask, 6)  # K = 3 < 6: all three guesses count
    # sample 0: guess 1 has the lowest FDE (1; ADE 5/3; p = 0.1 / 0.6); sample 1: guess 0 (p = 0.5)
    assert six["minFDE"] == pytest.approx((1 + 1.5) / 2) and six["MR"] == 0.0
    assert six["minADE"] == pytest.approx((5 / 3 + 1.25) / 2)
    assert six["brier_minFDE"] == pytest.approx(((1 + (1 - 1 / 6) ** 2) + (1.5 + 0.5**2)) / 2)
    keys = leaderboard_metrics(err, prob, mask)
    # named by the three scored: a best of three is never reported as a best of six
    assert keys == {"minADE_k1": one["minADE"], "minFDE_k1": one["minFDE"], "MR_k1": one["MR"],
                    "minADE_k3": six["minADE"], "minFDE_k3": six["minFDE"], "MR_k3": six["MR"],
                    "brier_minFDE_k3": six["brier_minFDE"]}
    # a single trajectory: K = 1 keys only
    assert set(leaderboard_metrics(err[:, :1], np.ones((3, 1)), mask)) == {"minADE_k1", "minFDE_k1", "MR_k1"}


def test_more_than_six_guesses_keep_the_six_most_probable():
    err = np.full((1, 8, 2), 3.0)
    err[0, 7] = 0.0  # the exact guess is the least probable one
    prob = np.array([[0.15] * 6 + [0.05, 0.05]])
    six = ranked_metrics(err, prob, np.ones((1, 2), bool), 6)
    # the kept probabilities 0.15 each are renormalised to 1/6
    assert six["minFDE"] == 3.0 and six["MR"] == 1.0 and six["brier_minFDE"] == pytest.approx(3 + (5 / 6) ** 2)
    assert min_ade_fde(err, np.ones((1, 2), bool))["minFDE"] == 0.0  # today's key: the best of all K


@pytest.mark.parametrize("bad", [[1.2, 0.1], [-0.1, 0.5], [np.nan, 0.5], [0.0, 0.0]])
def test_bad_probabilities_are_one_line_errors(bad):
    err, mask = np.ones((2, 2, 3)), np.ones((2, 3), bool)
    prob = np.array([[0.5, 0.5], bad])
    with pytest.raises(ValueError, match="sample 1 has probabilities"):
        ranked_metrics(err, prob, mask, 6)
    with pytest.raises(ValueError, match="expected"):
        ranked_metrics(err, prob[:, :1], mask, 6)


def test_behavior_summary_by_hand():
    """Target seen at steps 1 and 2 of 3; neighbour 1 seen at t; neighbour 2 seen before t only;
    slot 3 absent (its garbage never counts)."""
    feat = np.arange(4 * 3 * 2, dtype=float).reshape(1, 4, 3, 2)
    mask = np.array([[[False, True, True], [True, True, True], [True, True, False], [True, True, True]]])
    batch = {"feat": feat, "mask": mask, "agent_mask": np.array([[True, True, True, False]])}
    own, own_mean, nb = behavior_summary(batch)
    np.testing.assert_allclose(own, feat[:, 0, 2])
    np.testing.assert_allclose(own_mean, (feat[:, 0, 1] + feat[:, 0, 2]) / 2)
    np.testing.assert_allclose(nb, feat[:, 1, 2])
    alone = {**batch, "agent_mask": np.array([[True, False, False, False]])}
    np.testing.assert_allclose(behavior_summary(alone)[2], 0.0)  # no neighbour: the training mean


def test_linear_fit_with_features_uses_them():
    """A future shifted by the target's feature at t: only the fit with features can follow it."""
    rng = np.random.default_rng(0)
    B, H, F, X = 200, 4, 3, 18
    feat = rng.normal(size=(B, 2, H, X))
    hist = np.cumsum(rng.normal(size=(B, 2, H, 2)), 2)
    fut = hist[:, 0, -1][:, None] + np.arange(1, F + 1)[None, :, None] * feat[:, 0, -1, :2][:, None]
    batch = {"hist": hist, "mask": np.ones((B, 2, H), bool), "agent_mask": np.ones((B, 2), bool), "feat": feat,
             "fut": fut, "fut_mask": np.ones((B, F), bool)}
    plain, with_feat = LinearBaseline(ridge=1e-9), LinearBaseline(ridge=1e-9, features=True)
    for lin in (plain, with_feat):
        lin.partial_fit(batch)
        lin.finish()
    np.testing.assert_allclose(with_feat.predict(batch)[:, 0], fut, atol=1e-4)
    assert np.abs(plain.predict(batch)[:, 0] - fut).mean() > 0.5


def test_baselines_on_straight_lines():
    H, F = 5, 4
    t = np.arange(-H + 1, 1, dtype=float)
    hist = np.zeros((3, 1, H, 2))
    hist[:, 0, :, 0] = t[None] * np.array([1.0, 2.0, 0.5])[:, None]
    fut = np.arange(1, F + 1)[None, :, None] * np.array([1.0, 2.0, 0.5])[:, None, None] * np.array([1.0, 0.0])
    batch = {"hist": hist, "mask": np.ones((3, 1, H), bool), "fut": fut, "fut_mask": np.ones((3, F), bool)}
    np.testing.assert_allclose(predict_cv(batch)[:, 0], fut, atol=1e-6)
    lin = LinearBaseline(ridge=1e-9)
    lin.partial_fit(batch)
    np.testing.assert_allclose(lin.finish().predict(batch)[:, 0], fut, atol=1e-4)


def reference_batch(tracks: pl.DataFrame, feats: pl.DataFrame, sample: dict, H: int, F: int, stats: dict):
    """The inputs of one sample, gathered the slow, obvious way from the tables (highway: no rotation)."""
    t = sample["frame"]
    agents = [sample["agent"]] + list(sample["neighbours"])
    sc = tracks.filter(pl.col("scene") == sample["scene"]).join(feats, on=["scene", "agent", "frame", "available"])
    me = sc.filter((pl.col("agent") == sample["agent"]) & (pl.col("frame") == t)).row(0, named=True)
    hist = np.zeros((len(agents), H, 2))
    mask = np.zeros((len(agents), H), bool)
    feat = np.zeros((len(agents), H, 18))
    cols = [c for c in feats.columns if c[:4] in ("bmi_", "bti_", "bci_")]
    for i, a in enumerate(agents):
        for h, f in enumerate(range(t - H + 1, t + 1)):
            r = sc.filter((pl.col("agent") == a) & (pl.col("frame") == f) & (pl.col("available") <= t))
            if r.height:
                mask[i, h] = True
                hist[i, h] = [r["x"][0] - me["x"], r["y"][0] - me["y"]]
                feat[i, h] = (r.select(cols).to_numpy()[0] - stats["mean"]) / stats["std"]
    fut = np.zeros((F, 2))
    fmask = np.zeros(F, bool)
    for k, f in enumerate(range(t + 1, t + F + 1)):
        r = sc.filter((pl.col("agent") == sample["agent"]) & (pl.col("frame") == f) & pl.col("observed"))
        if r.height:
            fmask[k] = True
            fut[k] = [r["x"][0] - me["x"], r["y"][0] - me["y"]]
    return hist, mask, feat, fut, fmask


@pytest.fixture(scope="module")
def ngsim_out(tmp_path_factory):
    raw = tmp_path_factory.mktemp("ngsim-raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=40.0, seed=2))
    # drop some rows so that imputed rows and gaps are exercised
    f = next(raw.iterdir())
    lines = f.read_text().split("\n")
    rng = np.random.default_rng(0)
    lines = [l for l in lines if rng.random() > 0.05]
    # and one vehicle unseen for 3 s mid-track (longer than the imputation bridges): a track with a hole
    ids = [l.split()[0] for l in lines if l.strip()]
    vid = max(set(ids), key=ids.count)
    frames = sorted(int(l.split()[1]) for l in lines if l.strip() and l.split()[0] == vid)
    mid = frames[len(frames) // 2]
    f.write_text("\n".join(l for l in lines if not (l.strip() and l.split()[0] == vid and mid <= int(l.split()[1]) < mid + 30)))
    out = tmp_path_factory.mktemp("ngsim-out")
    run_preprocess("ngsim", raw, out, workers=1, progress=False)
    return raw, out


def test_reader_matches_the_obvious_gather(ngsim_out):
    _, out = ngsim_out
    r = ShardReader(out)
    m = read_manifest(out)
    c = m.chunks[0]
    tracks = pl.read_parquet(c.path(out, "tracks"))
    feats = pl.read_parquet(c.path(out, "features"))
    samples = pl.read_parquet(c.path(out, "samples"))
    assert (~tracks["observed"]).sum() > 0
    stats = m.feature_stats
    # most tracks have one row per frame of their span (row found by arithmetic); some have holes
    # (row found in the dense table): samples of both kinds
    holed = np.flatnonzero(np.asarray(r.a["t_dense"]) >= 0)
    assert len(holed) and (np.asarray(r.a["t_dense"]) < 0).any()
    owner = np.repeat(np.arange(r.n_samples), np.diff(np.asarray(r.a["s_nb_ptr"])))  # the sample of each neighbour entry
    near_hole = np.union1d(np.flatnonzero(np.isin(np.asarray(r.a["s_uid"]), holed)),
                           owner[np.isin(np.asarray(r.a["s_nb"]), holed)])
    pick = np.concatenate([np.random.default_rng(1).choice(samples.height, 12, replace=False),
                           np.random.default_rng(2).choice(near_hole, 6, replace=False)])
    b = r.batch(pick)
    for j, i in enumerate(pick):
        hist, mask, feat, fut, fmask = reference_batch(tracks, feats, samples.row(int(i), named=True),
                                                       r.protocol.history, r.protocol.future, stats)
        n = len(hist)
        np.testing.assert_array_equal(b["mask"][j, :n], mask)
        assert not b["mask"][j, n:].any() and not b["agent_mask"][j, n:].any() and b["agent_mask"][j, :n].all()
        np.testing.assert_allclose(b["hist"][j, :n], hist, atol=1e-4)
        np.testing.assert_allclose(b["feat"][j, :n], feat, rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(b["fut_mask"][j], fmask)
        np.testing.assert_allclose(b["fut"][j], fut, atol=1e-4)


def test_perturbing_every_observation_after_t_changes_no_input(ngsim_out, tmp_path):
    raw, out = ngsim_out
    r = ShardReader(out)
    samples = pl.read_parquet(next((out / "samples").glob("*.parquet")))
    t = int(samples["frame"].median())
    raw2 = tmp_path / "raw"
    shutil.copytree(raw, raw2)
    f = next(raw2.iterdir())
    rng = np.random.default_rng(5)
    lines = []
    for line in f.read_text().split("\n"):
        v = line.split()
        if int(v[1]) // 2 > t:  # Frame_ID at 10 Hz -> canonical frame at 5 Hz
            v[4] = f"{float(v[4]) + rng.normal(0, 3):.3f}"
            v[5] = f"{float(v[5]) + rng.normal(0, 10):.3f}"
        lines.append("  ".join(v))
    f.write_text("\n".join(lines))
    out2 = tmp_path / "out"
    run_preprocess("ngsim", raw2, out2, workers=1, progress=False)
    # the standardisation statistics sum over the whole training split (later frames too): they
    # are dataset constants, not inputs of one sample; use the same ones for both
    r2 = ShardReader(out2, feature_stats=r.manifest.feature_stats)
    s2 = pl.read_parquet(next((out2 / "samples").glob("*.parquet")))
    at_t = samples.with_row_index("i").filter(pl.col("frame") == t)
    at_t2 = s2.with_row_index("i").filter(pl.col("frame") == t)
    assert at_t.drop("i", "n_future").equals(at_t2.drop("i", "n_future")) and at_t.height > 0
    b1, b2 = r.batch(at_t["i"].to_numpy()), r2.batch(at_t2["i"].to_numpy())
    for k in ("hist", "disp", "rel", "feat", "mask", "agent_mask"):
        np.testing.assert_array_equal(b1[k], b2[k], err_msg=k)
    assert not np.array_equal(b1["fut"], b2["fut"])  # the futures did change


def test_test_order_is_deterministic_and_nothing_dropped(ngsim_out):
    _, out = ngsim_out
    r = ShardReader(out)
    idx = r.indices("test")
    seen = np.concatenate([b["index"] for b in r.batches(idx, 7)])
    np.testing.assert_array_equal(seen, idx)
    res = score(r, idx, {"cv": predict_cv}, batch_size=7)
    assert res["cv"]["n_samples"] == len(idx)


def test_predictors_never_see_the_future(ngsim_out):
    _, out = ngsim_out

    def spy(batch):
        assert "fut" not in batch and "fut_mask" not in batch
        return predict_cv(batch)

    score(ShardReader(out), ShardReader(out).indices("test"), {"spy": spy})


@pytest.mark.slow
def test_evaluate_writes_reports(ngsim_out):
    _, out = ngsim_out
    res = run_evaluate(out, progress=False).metrics
    assert res["split"] == "test" and len(res["baseline_cv"]["rmse"]) == 5
    for k in ("baseline_cv", "baseline_linear", "baseline_linear_features"):
        assert {"rmse", "minADE", "minFDE", "MR", "n_samples", "minADE_k1", "minFDE_k1", "MR_k1"} <= set(res[k])
        assert not any(n.endswith("_k6") for n in res[k])  # one trajectory: K = 1 keys only
        assert res[k]["minFDE_k1"] == res[k]["minFDE"] and res[k]["k"] == 1
        assert all(np.isfinite(res[k]["rmse"]))
    folder = out / "eval" / "baselines-test"
    assert (folder / "metrics.json").exists() and (folder / "horizon.png").stat().st_size > 1000
    md = (folder / "metrics.md").read_text()
    assert "| baseline_linear |" in md and "| baseline_linear_features |" in md
    assert json.loads((folder / "metrics.json").read_text())["baseline_linear_features"]["n_samples"] > 0


@pytest.mark.slow
def test_constant_velocity_on_real_argoverse_is_plausible(argo_out_copy):
    argo_out = argo_out_copy  # evaluate writes eval/ into the folder
    res = run_evaluate(argo_out, split="val", progress=False).metrics
    cv, lin = res["baseline_cv"], res["baseline_linear"]
    n_val = ShardReader(argo_out).manifest.split_counts()["val"]  # from the real folder
    assert cv["n_samples"] == n_val and cv["n_scored"] == n_val
    # the paper lists CV at minADE 3.55 / minFDE 7.89 / MR 75% on the full test set
    assert 2.5 < cv["minADE"] < 6.0 and 5.5 < cv["minFDE"] < 12.0 and 0.6 < cv["MR"] < 0.95
    assert lin["minFDE"] < cv["minFDE"]


@pytest.mark.slow
def test_bad_inputs_are_one_line_errors(ngsim_out, tmp_path, argo_out):
    _, out = ngsim_out
    with pytest.raises(ValueError, match="no complete manifest"):
        ShardReader(tmp_path)
    with pytest.raises(ValueError, match="no test samples"):
        run_evaluate(argo_out, split="test", progress=False)
    # a feature shard from other options than the sample index
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    m = read_manifest(copy)
    other = tmp_path / "other"
    run_preprocess("ngsim", ngsim_out[0], other, PreprocessConfig(features=FeaturesConfig(radius_m=10.0)),
                   workers=1, progress=False)
    mo = read_manifest(other)
    shutil.copy(mo.chunks[0].path(other, "features"), m.chunks[0].path(copy, "features"))
    shutil.rmtree(copy / "reader", ignore_errors=True)
    with pytest.raises(ValueError, match="not the one the manifest lists"):
        ShardReader(copy)
    m.chunks[0].path(copy, "samples").unlink()
    with pytest.raises(ValueError, match="missing"):
        ShardReader(copy)


@pytest.mark.slow
@pytest.mark.parametrize("k", [1, 5])
def test_argoverse_frame_heads_from_t_minus_k_to_t(argo_out, k):
    reader = ShardReader(argo_out, heading_steps=k)
    idx = reader.indices("val")[:40]
    b = reader.batch(idx)
    samples = reader.chunk_tables("samples")
    tracks = reader.chunk_tables("tracks", ["scene", "agent", "frame", "x", "y"])
    for j, i in enumerate(idx):
        s = samples[int(i)]
        tr = tracks.filter((pl.col("scene") == s["scene"][0]) & (pl.col("agent") == s["agent"][0])).sort("frame")
        xy = tr.filter(pl.col("frame").is_in([19 - k, 19])).select("x", "y").to_numpy()
        d = xy[1] - xy[0]
        if np.linalg.norm(d) > 1e-3:
            np.testing.assert_allclose(b["rotation"][j][:, 0], d / np.linalg.norm(d), atol=1e-9)
            # in the local frame the target's step t - k lies straight behind it, on the -x axis
            assert abs(b["hist"][j, 0, -1 - k, 1]) < 1e-4 and b["hist"][j, 0, -1 - k, 0] < 0


def _oracle_two_modes(reader: ShardReader):
    """A 2-mode predictor: constant velocity at p = 0.8 and, at p = 0.2, the true future (read from the
    reader by index, a test-only cheat), put first so that mode index 0 is the least probable."""
    def predict(batch):
        cv = predict_cv({**batch, "future_steps": reader.protocol.future})[:, 0]
        truth = reader.batch(batch["index"])["fut"]
        prob = np.tile([0.2, 0.8], (len(cv), 1))
        return np.stack([truth, cv], 1), prob

    return predict


def test_k_mode_model_is_compared_like_with_like(ngsim_out):
    """The edge over linear is the most probable mode's (here constant velocity's, exactly); the edge
    over the 2 nearest futures is best of 2 against best of 2, named _k2; the baselines keep K = 1."""
    _, out = ngsim_out
    reader = ShardReader(out)
    m = run_evaluate(out, {"two": _oracle_two_modes(reader)}, split="test", name="two", knn_modes=2,
                     progress=False).metrics
    cv, lin, knn = m["baseline_cv"], m["baseline_linear"], m["baseline_knn"]
    assert m["k"] == 2 and knn["k"] == 2 and cv["k"] == 1
    assert m["minFDE"] == pytest.approx(cv["minFDE"]) and m["rmse"] == pytest.approx(cv["rmse"])
    assert m["minFDE_k2"] == 0.0 and m["top1_hit_k2"] < 1  # the exact mode is the best one, and not the most probable
    assert m["vs_linear_minFDE"]["mean"] == pytest.approx(lin["minFDE"] - cv["minFDE"])
    edge = m["vs_knn_minFDE_k2"]
    assert edge["mean"] == pytest.approx(knn["minFDE_k2"]) and edge["ci95"][0] > 0
    assert not any(k.startswith("vs_knn") for k in lin) and "minFDE_k2" not in lin and "minFDE_k6" not in knn
    md = (out / "eval" / "two" / "metrics.md").read_text()
    assert "| baseline_knn |" in md and "nearest futures minus model minFDE, best of 2 each" in md
    assert "top-1 hit K=6 (%)" in md and "ECE K=6" in md and m["probabilities"] == "given"
    # the oracle's 0.2 / 0.8 are not calibrated (the 0.2 guess is always the best one): ECE 0.8
    assert m["ece_k2"] == pytest.approx(0.8) and 0 <= m["baseline_knn"]["ece_k2"] <= 1
    # read for brier-minFDE: the report says so, and two guesses map to themselves
    b = run_evaluate(out, {"two": _oracle_two_modes(reader)}, split="test", name="two-brier", knn_modes=2,
                     progress=False, probabilities="brier").metrics
    assert b["probabilities"] == "brier" and b["brier_minFDE_k2"] == pytest.approx(m["brier_minFDE_k2"])
    assert "--probabilities brier" in (out / "eval" / "two-brier" / "metrics.md").read_text()
    # asked for alone: the 6 nearest futures
    alone = run_evaluate(out, split="test", name="knn", baselines=("knn",), progress=False).metrics
    assert alone["baseline_knn"]["k"] == 6 and set(alone) >= {"baseline_knn"} and "baseline_cv" not in alone


def test_weighted_mean_single_guess_is_reported_by_name(ngsim_out):
    """The oracle's weighted mean is 0.2 truth + 0.8 constant velocity, 0.8 times constant velocity's
    error at every step: its minFDE is 0.8 of constant velocity's, exactly, under the K = 1 keys;
    metrics.json and metrics.md name the single guess; the best-of-2 keys are the modes' either way."""
    from mftraj.config import EvaluateConfig
    from mftraj.flows.run import eval_name

    _, out = ngsim_out
    reader = ShardReader(out)
    kw = dict(split="test", knn_modes=2, progress=False, baselines=("cv",))
    top = run_evaluate(out, {"two": _oracle_two_modes(reader)}, name="two-top", **kw).metrics
    mean = run_evaluate(out, {"two": _oracle_two_modes(reader)}, name="two-mean", single_guess="weighted-mean",
                        **kw).metrics
    cv = mean["baseline_cv"]
    assert mean["minFDE"] == pytest.approx(0.8 * cv["minFDE"]) and mean["minFDE_k1"] == mean["minFDE"]
    assert mean["rmse"] == pytest.approx([0.8 * r for r in cv["rmse"]])
    assert top["minFDE"] == pytest.approx(cv["minFDE"])  # the most probable mode is constant velocity
    assert mean["single_guess"] == "weighted-mean" and top["single_guess"] == "most-probable"
    assert mean["baseline_knn"]["single_guess"] == "weighted-mean" and "single_guess" not in cv
    for k in ("minFDE_k2", "MR_k2", "brier_minFDE_k2", "top1_hit_k2", "ece_k2"):
        assert mean[k] == top[k]
    assert "single guess weighted-mean" in (out / "eval" / "two-mean" / "metrics.md").read_text()
    assert "the most probable trajectory of each" in (out / "eval" / "two-top" / "metrics.md").read_text()
    saved = json.loads((out / "eval" / "two-mean" / "metrics.json").read_text())
    assert saved["single_guess"] == "weighted-mean" and saved["minFDE"] == pytest.approx(mean["minFDE"])
    # the two readings of one run never share a report folder; the option is checked
    assert eval_name("r", "best", "test") == "r-best-test"
    assert eval_name("r", "best", "test", single_guess="weighted-mean") == "r-best-test-weighted-mean"
    assert eval_name("r", "best", "val", single_guess="anchor", probabilities="brier") == "r-best-val-brier-anchor"
    assert EvaluateConfig(single_guess="weighted-mean").single_guess == "weighted-mean"
    with pytest.raises(ValueError, match="single_guess"):
        EvaluateConfig(single_guess="median")


def test_predictions_are_streamed_in_probability_order(ngsim_out, tmp_path):
    """write_predictions: one row group per batch, the file only when complete (none after a failure),
    mode 0 the most probable, the same table as the in-memory one."""
    import pyarrow.parquet as pq
    from mftraj.flows.predict import iter_predictions, write_predictions

    _, out = ngsim_out
    reader = ShardReader(out)

    def predict(batch):  # three modes, the least probable first
        cv = predict_cv({**batch, "future_steps": reader.protocol.future})
        pred = np.concatenate([cv + 1.0, cv + 2.0, cv], 1)
        return pred, np.tile([0.1, 0.3, 0.6], (len(cv), 1))

    path = tmp_path / "p.parquet"
    res = write_predictions(reader, predict, path, batch_size=64)
    F = reader.protocol.future
    assert pq.ParquetFile(path).metadata.num_row_groups == -(-reader.n_samples // 64)
    assert (res.rows, res.targets, res.modes, res.steps) == (reader.n_samples * 3 * F, reader.n_samples, 3, F)
    table = pl.read_parquet(path)
    assert table.equals(pl.concat(list(iter_predictions(reader, predict, 64))))
    probs = table.group_by("mode").agg(pl.col("probability").first()).sort("mode")["probability"].to_list()
    assert probs == pytest.approx([0.6, 0.3, 0.1])
    b = reader.batch(np.arange(2))
    cv = predict_cv({**b, "future_steps": F})[:, 0].astype(np.float64)
    scene = b["origin"][:, None] + np.einsum("bfj,bij->bfi", cv, b["rotation"])
    first = table.filter(pl.col("mode") == 0).head(2 * F).select("x", "y").to_numpy()
    np.testing.assert_allclose(first, scene.reshape(-1, 2), atol=1e-4)

    calls = []

    def failing(batch):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("planted")
        return predict(batch)

    broken = tmp_path / "broken.parquet"
    with pytest.raises(RuntimeError, match="planted"):
        write_predictions(reader, failing, broken, batch_size=64)
    assert list(tmp_path.iterdir()) == [path]


def test_plots_draw_the_most_probable_mode(ngsim_out):
    from mftraj.model.plot import _predict

    _, out = ngsim_out
    reader = ShardReader(out)
    idx = reader.indices("test")[:20]
    r = _predict(reader, idx, _oracle_two_modes(reader), others=True)
    b = reader.batch(idx)
    np.testing.assert_allclose(r["model"], predict_cv({**b, "future_steps": reader.protocol.future})[:, 0])
    np.testing.assert_allclose(r["others"][:, 0], b["fut"])
