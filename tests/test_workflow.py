"""The end-to-end experience: `mftraj run` on a tiny generated sample (cached on the second call),
plots, `predict` on a real Argoverse scenario the model has not seen, `ablate`, `info`, `report`."""

import dataclasses
import json

import numpy as np
import polars as pl
import pytest
import torch
from conftest import ARGO_REAL
from mftraj.cli import app
from mftraj.config import ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig, to_dict
from mftraj.flows.predict import run_predict
from mftraj.flows.report import folder_info, format_info, write_report
from mftraj.flows.run import run_ablation, run_chain
from mftraj.model.plot import run_plot
from mftraj.model.reader import ShardReader
from mftraj.model.train import load_run, model_predictor, run_train
from mftraj.pipeline.synth import PRESETS, run_synth
from typer.testing import CliRunner

# every test here trains (the chain, ablate, predict) or reads the full real Argoverse folder
pytestmark = pytest.mark.slow

SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                    gn_groups=4)
TINY = PreprocessConfig(samples=SamplesConfig(stride=15))


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    raw = tmp_path_factory.mktemp("raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=5))
    out = tmp_path_factory.mktemp("out")
    res = run_chain("ngsim", raw, out, TINY, SMALL, TrainConfig(epochs=2, batch_size=16), run="e2e", progress=False)
    return raw, out, res


def test_run_chains_every_stage_and_reuses_the_cache(chain):
    raw, out, res = chain
    assert set(res.preprocess.computed.values()) == {1}
    m = res.metrics
    assert m["n_samples"] == m["baseline_cv"]["n_samples"] > 0 and np.isfinite(m["minFDE"])
    assert (res.eval_folder / "metrics.md").exists() and len(res.train.epochs) == 2
    again = run_chain("ngsim", raw, out, TINY, SMALL, TrainConfig(epochs=2, batch_size=16), run="e2e", progress=False)
    assert set(again.preprocess.computed.values()) == {0} and again.train.reused
    assert again.metrics["minFDE"] == m["minFDE"]
    with pytest.raises(ValueError, match="other options"):
        run_chain("ngsim", raw, out, TINY, SMALL, TrainConfig(epochs=3, batch_size=16), run="e2e", progress=False)


def test_run_command_line(chain, tmp_path):
    raw, _, _ = chain
    out = tmp_path / "cli-out"
    r = CliRunner().invoke(app, ["run", "ngsim", str(raw), str(out), "--epochs", "1", "--stride-placeholder"])
    assert r.exit_code == 2  # an unknown option is refused, not ignored
    # the small network through --config (a run record's format); a preprocess option on the line beside it
    record = tmp_path / "small.json"
    record.write_text(json.dumps({"model_config": to_dict(SMALL)}))
    r = CliRunner().invoke(app, ["run", "ngsim", str(raw), str(out), "--config", str(record), "--epochs", "1",
                                 "--max-neighbours", "4", "--stride", "15", "--max-minutes", "0.01", "--run", "cli",
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    assert json.loads((out / "runs" / "cli" / "config.json").read_text())["model_config"]["d_behavior"] == 16
    assert "MFTraj" in r.output and "constant velocity" in r.output
    assert ShardReader(out).manifest.preprocess_config.samples.max_neighbours == 4  # a preprocess option got through


def test_plots(chain):
    _, out, _ = chain
    for kw in ({"select": "worst", "n": 3}, {"select": "best", "n": 2}, {"select": "lane-change", "n": 2},
               {"ids": [0, 5]}):
        # the seeded 30 s recording holds lane changes (> 2 m lateral) in its test split: none is a failure
        res = run_plot(out, "e2e", **kw)
        assert (res.folder / "contact.png").stat().st_size > 10_000
        assert len(res.files) == len(res.samples) + 1 and all(f.stat().st_size > 5_000 for f in res.files)
    with pytest.raises(ValueError, match="no sample"):
        run_plot(out, "e2e", ids=[10**9])


def test_ablate_info_report(chain):
    _, out, _ = chain
    res = run_ablation(out, TrainConfig(epochs=1, batch_size=16, max_minutes=0.01), ("A", "F"), model_cfg=SMALL, progress=False)
    rows = {r["variant"]: r for r in res.table["rows"]}
    assert rows["A"]["parameters"] < rows["F"]["parameters"]
    assert "| A | without the behavior module |" in (res.folder / "ablation.md").read_text()
    assert (res.folder / "ablation.md").read_text().splitlines()[1] == f"protocol: {res.table['protocol']}"
    assert res.table["protocol"].startswith("CS-LSTM (Deo and Trivedi 2018): 3 s history (16 steps with t)")
    text = format_info(folder_info(out))
    assert "ngsim" in text and "ablation-A" in text and "e2e" in text and "samples: test" in text
    md = write_report(out).read_text()
    assert "## Evaluation e2e-best" in md and "## Ablation" in md and "![" in md


def test_predict_unseen_argoverse_scenario_matches_evaluate(argo_out_copy, tmp_path):
    argo_out = argo_out_copy  # training writes a run into the folder
    # a checkpoint is all predict needs: the time budget ends the epoch after a few steps
    run_train(argo_out, SMALL, TrainConfig(epochs=1, batch_size=32, max_minutes=0.01), run="for-predict",
              progress=False)
    reader = ShardReader(argo_out)
    val = reader.indices("val")
    samples = reader.chunk_tables("samples")
    i = int(val[7])
    scene = samples["scene"][i]
    res = run_predict(argo_out / "runs" / "for-predict" / "best.pt", ARGO_REAL / f"{scene}.csv",
                      tmp_path / "p.parquet", dataset="argoverse", progress=False)
    table = pl.read_parquet(res.path)
    assert (res.rows, res.targets, res.modes, res.steps) == (30, 1, 1, 30)
    assert table.height == 30 and table["step"].to_list() == list(range(1, 31))
    assert (table["scene"] == scene).all() and (table["agent"] == samples["agent"][i]).all()
    # the same prediction as evaluate computes for that scenario, turned into the city frame
    model, _ = load_run(argo_out, "for-predict")
    b = reader.batch(np.array([i]))
    local = model_predictor(model, torch.device("cpu"))({k: v for k, v in b.items() if k not in ("fut", "fut_mask")})
    city = b["origin"][0] + local[0, 0].astype(np.float64) @ b["rotation"][0].T
    np.testing.assert_allclose(table.select("x", "y").to_numpy(), city, atol=1e-3)
    # and it lies in the city frame, next to the AGENT's real future
    raw = pl.read_csv(ARGO_REAL / f"{scene}.csv").filter(pl.col("OBJECT_TYPE") == "AGENT")
    truth = raw.select("X", "Y").to_numpy()[20:]
    fde = np.linalg.norm(table.select("x", "y").to_numpy()[-1] - truth[-1])
    gt_local = b["fut"][0, -1]
    assert abs(fde - np.linalg.norm(local[0, 0, -1] - gt_local)) < 1e-3
    assert (tmp_path / "p.parquet").exists()
