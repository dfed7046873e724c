"""The features stage: causality (nothing after t reaches a feature visible at t), imputed rows, real data."""

import dataclasses

import numpy as np
import polars as pl
import pytest
from mftraj.config import FeaturesConfig, ImputeConfig, ParseConfig
from mftraj.pipeline.adapters import get_adapter
from mftraj.pipeline.features import FEATURE_COLUMNS, compute_centralities, compute_features
from mftraj.pipeline.impute import compute_imputed
from mftraj.pipeline.synth import PRESETS, run_synth


@pytest.fixture(scope="module")
def ngsim_tracks(tmp_path_factory) -> pl.DataFrame:
    raw = tmp_path_factory.mktemp("ngsim")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=11))
    ad = get_adapter("ngsim")
    cfg = ParseConfig(dataset="ngsim")
    (ref,) = ad.list_scenes(raw, cfg)
    df, _ = ad.read_scene(raw, ref, cfg)
    # drop a few observed rows at random so that imputation and segments are exercised
    rng = np.random.default_rng(0)
    keep = rng.random(df.height) > 0.08
    return df.filter(pl.Series(keep))


@pytest.mark.parametrize("weighting", ["distance", "inverse", "binary"])
def test_perturbing_the_future_changes_no_visible_feature(ngsim_tracks, weighting):
    cfg = FeaturesConfig(weighting=weighting, degree="paper")
    imp = ImputeConfig(max_gap_s=1.0)
    base = compute_imputed(ngsim_tracks, imp, 5.0)
    feats = compute_features(base, cfg)
    frames = ngsim_tracks["frame"]
    rng = np.random.default_rng(1)
    for t in np.quantile(frames.to_numpy(), [0.3, 0.6]).astype(int):
        moved = ngsim_tracks.with_columns(
            x=pl.when(pl.col("frame") > t).then(pl.col("x") + pl.Series(rng.normal(0, 5, ngsim_tracks.height))).otherwise(pl.col("x")),
            y=pl.when(pl.col("frame") > t).then(pl.col("y") + pl.Series(rng.normal(0, 2, ngsim_tracks.height))).otherwise(pl.col("y")),
        )
        feats2 = compute_features(compute_imputed(moved, imp, 5.0), cfg)
        vis, vis2 = feats.filter(pl.col("available") <= t), feats2.filter(pl.col("available") <= t)
        assert vis.height > 100 and vis.equals(vis2)  # bit-identical
        later = feats.filter(pl.col("frame") > t).select(FEATURE_COLUMNS)
        assert not later.equals(feats2.filter(pl.col("frame") > t).select(FEATURE_COLUMNS))


def test_imputed_agents_are_not_graph_nodes_and_are_interpolated(ngsim_tracks):
    tracks = compute_imputed(ngsim_tracks, ImputeConfig(max_gap_s=1.0), 5.0)
    assert (~tracks["observed"]).sum() > 0
    cfg = FeaturesConfig()
    feats = compute_features(tracks, cfg)
    assert feats.height == tracks.height
    assert feats.select("scene", "agent", "frame", "available").equals(tracks.select("scene", "agent", "frame", "available"))
    # observed rows: the magnitude equals the centrality of the graph of observed agents only
    obs = tracks.filter(pl.col("observed")).sort(["scene", "frame", "agent"])
    cent = compute_centralities(obs, cfg)
    got = obs.select("scene", "agent", "frame").join(feats, on=["scene", "agent", "frame"], how="left")
    np.testing.assert_allclose(got.select(FEATURE_COLUMNS[:6]).to_numpy(), np.abs(cent), rtol=1e-6)
    # an imputed row lies between its anchors
    row = tracks.with_row_index().filter(~pl.col("observed")).row(0, named=True)
    i = row["index"]
    a = tracks[:i].filter(pl.col("observed") & (pl.col("agent") == row["agent"]))["frame"][-1]
    b = row["available"]
    fa, fb, fi = (feats.filter((pl.col("agent") == row["agent"]) & (pl.col("frame") == f))["bmi_closeness"][0]
                  for f in (a, b, row["frame"]))
    assert min(fa, fb) - 1e-6 <= fi <= max(fa, fb) + 1e-6


@pytest.mark.slow
def test_real_argoverse_scenarios_have_finite_features(argo_out):
    """All 1,200 real scenarios: the default features (from the preprocessed folder) are finite and
    non-negative on every row a sample can read (``available <= 19``) and null on the others; so
    are the paper-literal variants at the largest radius, on every row of the first 300."""
    tracks = pl.concat([pl.read_parquet(p) for p in sorted((argo_out / "tracks").glob("*.parquet"))])
    from conftest import ARGO_REAL

    assert tracks["scene"].n_unique() == len(list(ARGO_REAL.glob("*.csv")))
    default = pl.concat([pl.read_parquet(p) for p in sorted((argo_out / "features").glob("*.parquet"))])
    assert default.height == tracks.height
    later = default.filter(pl.col("available") > 19).select(FEATURE_COLUMNS)
    assert later.height > 0 and later.null_count().sum_horizontal().item() == later.height * len(FEATURE_COLUMNS)
    default = default.filter(pl.col("available") <= 19)
    some = tracks.filter(pl.col("scene").is_in(tracks["scene"].unique(maintain_order=True)[:300].implode()))
    variants = compute_features(some, FeaturesConfig(weighting="inverse", closeness="paper", eigenvector="paper",
                                                     power="paper", degree="paper", radius_m=100.0))
    assert variants.height == some.height
    for feats in (default, variants):
        values = feats.select(FEATURE_COLUMNS).to_numpy()
        assert np.isfinite(values).all() and (values >= 0).all()
        assert values[:, 0].max() > 0  # somebody has a neighbour


@pytest.fixture(scope="module")
def argoverse_tracks(tmp_path_factory) -> pl.DataFrame:
    """Generated Argoverse 1 scenarios with 15 % of the rows dropped, imputed: gaps that cross t (step 19)."""
    raw = tmp_path_factory.mktemp("av1")
    run_synth("argoverse1", raw, dataclasses.replace(PRESETS["small"], n_scenarios=6, seed=3))
    ad, cfg = get_adapter("argoverse1"), ParseConfig(dataset="argoverse1")
    df = pl.concat([ad.read_scene(raw, ref, cfg)[0] for ref in ad.list_scenes(raw, cfg)])
    keep = np.random.default_rng(2).random(df.height) > 0.15
    return compute_imputed(df.filter(pl.Series(keep)), ImputeConfig(max_gap_s=1.0), 10.0)


def test_history_rows_are_those_of_all_frames_and_the_rest_null(argoverse_tracks):
    """``until`` (Argoverse's prediction time): the rows a sample at t can read are bit for bit those
    of the whole table, every other row is null, imputed rows whose next observation is after t included."""
    t, cfg = 19, FeaturesConfig()
    full = compute_features(argoverse_tracks, cfg)
    hist = compute_features(argoverse_tracks, cfg, until=t)
    assert hist.select("scene", "agent", "frame", "available").equals(full.select("scene", "agent", "frame", "available"))
    readable = pl.col("available") <= t
    assert hist.filter(readable).equals(full.filter(readable))  # bit-identical
    later = hist.filter(~readable)
    assert later.height > 0 and all(later[c].null_count() == later.height for c in FEATURE_COLUMNS)
    assert hist.filter(readable).select(FEATURE_COLUMNS).null_count().sum_horizontal().item() == 0
    crossing = argoverse_tracks.filter(~pl.col("observed") & (pl.col("frame") <= t) & (pl.col("available") > t))
    assert crossing.height > 0  # the case the rule exists for: known only from a later observation
    assert full.filter(pl.col("frame") > t).select(FEATURE_COLUMNS).null_count().sum_horizontal().item() == 0


def test_sort_order_is_lexsorts_permutation():
    # the features' node order and Argoverse 2's row order: one integer argsort standing in for np.lexsort
    from mftraj.pipeline.schema import sort_order

    rng = np.random.default_rng(5)
    for n, hi in [(0, 3), (1, 3), (500, 3), (2000, 40), (3000, 10**6)]:
        keys = [rng.integers(-hi, hi, n), rng.integers(0, hi, n), rng.integers(-5, 5, n)]  # ties included
        assert np.array_equal(sort_order(*keys), np.lexsort(keys[::-1]))
    big = [rng.integers(0, 2**40, 100), rng.integers(0, 2**40, 100)]  # a combined key past int64: lexsort itself
    assert np.array_equal(sort_order(*big), np.lexsort(big[::-1]))
