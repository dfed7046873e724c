"""No silent reuse: a finished run is reused only with the data and every option it was trained with.

``mftraj run`` after a changed preprocessing option (new features, new statistics) or a changed
model option stops with one line saying what differs, instead of scoring the old model on the new
data; ``robustness --train-per-level`` trains every level as the base run was trained.
"""

import dataclasses
import json
import shutil

import pytest
import torch
from mftraj.cli import app
from mftraj.config import ConfigError, FeaturesConfig, ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig, to_dict
from mftraj.flows.run import run_chain
from mftraj.pipeline.synth import PRESETS, run_synth
from typer.testing import CliRunner

SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                    gn_groups=4)
TINY = PreprocessConfig(samples=SamplesConfig(stride=15))
QUICK = TrainConfig(epochs=1, batch_size=16, max_minutes=0.005)  # the budget ends the epoch after a few steps


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    torch.set_num_threads(1)
    raw = tmp_path_factory.mktemp("raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=6))
    out = tmp_path_factory.mktemp("out")
    res = run_chain("ngsim", raw, out, TINY, SMALL, QUICK, run="base", progress=False)
    return raw, out, res


def test_the_same_options_reuse_the_run(chain):
    raw, out, first = chain
    again = run_chain("ngsim", raw, out, TINY, SMALL, QUICK, run="base", progress=False)
    assert again.train.reused and again.metrics["minFDE"] == first.metrics["minFDE"]


def test_a_changed_model_width_is_refused_not_reused(chain):
    raw, out, _ = chain
    wider = dataclasses.replace(SMALL, d_behavior=32)
    with pytest.raises(ConfigError, match=r"the model options: d_behavior: 16 -> 32"):
        run_chain("ngsim", raw, out, TINY, wider, QUICK, run="base", progress=False)


def test_run_after_a_changed_radius_stops_with_a_line(chain, tmp_path):
    """The acceptance test: the features are recomputed at 20 m, the model trained at 30 m is not
    scored on them; the command stops with one line naming the option."""
    raw, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    metrics = out / "eval" / "base-best-test" / "metrics.json"
    before = metrics.read_bytes()
    small = tmp_path / "small.json"
    small.write_text(json.dumps({"model_config": to_dict(SMALL)}))
    args = ["run", "ngsim", str(raw), str(out), "--config", str(small), "--stride", "15", "--epochs", "1",
            "--batch-size", "16", "--max-minutes", "0.005", "--run", "base", "--no-progress"]
    r = CliRunner().invoke(app, [*args, "--radius-m", "20"])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "features.radius_m: 30.0 -> 20.0" in lines[0], r.output
    assert metrics.read_bytes() == before  # never re-scored
    # and through the library: the same refusal, naming the data
    with pytest.raises(ConfigError, match="the data"):
        run_chain("ngsim", raw, out, dataclasses.replace(TINY, features=FeaturesConfig(radius_m=20.0)), SMALL, QUICK,
                  run="base", progress=False)


def test_robustness_trains_every_level_as_the_base_run(chain, tmp_path):
    from mftraj.flows.robustness import run_robustness

    _, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    res = run_robustness(out, "base", drops=(0, 2), train_per_level=True, progress=False)
    want = json.loads((out / "runs" / "base" / "config.json").read_text())
    level = json.loads((out / res.table["rows"][1]["folder"] / "runs" / "base" / "config.json").read_text())
    assert (level["model_config"], level["train_config"]) == (want["model_config"], want["train_config"])
    assert level["data_key"] != want["data_key"]  # the level's own windows
    # a reused level run is checked like any other: other training options stop with a line
    with pytest.raises(ConfigError, match=r"the training options: seed: 0 -> 1"):
        run_robustness(out, "base", drops=(0, 2), train_per_level=True, train_cfg=dataclasses.replace(QUICK, seed=1),
                       progress=False)


def test_a_changed_anchor_form_is_refused_and_an_old_record_reads_shared(chain):
    """--anchor is a model option like the others: a K = 3 run trained shared is not reused as dedicated
    (the refusal names the option), a record written before the option existed reads as shared, and
    an impossible combination is one line from the CLI."""
    raw, out, _ = chain
    k3 = dataclasses.replace(SMALL, n_modes=3, anchor_weight=1.0)
    run_chain("ngsim", raw, out, TINY, k3, QUICK, run="k3", progress=False)
    with pytest.raises(ConfigError, match=r"the model options: anchor: 'shared' -> 'dedicated'"):
        run_chain("ngsim", raw, out, TINY, dataclasses.replace(k3, anchor="dedicated"), QUICK, run="k3",
                  progress=False)
    from mftraj.config import from_dict

    old = {k: v for k, v in to_dict(k3).items() if k != "anchor"}
    assert from_dict(ModelConfig, old).anchor == "shared"
    res = CliRunner().invoke(app, ["train", str(out), "--modes", "3", "--anchor", "dedicated", "--anchor-weight", "0"])
    assert res.exit_code != 0
    line = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(line) == 1 and "--anchor dedicated" in line[0] and "Traceback" not in res.output


def test_a_changed_history_mlp_is_refused_and_an_old_record_reads_none(chain):
    """--history-mlp is a model option like the others: a run trained without it is not reused with
    it (the refusal names the option), a record written before the option existed reads as 0 (the
    paper's decoder, what it trained), and a negative width is one line from the CLI."""
    raw, out, _ = chain
    run_chain("ngsim", raw, out, TINY, SMALL, QUICK, run="plain", progress=False)
    with pytest.raises(ConfigError, match=r"the model options: history_mlp: 0 -> 8"):
        run_chain("ngsim", raw, out, TINY, dataclasses.replace(SMALL, history_mlp=8), QUICK, run="plain",
                  progress=False)
    from mftraj.config import from_dict

    old = {k: v for k, v in to_dict(SMALL).items() if k != "history_mlp"}
    assert from_dict(ModelConfig, old).history_mlp == 0
    res = CliRunner().invoke(app, ["train", str(out), "--history-mlp", "-1"])
    assert res.exit_code != 0
    line = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(line) == 1 and "history" in line[0] and "Traceback" not in res.output
