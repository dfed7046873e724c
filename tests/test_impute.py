"""Linear imputation: exact on straight lines, splits long gaps, and never leaks the future."""

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mftraj.config import ImputeConfig
from mftraj.pipeline.impute import compute_imputed, max_gap_frames
from mftraj.pipeline.schema import conform, validate_tracks

RATE = 5.0


def table(agent_frames: dict[int, list[int]], xy=lambda a, f: (3.0 * f + a, -0.5 * f), scene="s") -> pl.DataFrame:
    rows = [
        {"dataset": "ngsim", "scene": scene, "agent": a, "frame": f, "t": f / RATE, "x": xy(a, f)[0],
         "y": xy(a, f)[1], "agent_type": "car", "role": "other", "lane": 2, "length": 4.5, "width": 1.8}
        for a, frames in agent_frames.items() for f in frames
    ]
    return conform(pl.DataFrame(rows))


def test_limit_in_frames():
    assert max_gap_frames(ImputeConfig(max_gap_s=1.0), 5.0) == 5
    assert max_gap_frames(ImputeConfig(max_gap_s=1.0), 10.0) == 10
    assert max_gap_frames(ImputeConfig(max_gap_s=0.0), 10.0) == 0


def test_straight_line_is_exact_and_marked():
    df = table({1: [0, 1, 4, 5], 2: [2, 3]})
    out = validate_tracks(compute_imputed(df, ImputeConfig(max_gap_s=1.0), RATE))
    a1 = out.filter(pl.col("agent") == 1)
    assert a1["frame"].to_list() == [0, 1, 2, 3, 4, 5]
    assert a1["observed"].to_list() == [True, True, False, False, True, True]
    assert a1["available"].to_list() == [0, 1, 4, 4, 4, 5]  # imputed rows wait for frame 4
    np.testing.assert_allclose(a1["x"].to_numpy(), 3.0 * np.arange(6) + 1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a1["y"].to_numpy(), -0.5 * np.arange(6), rtol=0, atol=1e-12)
    assert a1["t"].to_list() == [f / RATE for f in range(6)]
    assert a1["lane"].to_list() == [2] * 6 and a1["segment"].to_list() == [0] * 6
    assert out.filter(pl.col("agent") == 2)["observed"].all()


def test_long_gap_splits_instead_of_bridging():
    # a 6-frame gap (1.2 s at 5 Hz) is over the 1 s limit; a 2-frame gap is bridged
    df = table({7: [0, 1, 8, 9, 12]})
    out = compute_imputed(df, ImputeConfig(max_gap_s=1.0), RATE)
    assert out["frame"].to_list() == [0, 1, 8, 9, 10, 11, 12]
    assert out["segment"].to_list() == [0, 0, 1, 1, 1, 1, 1]
    assert out["observed"].to_list() == [True, True, True, True, False, False, True]


def test_no_gaps_is_identity():
    df = table({1: list(range(10)), 2: list(range(3, 8))})
    assert compute_imputed(df, ImputeConfig(), RATE).equals(df)


tracks = st.dictionaries(
    st.integers(0, 5),
    st.lists(st.integers(0, 40), min_size=1, max_size=30, unique=True).map(sorted),
    min_size=1, max_size=4,
)


@pytest.mark.slow
@settings(max_examples=150, deadline=None)
@given(tracks=tracks, max_gap_s=st.sampled_from([0.0, 0.4, 1.0, 3.0]), seed=st.integers(0, 1000))
def test_causal_rule_imputing_the_past_only_gives_the_same_visible_rows(tracks, max_gap_s, seed):
    """The rows a sample at frame t may use (available <= t) never depend on data after t."""
    rng = np.random.default_rng(seed)
    noise = {(a, f): rng.normal(size=2) * 10 for a, fs in tracks.items() for f in fs}
    df = table(tracks, xy=lambda a, f: tuple(noise[(a, f)]))
    cfg = ImputeConfig(max_gap_s=max_gap_s)
    full = compute_imputed(df, cfg, RATE)
    for t in range(0, 42, 3):
        visible = full.filter(pl.col("available") <= t)
        past_only = compute_imputed(df.filter(pl.col("frame") <= t), cfg, RATE)
        assert visible.equals(past_only), f"t={t}"
