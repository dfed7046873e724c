"""The missing-frame protocol: exactly K drops per agent and window, exact refill of straight lines,
nothing after t, determinism, caching, and derived sets that train and evaluate like any other."""

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mftraj.config import MissingConfig, ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig
from mftraj.pipeline.missing import drop_and_refill, window_rows
from mftraj.pipeline.stages.make_missing import _window_block, find_out_dir, run_make_missing
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth


def _tracks(present: np.ndarray, rng: np.random.Generator, straight: bool = False) -> pl.DataFrame:
    """Agents x frames presence matrix -> observed rows of one scene (positions random or on lines)."""
    rows = []
    for a in range(present.shape[0]):
        p0, v = rng.normal(0, 20, 2), rng.normal(0, 3, 2)
        for f in np.flatnonzero(present[a]):
            xy = p0 + v * f if straight else rng.normal(0, 30, 2)
            rows.append({"scene": "s", "agent": a, "frame": int(f), "x": float(xy[0]), "y": float(xy[1]),
                         "segment": 0, "observed": True})
    return pl.DataFrame(rows, schema={"scene": pl.String, "agent": pl.Int64, "frame": pl.Int64, "x": pl.Float64,
                                      "y": pl.Float64, "segment": pl.Int32, "observed": pl.Boolean})


@st.composite
def scenes(draw):
    n_agents, n_frames = draw(st.integers(1, 6)), draw(st.integers(4, 30))
    history = draw(st.integers(2, min(n_frames, 12)))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    present = rng.random((n_agents, n_frames)) < draw(st.floats(0.3, 1.0))
    ts = sorted(set(draw(st.lists(st.integers(history - 1, n_frames - 1), min_size=1, max_size=5))))
    return present, history, ts, rng, seed


def _windows(present, ts, rng):
    # a window exists where a sample is: at least one target (the first present agent) per t
    rows = [{"scene": "s", "t": t, "agent": a} for t in ts for i, a in enumerate(np.flatnonzero(present[:, t]))
            if i == 0 or rng.random() < 0.6]
    return pl.DataFrame(rows, schema={"scene": pl.String, "t": pl.Int64, "agent": pl.Int64})


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(scenes(), st.integers(0, 11), st.sampled_from(["random", "burst"]))
def test_exactly_k_dropped_per_agent_and_window(scene, k, pattern):
    present, history, ts, rng, seed = scene
    k = min(k, history - 1)
    tracks, windows = _tracks(present, rng), _windows(present, ts, rng)
    rows = window_rows(tracks, windows, history)
    filled = drop_and_refill(rows, MissingConfig(drop=k, pattern=pattern, seed=seed))
    targets = {(r["t"], r["agent"]) for r in windows.iter_rows(named=True)}
    for t in sorted({t for t, _ in targets}):
        for a in range(present.shape[0]):
            obs = [f for f in range(t - history + 1, t + 1) if present[a, f]]
            if not obs:
                continue
            is_target = (t, a) in targets
            eligible = [f for f in obs if not (is_target and f == t)]
            got = filled.filter((pl.col("t") == t) & (pl.col("agent") == a))
            kept = sorted(got.filter(pl.col("kept"))["frame"].to_list())
            assert len(obs) - len(kept) == min(k, len(eligible))
            assert set(kept) <= set(obs)
            if is_target:
                assert t in kept  # the reference position is never dropped
            if kept:  # the refill covers the span of the original observations in the window, no more
                assert got["frame"].to_list() == list(range(obs[0], obs[-1] + 1))
            else:
                assert got.height == 0
            dropped = [f for f in eligible if f not in kept]
            if pattern == "burst" and dropped:
                i = eligible.index(dropped[0])
                assert dropped == eligible[i : i + len(dropped)]


@settings(max_examples=150, deadline=None)
@given(scenes(), st.integers(0, 11), st.sampled_from(["random", "burst"]))
def test_refill_is_exact_on_straight_lines(scene, k, pattern):
    present, history, ts, rng, seed = scene
    k = min(k, history - 1)
    # the same lines (same generator state), observed at some frames and at all of them
    tracks = _tracks(present, np.random.default_rng(seed), straight=True)
    truth = _tracks(np.ones_like(present), np.random.default_rng(seed), straight=True)
    filled = drop_and_refill(window_rows(tracks, _windows(present, ts, rng), history), MissingConfig(drop=k, pattern=pattern, seed=seed))
    both = filled.join(truth.select("agent", "frame", tx="x", ty="y"), on=["agent", "frame"])
    assert both.height == filled.height
    # two remaining steps fix the line; a single one is held (the documented rule)
    n_kept = pl.col("kept").sum().over("t", "agent")
    held = both.filter(n_kept == 1)
    for (_, _), g in held.group_by("t", "agent"):
        assert (g["x"] == g.filter(pl.col("kept"))["x"][0]).all()
    both = both.filter(n_kept >= 2)
    np.testing.assert_allclose(both["x"], both["tx"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(both["y"], both["ty"], rtol=0, atol=1e-9)


def test_choice_is_seeded_and_independent_of_the_other_windows():
    rng = np.random.default_rng(0)
    present = np.ones((4, 40), bool)
    tracks = _tracks(present, rng)
    all_w = pl.DataFrame({"scene": ["s"] * 4, "t": [15, 20, 25, 30], "agent": [0, 1, 2, 3]})
    cfg = MissingConfig(drop=5, seed=3)
    whole = drop_and_refill(window_rows(tracks, all_w, 10), cfg)
    one = drop_and_refill(window_rows(tracks, all_w[2:3], 10), cfg)
    assert whole.filter(pl.col("t") == 25).equals(one)
    other = drop_and_refill(window_rows(tracks, all_w, 10), MissingConfig(drop=5, seed=4))
    assert not whole["kept"].equals(other["kept"])


# ---- derived sets on real Argoverse scenarios and a generated highway recording --------------------


@pytest.fixture(scope="module")
def highway(tmp_path_factory):
    raw = tmp_path_factory.mktemp("raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=40.0, seed=9))
    out = tmp_path_factory.mktemp("out")
    run_preprocess("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1, progress=False)
    return out


def _base(out):
    from mftraj.pipeline.stages.manifest import read_manifest

    m = read_manifest(out)
    c = m.chunks[0]
    return pl.read_parquet(c.path(out, "tracks")), pl.read_parquet(c.path(out, "samples")), m


@pytest.mark.parametrize("which", [pytest.param("argo", marks=pytest.mark.slow), "highway"])
def test_nothing_after_t_is_used(which, request, highway):
    # the real folder only for the (slow) argo case: the highway case must not preprocess it
    out = request.getfixturevalue("argo_out") if which == "argo" else highway
    tracks, samples, m = _base(out)
    pcfg = m.preprocess_config
    history = 20 if which == "argo" else 16
    t0 = 19 if which == "argo" else int(samples["frame"].median())
    samples = samples.filter(pl.col("frame") <= t0)
    if which == "argo":
        samples = samples.filter(pl.col("scene").is_in(samples["scene"].unique().sort()[:40].implode()))
    cfg = MissingConfig(drop=5, seed=1)
    a, _ = _window_block(tracks, samples, cfg, pcfg, history, m.rate_hz)
    later = pl.col("frame") > t0
    shaken = tracks.with_columns(x=pl.when(later).then(pl.col("x") + 7.0).otherwise(pl.col("x")),
                                 y=pl.when(later).then(-pl.col("y")).otherwise(pl.col("y")))
    b, _ = _window_block(shaken, samples, cfg, pcfg, history, m.rate_hz)
    # a derived set stores only what is fed (its windows' history); the futures stay in the base set
    t = a["scene"].str.split("@").list.last().cast(pl.Int64)
    assert a.height > 1000 and a.equals(b) and (a["available"] == t).all() and (a["frame"] <= t).all()


@pytest.mark.slow
def test_derived_argoverse_set(argo_out_copy):
    argo_out = argo_out_copy  # the derived set is written inside the folder
    cfg = MissingConfig(drop=8, seed=2, splits=("val",))
    res = run_make_missing(argo_out, cfg, progress=False)
    folder = res.folder
    assert folder == argo_out / "missing-drop8-random-seed2-val" and res.computed == len(res.manifest.chunks)
    tracks = pl.concat([pl.read_parquet(p) for p in sorted((folder / "tracks").glob("*.parquet"))])
    samples = pl.concat([pl.read_parquet(p) for p in sorted((folder / "samples").glob("*.parquet"))])
    from mftraj.pipeline.stages.manifest import read_manifest

    n_val = read_manifest(argo_out).split_counts()["val"]  # the base set's, from the real folder
    assert samples.height == n_val > 0 and set(samples["split"]) == {"val"}
    # the AGENT is observed at all 20 steps of each scenario: exactly 12 remain, t among them
    agent_hist = tracks.join(samples.select("scene", "agent"), on=["scene", "agent"]).filter(pl.col("frame") <= 19)
    per = agent_hist.group_by("scene").agg(n=pl.col("observed").sum(), last=pl.col("observed").last(), rows=pl.len())
    assert (per["n"] == 12).all() and per["last"].all() and (per["rows"] == 20).all()
    blobs = {p.name: p.read_bytes() for p in folder.rglob("*.*") if p.suffix in (".parquet", ".npy")}
    assert any(n.endswith(".npy") for n in blobs)
    again = run_make_missing(argo_out, cfg, progress=False)
    assert again.computed == 0  # cached
    shutil.rmtree(folder)
    run_make_missing(argo_out, cfg, progress=False)
    assert {p.name: p.read_bytes() for p in folder.rglob("*.*") if p.suffix in (".parquet", ".npy")} == blobs  # same seed, same bytes
    from mftraj.model.evaluate import run_evaluate

    r = run_evaluate(folder, baselines=("cv",), split="val", progress=False).metrics
    assert r["baseline_cv"]["n_samples"] == n_val


@pytest.mark.slow
def test_drop_too_large_is_a_clear_error(argo_out):
    with pytest.raises(ValueError, match="must be below the window length H = 20"):
        run_make_missing(argo_out, MissingConfig(drop=20), progress=False)


@pytest.mark.slow
def test_highway_windows_and_training(highway):
    from mftraj.model.train import run_train

    res = run_make_missing(highway, MissingConfig(drop=3, pattern="burst"), progress=False)
    folder = res.folder
    tracks = pl.concat([pl.read_parquet(p) for p in sorted((folder / "tracks").glob("*.parquet"))])
    samples = pl.concat([pl.read_parquet(p) for p in sorted((folder / "samples").glob("*.parquet"))])
    base = _base(highway)[1]
    assert samples.height == base.height  # every sample kept, each in its own window
    t = samples["scene"].str.split("@").list.last().cast(pl.Int64)
    assert (t == samples["frame"]).all()
    # the target's observed steps in its window: its base observed steps minus 3 (or all but t)
    base_tr = _base(highway)[0].filter(pl.col("observed"))
    win = tracks.join(samples.select("scene", "agent", tp="frame"), on=["scene", "agent"]).filter(pl.col("frame") <= pl.col("tp"))
    got = win.group_by("scene", "agent").agg(n=pl.col("observed").sum())
    orig = (samples.select("scene", "agent", t="frame").with_columns(base=pl.col("scene").str.split("@").list.first())
            .join(base_tr.select(base="scene", agent="agent", f="frame"), on=["base", "agent"])
            .filter((pl.col("f") <= pl.col("t")) & (pl.col("f") > pl.col("t") - 16))
            .group_by("scene", "agent").agg(n0=pl.len()))
    both = got.join(orig, on=["scene", "agent"])
    assert both.height == samples.height
    assert ((both["n0"] - both["n"]) == np.minimum(3, both["n0"] - 1)).all()
    small = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32, gn_groups=4)
    r = run_train(folder, small, TrainConfig(epochs=1, batch_size=16, max_minutes=0.01), run="on-missing", progress=False)
    assert r.epochs and np.isfinite(r.epochs[0]["train_loss"])


def test_find_out_dir(tmp_path, highway):
    with pytest.raises(ValueError, match="give OUT_DIR"):
        find_out_dir(None, tmp_path)
    shutil.copytree(highway, tmp_path / "out", ignore=shutil.ignore_patterns("reader", "runs", "missing-*"))
    assert find_out_dir(None, tmp_path) == tmp_path / "out"
    assert find_out_dir(None, tmp_path / "out") == tmp_path / "out"
    assert find_out_dir(tmp_path / "x", tmp_path) == tmp_path / "x"


@pytest.mark.slow
def test_robustness_table_and_plot(highway):
    from mftraj.flows.robustness import run_robustness
    from mftraj.model.train import run_train

    small = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32, gn_groups=4)
    quick = TrainConfig(epochs=1, batch_size=16, max_minutes=0.01)  # a checkpoint in a few steps: the budget cuts the epoch
    run_train(highway, small, quick, run="rb", progress=False)
    res = run_robustness(highway, "rb", drops=(0, 2, 4), progress=False)
    rows = res.table["rows"]
    assert [r["drop"] for r in rows] == [0, 2, 4]
    assert len({r["n_samples"] for r in rows}) == 1  # the same samples at every level
    assert rows[1]["folder"] == "missing-drop2-random-seed0-test"
    for f in ("robustness.json", "robustness.md", "robustness.png"):
        assert (res.folder / f).stat().st_size > 0
    assert "| 4 |" in (res.folder / "robustness.md").read_text()
    assert (res.folder / "robustness.md").read_text().splitlines()[1] == f"protocol: {res.table['protocol']}"
    assert res.table["protocol"].startswith("CS-LSTM (Deo and Trivedi 2018)")
    per = run_robustness(highway, "rb", drops=(0, 2), train_per_level=True, model_cfg=small,
                         train_cfg=quick, progress=False)
    assert (highway / "missing-drop2-random-seed0" / "runs" / "rb" / "best.pt").exists()
    assert per.table["rows"][0]["model_minFDE"] == rows[0]["model_minFDE"]  # level 0 reuses the base run


# ---- the history-only layout (versions 2 and 3) feeds the model exactly what version 1 did -------


def _v1_window_block(tracks, samples, cfg, pcfg, history, future, rate_hz):
    """Version 1's window rows, as main derived them: history rows plus each target's future rows,
    with the base attributes, in the full track schema (the reference for the bit-for-bit test)."""
    from mftraj.pipeline.features import FEATURE_COLUMNS
    from mftraj.pipeline.missing import window_features, window_name
    from mftraj.pipeline.schema import frame_time

    attributes = ["dataset", "source_id", "agent_type", "role", "lane", "length", "width"]
    windows = samples.select("scene", t="frame", agent="agent")
    filled = drop_and_refill(window_rows(tracks, windows, history), cfg)
    types = tracks.select("scene", "agent", "agent_type").unique(["scene", "agent"], keep="first")
    feats = window_features(filled.join(types, on=["scene", "agent"], how="left", maintain_order="left"), rate_hz,
                            pcfg.features)
    win = (
        filled.join(tracks.select("scene", "agent", "frame", *attributes), on=["scene", "agent", "frame"], how="left")
        .with_columns(lane=pl.when(pl.col("kept")).then(pl.col("lane")), available=pl.col("t"),
                      scene=window_name(pl.col("scene"), pl.col("t")))
        .rename({"kept": "observed"}).sort("scene", "agent", "frame")
    )
    win = pl.concat([win, feats.select(FEATURE_COLUMNS)], how="horizontal")
    fut = (
        windows.with_columns(frame=pl.int_ranges(pl.col("t") + 1, pl.col("t") + future + 1)).explode("frame")
        .join(tracks.filter(pl.col("observed")).select("scene", "agent", "frame", "x", "y", "segment", *attributes),
              on=["scene", "agent", "frame"])
        .with_columns(*[pl.lit(0.0).alias(c) for c in FEATURE_COLUMNS], scene=window_name(pl.col("scene"), pl.col("t")),
                      observed=pl.lit(True), available=pl.col("frame"))
    )
    out = pl.concat([win.drop("t"), fut.drop("t").select(win.drop("t").columns)], how="vertical_relaxed")
    return out.with_columns(t=frame_time(pl.col("frame"), rate_hz)).sort("scene", "agent", "frame")


def _v1_set(base_out, derived, dst, cfg):
    """``derived`` rewritten in the version-1 layout (every window's futures inline) under ``dst``."""
    from mftraj.pipeline.features import FEATURE_COLUMNS
    from mftraj.pipeline.samples import resolve
    from mftraj.pipeline.schema import TRACK_SCHEMA
    from mftraj.pipeline.stages import store
    from mftraj.pipeline.stages.manifest import read_manifest

    base, m = read_manifest(base_out), read_manifest(derived)
    pcfg = base.preprocess_config
    proto = resolve(pcfg.samples, base.dataset, base.rate_hz)
    by_name = {c.name: c for c in base.chunks}
    chunks = []
    for c in m.chunks:
        tracks = pl.read_parquet(by_name[c.name].path(base_out, "tracks"))
        samples = pl.read_parquet(c.path(derived, "samples"))
        rows = _v1_window_block(tracks, samples.with_columns(pl.col("scene").str.replace(r"@\d+$", "")), cfg, pcfg,
                                proto.history, proto.future, base.rate_hz)
        keys = {st: f"v1-{k}" for st, k in c.keys.items()}
        c = dataclasses.replace(c, outputs={st: str(Path(o).with_suffix(".parquet")) for st, o in c.outputs.items()})
        store.write_parquet(rows.select([pl.col(k).cast(v) for k, v in TRACK_SCHEMA.items()]), c.path(dst, "tracks"), keys["tracks"])
        store.write_parquet(rows.select("scene", "agent", "frame", "available", *[pl.col(f).cast(pl.Float32) for f in FEATURE_COLUMNS]),
                            c.path(dst, "features"), keys["features"])
        store.write_parquet(samples, c.path(dst, "samples"), keys["samples"])
        chunks.append(dataclasses.replace(c, keys=keys, base=None))
    missing = {k: v for k, v in m.missing.items() if k != "layout"}
    v1 = dataclasses.replace(m, chunks=tuple(chunks), missing={**missing, "version": 1})
    store.atomic_write_json(dst / "manifest.json", v1.to_dict())
    return dst


@pytest.mark.parametrize("which", [pytest.param("argo", marks=pytest.mark.slow), "highway"])
def test_history_only_layout_gives_the_same_batches(which, request, highway, tmp_path):
    from mftraj.model.reader import ShardReader

    # the derived set is written inside the folder: the real one only as a private copy (slow)
    out = request.getfixturevalue("argo_out_copy") if which == "argo" else highway
    cfg = MissingConfig(drop=5, seed=4, pattern="random" if which == "argo" else "burst", splits=("val", "test"))
    folder = run_make_missing(out, cfg, progress=False).folder
    new, old = ShardReader(folder), ShardReader(_v1_set(out, folder, tmp_path / "v1", cfg))
    assert new.derived and not old.derived and new.n_samples == old.n_samples > 50
    # the new layout stores no future rows: the windows' rows are their history only
    n_new = sum(pl.scan_parquet(c.path(folder, "tracks")).select(pl.len()).collect().item() for c in new.manifest.chunks)
    assert n_new == len(new.a["xy"]) < len(old.a["xy"])
    # version 3: the features are stored once, as the set's own arrays, and read in place (no copy)
    assert all(c.outputs["features"].endswith(".npy") for c in new.manifest.chunks)
    assert new.a["feat"].size == 0 and len(new._feats) == len(new.manifest.chunks) and old.a["feat"].shape == (len(old.a["xy"]), 18)
    idx = np.arange(new.n_samples)
    for lo in range(0, len(idx), 97):
        a, b = new.batch(idx[lo : lo + 97]), old.batch(idx[lo : lo + 97])
        assert a.keys() == b.keys()
        for k in a:
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
        assert b["fut_mask"].any() and b["mask"].any()
