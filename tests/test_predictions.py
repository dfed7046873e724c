"""`evaluate --predictions FILE`: a predictions file scored like a run (round trip through `predict`, every
refusal naming the file and row), and Argoverse 2's test annotations as the test split's futures."""

import dataclasses
import json

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import torch
from mftraj.cli import app
from mftraj.config import ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig
from mftraj.flows.predict import predict_folder, run_predict
from mftraj.flows.run import evaluate_run
from mftraj.model.annotations import AnnotatedReader
from mftraj.model.evaluate import run_evaluate
from mftraj.model.model import MFTraj
from mftraj.model.predictions import read_predictions, run_evaluate_predictions
from mftraj.model.reader import ShardReader
from mftraj.model.train import run_train
from mftraj.pipeline.schema import InputError
from mftraj.pipeline.stages import store
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth
from mftraj.pipeline.synth.argoverse2 import scenario_table, write_argoverse2
from typer.testing import CliRunner

SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                    gn_groups=4)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A generated NGSIM recording (raw and preprocessed) and, for the refusals, the predictions of an
    untrained model on its folder, in predict's layout."""
    torch.manual_seed(0)
    raw = tmp_path_factory.mktemp("raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=4))
    out = tmp_path_factory.mktemp("out")
    run_preprocess("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1, progress=False)
    reader = ShardReader(out)
    model = MFTraj(dataclasses.replace(SMALL, future_steps=reader.protocol.future,
                                       history_steps=reader.protocol.history)).eval()
    pred = out / "p.parquet"
    predict_folder(reader, model, torch.device("cpu")).write_parquet(pred)
    return raw, out, pred


@pytest.fixture(scope="module")
def trip(folder):
    """A one-epoch run on the folder and `predict` of that run on the raw files."""
    torch.set_num_threads(1)
    raw, out, _ = folder
    run_train(out, SMALL, TrainConfig(epochs=1, batch_size=32), run="r", progress=False)
    pred = out / "trip.parquet"
    run_predict(out / "runs" / "r" / "best.pt", raw, pred, workers=1, progress=False, device="cpu")
    return out, pred


def _numbers(m: dict) -> dict:
    return {k: v for k, v in m.items() if k != "model"}


@pytest.mark.slow
def test_predict_then_evaluate_predictions_equals_evaluate_run(trip):
    out, pred = trip
    by_run = evaluate_run(out, "r", progress=False, device="cpu").metrics
    by_file = run_evaluate_predictions(out, pred, progress=False).metrics
    assert by_file["model"] == "predictions:trip.parquet" and by_run["split"] == "test"
    assert _numbers(by_file) == _numbers(by_run)  # exactly: every metric, the baselines and the bootstrap
    assert by_file["n_samples"] == len(ShardReader(out).indices("test"))
    # on another split too: the file holds every sample predict saw
    val_run = evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics
    assert _numbers(run_evaluate_predictions(out, pred, split="val", progress=False).metrics) == _numbers(val_run)


def test_predict_predicts_every_frame_or_its_stride(folder, trip, tmp_path):
    """The checkpoint was trained on every 15th frame; predict asks at every frame of a target with
    a full history (the last ones of a recording included), or every --stride-th, counted from the
    tracks independently of the sample index."""
    raw, _, _ = folder
    out, _ = trip
    assert ShardReader(out).manifest.preprocess_config.samples.stride == 15
    work = tmp_path / "work"
    res = run_predict(out / "runs" / "r" / "best.pt", raw, tmp_path / "all.parquet", work_dir=work, workers=1,
                      progress=False, device="cpu")
    reader = ShardReader(work)
    H = reader.protocol.history
    tracks = reader.chunk_tables("tracks", ["scene", "agent", "frame", "observed", "segment"])
    full = tracks.filter(pl.col("observed")
                         & (pl.col("frame") - pl.col("frame").min().over("scene", "agent", "segment") >= H - 1))
    got = pl.read_parquet(tmp_path / "all.parquet").select("scene", "agent", "t_frame").unique()
    assert res.targets == got.height == full.height > 15 * len(ShardReader(out).indices("test"))
    assert got.sort("scene", "agent", "t_frame").equals(
        full.select("scene", "agent", t_frame="frame").sort("scene", "agent", "t_frame"))
    third = run_predict(out / "runs" / "r" / "best.pt", raw, tmp_path / "third.parquet", work_dir=tmp_path / "w3",
                        workers=1, progress=False, device="cpu", stride=3)
    assert third.targets == full.filter(pl.col("frame") % 3 == 0).height
    r = CliRunner().invoke(app, ["predict", str(out / "runs" / "r" / "best.pt"), str(raw), "--stride", "0"])
    assert r.exit_code == 2 and "stride" in r.output


@pytest.mark.slow
def test_round_trip_on_argoverse2_with_six_modes(tmp_path):
    """Rotated target frames, track ids as keys, six modes with probabilities: still exact."""
    torch.set_num_threads(1)
    raw, out = tmp_path / "raw", tmp_path / "out"
    write_argoverse2(raw, 60, seed=2)
    run_preprocess("argoverse2", raw, out, workers=1, progress=False)
    run_train(out, dataclasses.replace(SMALL, n_modes=6), TrainConfig(epochs=1, batch_size=16), run="k6",
              progress=False)
    run_predict(out / "runs" / "k6" / "best.pt", raw, tmp_path / "p.parquet", workers=1, progress=False, device="cpu")
    by_run = evaluate_run(out, "k6", progress=False, device="cpu").metrics
    by_file = run_evaluate_predictions(out, tmp_path / "p.parquet", progress=False).metrics
    assert by_run["split"] == "val" and by_run["k"] == 6 and "brier_minFDE_k6" in by_run
    assert _numbers(by_file) == _numbers(by_run)
    # probabilities written for brier-minFDE score as the run read for it, the baselines read alike
    run_predict(out / "runs" / "k6" / "best.pt", raw, tmp_path / "b.parquet", workers=1, progress=False, device="cpu",
                probabilities="brier")
    b_run = evaluate_run(out, "k6", progress=False, device="cpu", probabilities="brier")
    b_file = run_evaluate_predictions(out, tmp_path / "b.parquet", progress=False, probabilities="brier")
    assert b_run.folder.name == "k6-best-val-brier" and b_file.folder.name == "predictions-b-val-brier"
    assert _numbers(b_file.metrics) == _numbers(b_run.metrics) and b_run.metrics["probabilities"] == "brier"
    # (brier-minFDE is lower only in expectation and for calibrated probabilities: a one-epoch model's are not)
    assert b_run.metrics["brier_minFDE_k6"] != by_run["brier_minFDE_k6"]
    assert {k: by_run[k] for k in ("minFDE", "minFDE_k6", "top1_hit_k6")} == {
        k: b_run.metrics[k] for k in ("minFDE", "minFDE_k6", "top1_hit_k6")}


def test_evaluate_predictions_cli_writes_the_report(folder):
    _, out, pred = folder
    res = CliRunner().invoke(app, ["evaluate", str(out), "--predictions", str(pred), "--name", "ext", "--no-progress"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "eval" / "ext" / "metrics.json").read_text())
    assert m["model"] == "predictions:p.parquet" and "baseline_linear" in m and "vs_linear_minFDE" in m
    bad = CliRunner().invoke(app, ["evaluate", str(out), "--predictions", str(pred), "--run", "r"])
    assert bad.exit_code == 2 and "--predictions and --run" in bad.output
    gone = CliRunner().invoke(app, ["evaluate", str(out), "--predictions", str(out / "none.parquet")])
    assert gone.exit_code == 2 and gone.output.strip() == f"error: {out / 'none.parquet'}: no such predictions file"


def test_a_file_mapped_for_brier_is_not_scored_as_calibrated(folder, tmp_path):
    """A file whose metadata says its probabilities are mapped for brier-minFDE (predict --probabilities
    brier) is refused as given, in one line: the baselines beside it would be read otherwise."""
    _, out, pred = folder
    path = tmp_path / "mapped.parquet"
    with store.ParquetStream(path, key="predictions", meta={"probabilities": "brier"}) as stream:
        stream.write(pl.read_parquet(pred))
    res = CliRunner().invoke(app, ["evaluate", str(out), "--predictions", str(path), "--no-progress"])
    assert res.exit_code == 2 and res.output.count("\n") == 1 and "--probabilities brier" in res.output
    assert res.output.startswith(f"error: {path}: its probabilities are mapped for brier-minFDE")
    ok = CliRunner().invoke(app, ["evaluate", str(out), "--predictions", str(path), "--probabilities", "brier",
                                  "--no-progress"])
    assert ok.exit_code == 0, ok.output
    assert json.loads((out / "eval" / "predictions-mapped-test-brier" / "metrics.json").read_text())["probabilities"] == "brier"


def _broken(folder, tmp_path, change) -> str:
    """The error of scoring the predictions after ``change(table) -> table``; the same when the file
    is read in chunks of 97 or 1,000 rows (row groups of 500) as in one."""
    _, out, pred = folder
    path = tmp_path / "broken.parquet"
    change(pl.read_parquet(pred)).write_parquet(path, row_group_size=500)
    with pytest.raises(InputError) as e:
        run_evaluate_predictions(out, path, progress=False)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    reader = ShardReader(out)
    for rows in (97, 1000):
        with pytest.raises(InputError) as e:
            read_predictions(path, reader, reader.indices("test"), chunk_rows=rows)
        assert str(e.value) == msg
    return msg


def test_the_file_is_read_in_chunks(folder):
    """Chunks of 97 or 1,000 rows give the arrays of one chunk, exactly; every other split's rows are dropped."""
    _, out, pred = folder
    reader = ShardReader(out)
    idx = reader.indices("test")
    whole = read_predictions(pred, reader, idx)
    assert whole.xy.shape[0] == len(idx) and len(idx) < reader.n_samples
    for rows in (97, 1000):
        part = read_predictions(pred, reader, idx, chunk_rows=rows)
        np.testing.assert_array_equal(part.xy, whole.xy)
        np.testing.assert_array_equal(part.prob, whole.prob)
        np.testing.assert_array_equal(part.pos, whole.pos)


def test_the_first_refusal_wins_across_chunks(folder, tmp_path):
    """An unknown target in an early row and a null value in a later one: the null is reported (the
    per-value checks come first), as when the whole file is read at once."""
    r = _test_row(folder) + 40
    assert r >= 97  # a later chunk than row 2's at _broken's chunk size of 97
    change = lambda t: _set("x", r, None)(_set("agent", 2, 999_999)(t))
    assert f"row {r}: x is missing" in _broken(folder, tmp_path, change)


def _test_row(folder) -> int:
    """The first row of the file that belongs to a test sample."""
    _, out, pred = folder
    s = ShardReader(out).chunk_tables("samples", ["scene", "agent", "frame", "split"]).filter(pl.col("split") == "test")
    t = pl.read_parquet(pred).with_row_index("row").join(s.rename({"frame": "t_frame"}), on=["scene", "agent", "t_frame"])
    return int(t["row"].min())


def _set(col, row, value):
    return lambda t: t.with_columns(pl.when(pl.int_range(pl.len()) == row).then(pl.lit(value, dtype=t[col].dtype))
                                    .otherwise(pl.col(col)).alias(col))


def test_missing_sample_is_named(folder, tmp_path):
    r = _test_row(folder)
    first = pl.read_parquet(folder[2]).row(r, named=True)
    drop = lambda t: t.filter((pl.col("scene") != first["scene"]) | (pl.col("agent") != first["agent"])
                              | (pl.col("t_frame") != first["t_frame"]))
    msg = _broken(folder, tmp_path, drop)
    assert f"no rows for sample scene {first['scene']!r}, agent {first['agent']}, t_frame {first['t_frame']}" in msg


def test_extra_sample_is_named(folder, tmp_path):
    t = pl.read_parquet(folder[2])
    extra = t.head(3).with_columns(agent=pl.lit(999_999, pl.Int64))
    msg = _broken(folder, tmp_path, lambda t: pl.concat([t, extra]))
    assert f"row {t.height}: agent 999999 of scene" in msg and "extra sample" in msg
    late = _broken(folder, tmp_path, _set("t_frame", 5, 10**9))
    assert "row 5: t_frame 1000000000 lies outside frames" in late


@pytest.mark.parametrize("col, value, words", [
    ("x", None, "x is missing"), ("y", float("nan"), "y is missing"), ("x", float("inf"), "x is not finite"),
    ("probability", -0.5, "probability -0.5 is not in [0, 1]"), ("scene", None, "scene is missing"),
])
def test_bad_value_is_named(folder, tmp_path, col, value, words):
    r = _test_row(folder) + 7
    assert f"row {r}: {words}" in _broken(folder, tmp_path, _set(col, r, value))


def test_a_position_finite_only_at_float64_is_named(folder, tmp_path):
    """1e39 is finite as written and inf once held at float32 (as positions are scored): one line
    naming the file and row, not a report of minADE = inf."""
    r = _test_row(folder) + 7
    msg = _broken(folder, tmp_path, _set("x", r, 1e39))
    assert f"row {r}: x is 1e+39, finite but not at float32" in msg
    edge = _broken(folder, tmp_path, _set("y", r, -3.5e38))
    assert f"row {r}: y is -3.5e+38, finite but not at float32" in edge


def _relative(folder):
    """The file's positions in each target's own frame: minus its position at t (NGSIM's is not rotated)."""
    _, out, _ = folder
    reader = ShardReader(out)
    o = reader.origins(np.arange(reader.n_samples))
    s = reader.chunk_tables("samples", ["scene", "agent", "frame"]).rename({"frame": "t_frame"}).with_columns(
        ox=o[:, 0], oy=o[:, 1])

    def change(t):
        t = t.join(s, on=["scene", "agent", "t_frame"], how="left", maintain_order="left")
        return t.with_columns(x=pl.col("x") - pl.col("ox"), y=pl.col("y") - pl.col("oy")).drop("ox", "oy")
    return change


def test_positions_not_in_the_scene_frame_are_named(folder, tmp_path):
    """The target's own frame (a common mistake) scores as errors of hundreds of metres; refused in
    one line naming the file, the first sample's row, the distance and the likely cause; in feet,
    another cause. The predictions of an untrained model (first steps up to ~7 m off) pass."""
    r = _test_row(folder)
    msg = _broken(folder, tmp_path, _relative(folder))
    assert f"row {r}: the first predicted step of its sample lies" in msg
    assert "positions must be in the scene's frame (the canonical road frame, in metres" in msg
    assert "the likely cause: positions relative to the target (its own frame" in msg
    far = _broken(folder, tmp_path, lambda t: t.with_columns(x=pl.col("x") * 3.28084, y=pl.col("y") * 3.28084))
    assert "the first predicted step" in far and "in another frame or unit" in far  # feet: not near (0, 0) either
    _, out, pred = folder
    reader = ShardReader(out)
    read_predictions(pred, reader, reader.indices("test"))  # the folder's own predictions pass


def test_origins_are_the_batches_origins(folder):
    _, out, _ = folder
    reader = ShardReader(out)
    idx = np.arange(reader.n_samples)
    np.testing.assert_array_equal(reader.origins(idx), reader.batch(idx)["origin"])


def test_probabilities_summing_to_zero_are_refused(folder, tmp_path):
    r = _test_row(folder)
    first = pl.read_parquet(folder[2]).row(r, named=True)
    same = (pl.col("scene") == first["scene"]) & (pl.col("agent") == first["agent"]) & (pl.col("t_frame") == first["t_frame"])
    msg = _broken(folder, tmp_path, lambda t: t.with_columns(probability=pl.when(same).then(0.0).otherwise("probability")))
    assert f"row {r}: the probabilities of its sample's modes sum to 0" in msg


def test_incomplete_or_duplicated_modes_are_refused(folder, tmp_path):
    r = _test_row(folder)
    short = _broken(folder, tmp_path, lambda t: t.filter(pl.int_range(pl.len()) != r + 3))
    assert f"row {r}: its sample has" in short and "1 modes x" in short
    dup = _broken(folder, tmp_path, lambda t: pl.concat([t, t.slice(r, 1)]))
    assert f"row {pl.read_parquet(folder[2]).height}: a second row for mode 0, step 1" in dup
    steps = _broken(folder, tmp_path, _set("step", r, 0))
    assert f"row {r}: mode 0, step 0" in steps
    noc = _broken(folder, tmp_path, lambda t: t.drop("probability"))
    assert "no column probability" in noc


def test_a_file_that_is_not_a_predictions_table_is_named(folder, tmp_path):
    _, out, _ = folder
    with pytest.raises(InputError, match=r"nothing.parquet: no such predictions file"):
        run_evaluate_predictions(out, tmp_path / "nothing.parquet", progress=False)
    (tmp_path / "text.parquet").write_text("scene,agent\n")
    with pytest.raises(InputError, match=r"text.parquet: not a Parquet file"):
        run_evaluate_predictions(out, tmp_path / "text.parquet", progress=False)
    with pytest.raises(InputError, match=r"a.parquet: test annotations are Argoverse 2's; .* holds ngsim"):
        run_evaluate_predictions(out, folder[2], annotations=tmp_path / "a.parquet", progress=False)


def _focal_futures(raw_seed: int, n: int, test: list[str]) -> pl.DataFrame:
    """The annotations file of the generated test scenarios: each focal track's timesteps 50..109."""
    rows = []
    for i in range(n):
        sid, table = scenario_table(raw_seed, i, test=False)
        if sid not in test:
            continue
        t = pl.from_arrow(table)
        focal = t.filter(pl.col("object_category") == 3).sort("timestep").filter(pl.col("timestep") >= 50)
        fid = focal["track_id"][0]
        rows += [{"scenario_id": sid, "track_id": fid, "is_focal_track": True,
                  "gt_trajectory_x": focal["position_x"].to_list(), "gt_trajectory_y": focal["position_y"].to_list()},
                 {"scenario_id": sid, "track_id": "AV", "is_focal_track": False,
                  "gt_trajectory_x": [0.0] * 60, "gt_trajectory_y": [0.0] * 60}]
    return pl.DataFrame(rows)


@pytest.mark.slow
def test_argoverse2_test_annotations_are_the_futures(tmp_path):
    """The same generated scenarios as released (test: 50 steps, futures in the annotations file) and with
    their futures in the files (as val): the test batches' futures and the scores are the same."""
    seed, n = 3, 30
    released = tmp_path / "released"
    write_argoverse2(released, n, seed=seed, split_shares=(0.6, 0.0, 0.4))
    test = sorted(p.name for p in (released / "test").iterdir())
    full = tmp_path / "full"  # the same scenarios, the test ones with their 110 steps under val/
    for i in range(n):
        sid, table = scenario_table(seed, i, test=False)
        split = "val" if sid in test else "train"
        (full / split / sid).mkdir(parents=True)
        pq.write_table(table, full / split / sid / f"scenario_{sid}.parquet")
    ann = tmp_path / "test_annotations.parquet"
    _focal_futures(seed, n, test).write_parquet(ann)
    a, b = tmp_path / "a", tmp_path / "b"
    run_preprocess("argoverse2", released, a, workers=1, progress=False)
    run_preprocess("argoverse2", full, b, workers=1, progress=False)
    ra, rb = AnnotatedReader(a, ann), ShardReader(b)
    ba, bb = ra.batch(ra.indices("test")), rb.batch(rb.indices("val"))
    assert ba["fut_mask"].all() and not ShardReader(a).batch(ra.indices("test"))["fut_mask"].any()
    np.testing.assert_array_equal(ba["fut"], bb["fut"])
    got = run_evaluate(a, None, baselines=("cv",), reader=ra, progress=False).metrics
    want = run_evaluate(b, None, split="val", baselines=("cv",), progress=False).metrics
    assert got["split"] == "test" and got["baseline_cv"] == want["baseline_cv"]
    res = CliRunner().invoke(app, ["evaluate", str(a), "--annotations", str(ann), "--baseline", "cv", "--no-progress"])
    assert res.exit_code == 0 and "test split" in res.output, res.output
    # a test scenario without its focal track, and a focal track the folder does not hold
    pl.read_parquet(ann).slice(2).write_parquet(tmp_path / "short.parquet")
    with pytest.raises(InputError, match=r"short.parquet: no focal track '\d+' for test scenario"):
        AnnotatedReader(a, tmp_path / "short.parquet")
    t = pl.read_parquet(ann)
    pl.concat([t, t.head(1).with_columns(scenario_id=pl.lit("nowhere"))]).write_parquet(tmp_path / "extra.parquet")
    with pytest.raises(InputError, match=rf"extra.parquet: row {t.height}: focal track .* of scenario 'nowhere' is not"):
        AnnotatedReader(a, tmp_path / "extra.parquet")
    t.with_columns(gt_trajectory_x=pl.col("gt_trajectory_x").list.head(59)).write_parquet(tmp_path / "len.parquet")
    with pytest.raises(InputError, match=r"len.parquet: row 0: gt_trajectory_x must hold 60 finite positions"):
        AnnotatedReader(a, tmp_path / "len.parquet")


def test_rows_of_an_agent_no_sample_targets_are_ignored(tmp_path):
    """Argoverse 1: rows for an OTHERS track the folder holds are not scored and not refused (the
    targets' lookup holds the samples' targets only, and finds that track in a second read bounded
    to the scenes the file names beyond them); an id the folder lacks is an extra sample."""
    from mftraj.flows.predict import iter_predictions
    from mftraj.model.baselines import predict_cv

    raw, out = tmp_path / "raw", tmp_path / "out"
    run_synth("argoverse1", raw, dataclasses.replace(PRESETS["small"], n_scenarios=4, seed=1))
    run_preprocess("argoverse1", raw, out, PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(2, 1))),
                   workers=1, progress=False)
    reader = ShardReader(out)
    F = reader.protocol.future
    table = pl.concat(list(iter_predictions(reader, lambda b: (predict_cv({**b, "future_steps": F}),
                                                                 np.ones((len(b["index"]), 1))))))
    table.write_parquet(tmp_path / "p.parquet")
    idx = reader.indices("test")
    ref = read_predictions(tmp_path / "p.parquet", reader, idx)
    targets = set(reader.target_tracks()["source_id"])
    tracks = pl.read_parquet(reader.manifest.chunks[0].path(out, "tracks"), columns=["scene", "source_id", "frame"])
    other = tracks.filter(~pl.col("source_id").is_in(list(targets)) & (pl.col("frame") == 19)).row(0, named=True)
    extra = table.head(F).with_columns(scene=pl.lit(other["scene"]), source_id=pl.lit(other["source_id"]))
    pl.concat([table, extra]).write_parquet(tmp_path / "other.parquet")
    got = read_predictions(tmp_path / "other.parquet", reader, idx)
    np.testing.assert_array_equal(got.xy, ref.xy)
    stranger = extra.with_columns(source_id=pl.lit("no-such-track"))
    pl.concat([table, stranger]).write_parquet(tmp_path / "stranger.parquet")
    with pytest.raises(InputError, match=rf"row {table.height}: source_id 'no-such-track' of scene .* is not a target"):
        read_predictions(tmp_path / "stranger.parquet", reader, idx)
