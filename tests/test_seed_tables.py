"""`ablate --seeds N` and `robustness --seeds N`: each cell the mean over N seeds' models beside their
spread, and the paired interval of the linear fit's error minus the seeds' mean error."""

import dataclasses
import json

import numpy as np
import pytest
from mftraj.cli import app
from mftraj.config import ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig
from mftraj.flows.robustness import run_robustness
from mftraj.flows.run import evaluate_run, run_ablation
from mftraj.model.metrics import paired_bootstrap
from mftraj.model.train import run_train
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth
from typer.testing import CliRunner

SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32, gn_groups=4)
QUICK = TrainConfig(epochs=1, batch_size=16, max_minutes=0.01)  # a checkpoint in a few steps


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    root = tmp_path_factory.mktemp("seeds")
    run_synth("ngsim", root / "raw", dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=3))
    run_preprocess("ngsim", root / "raw", root / "out", PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1,
                   progress=False)
    return root / "out"


def _per_sample(out, run):
    res = evaluate_run(out, run, split="val", progress=False)
    model = next(k for k in res.scores if not k.startswith("baseline_"))
    return res.metrics["minFDE"], res.scores[model]["per_sample_FDE"], res.scores["baseline_linear"]["per_sample_FDE"]


@pytest.mark.slow
def test_ablate_seeds_means_spreads_and_the_interval_of_the_mean_error(out):
    res = run_ablation(out, QUICK, ("F",), model_cfg=SMALL, split="val", progress=False, seeds=2)
    row = res.table["rows"][0]
    assert row["runs"] == ["ablation-F", "ablation-F-s1"] and res.table["seeds"] == [0, 1]
    assert json.loads((out / "runs" / "ablation-F-s1" / "config.json").read_text())["train_config"]["seed"] == 1
    (m0, e0, lin), (m1, e1, _) = _per_sample(out, "ablation-F"), _per_sample(out, "ablation-F-s1")
    assert [s["minFDE"] for s in row["per_seed"]] == pytest.approx([m0, m1])
    assert row["minFDE"] == pytest.approx((m0 + m1) / 2) and row["minFDE_sd"] == pytest.approx(np.std([m0, m1], ddof=1))
    assert m0 != m1  # two seeds, two models: a spread to show
    want, got = paired_bootstrap(lin, (e0 + e1) / 2), row["vs_linear_minFDE"]
    assert got["mean"] == pytest.approx(want["mean"]) and got["ci95"] == pytest.approx(want["ci95"])
    md = (res.folder / "ablation.md").read_text()
    lo, hi = row["vs_linear_minFDE"]["ci95"]
    assert f"{row['minFDE']:.2f} ± {row['minFDE_sd']:.2f}" in md and f"[{lo:+.2f}, {hi:+.2f}]" in md
    assert "seeds 0-1 (mean ± sd over the 2)" in md
    # one seed: the first seed's run is reused as it is, no spread
    one = run_ablation(out, QUICK, ("F",), model_cfg=SMALL, split="val", progress=False)
    assert one.table["rows"][0]["minFDE"] == pytest.approx(m0) and one.table["rows"][0]["minFDE_sd"] is None
    assert "±" not in (one.folder / "ablation.md").read_text()


@pytest.mark.slow
def test_robustness_seeds_trains_the_other_seeds_as_the_base_run(out):
    run_train(out, SMALL, QUICK, run="rb", progress=False)
    one = run_robustness(out, "rb", drops=(0, 2), split="val", progress=False)
    res = run_robustness(out, "rb", drops=(0, 2), split="val", progress=False, seeds=2)
    base = json.loads((out / "runs" / "rb" / "config.json").read_text())
    other = json.loads((out / "runs" / "rb-s1" / "config.json").read_text())
    assert other["model_config"] == base["model_config"] and other["train_config"]["seed"] == base["train_config"]["seed"] + 1
    assert res.table["runs"] == ["rb", "rb-s1"] and res.folder != one.folder  # a report of its own
    for r1, r in zip(one.table["rows"], res.table["rows"]):
        assert r["model_per_seed_minFDE"][0] == pytest.approx(r1["model_minFDE"])  # the base run is seed 1 of 2
        assert r["model_minFDE"] == pytest.approx(np.mean(r["model_per_seed_minFDE"]))
        assert r["model_minFDE_sd"] == pytest.approx(np.std(r["model_per_seed_minFDE"], ddof=1))
        assert r["linear_minFDE"] == pytest.approx(r1["linear_minFDE"]) and r1["model_minFDE_sd"] is None
    md = (res.folder / "robustness.md").read_text()
    assert "±" in md and "paired 95 % interval" in md and "rb, rb-s1" in md


def test_seeds_is_an_option_of_ablate_and_robustness_and_at_least_one(tmp_path):
    for cmd in ("ablate", "robustness"):
        res = CliRunner().invoke(app, [cmd, "--help"], env={"COLUMNS": "200"})
        assert "--seeds" in res.output
    res = CliRunner().invoke(app, ["ablate", str(tmp_path), "--seeds", "0"])
    assert res.exit_code == 2 and "seeds" in res.output
