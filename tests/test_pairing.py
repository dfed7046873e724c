"""A run and its data stay paired at every command; reports never overwrite one another;
``robustness --train-per-level`` reuses its base run (issue 38, sections 1, 2 and 5).

One small generated NGSIM folder and one tiny run ``r`` trained at the default 30 m graph radius.
The folder is then preprocessed again at 20 m: every command and API function that takes a run
must score ``r`` on its own 30 m variant (the same numbers, bit for bit) or refuse in one line
naming the option, never on the folder's current 20 m features in silence.
"""

import dataclasses
import json
import shutil

import polars as pl
import pytest
import mftraj
import torch
from mftraj.cli import app
from mftraj.config import (ConfigError, EvaluateConfig, FeaturesConfig, ModelConfig, PreprocessConfig, SamplesConfig,
                           TrainConfig, UseConfig)
from mftraj.flows.predict import load_for_predict, run_predict
from mftraj.flows.report import folder_info, format_info
from mftraj.flows.robustness import run_robustness
from mftraj.flows.run import evaluate_run, run_ablation, run_chain
from mftraj.flows.variants import clean_folder, folder_variants
from mftraj.model.plot import run_plot
from mftraj.model.train import run_train
from mftraj.pipeline.stages import manifest as manifest_module
from mftraj.pipeline.stages.manifest import read_manifest, read_variants, verify
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth
from typer.testing import CliRunner

pytestmark = pytest.mark.slow  # trains tiny models

SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                    gn_groups=4)
TINY = PreprocessConfig(samples=SamplesConfig(stride=15))
AT_20 = dataclasses.replace(TINY, features=FeaturesConfig(radius_m=20.0))
AT_25 = dataclasses.replace(TINY, features=FeaturesConfig(radius_m=25.0))
QUICK = TrainConfig(epochs=1, batch_size=16, max_minutes=0.005)  # the budget ends the epoch after a few steps


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The folder (30 m) with the run ``r`` and an ablation run, before any option changed."""
    torch.set_num_threads(1)
    raw = tmp_path_factory.mktemp("raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=6))
    out = tmp_path_factory.mktemp("out")
    res = run_chain("ngsim", raw, out, TINY, SMALL, QUICK, run="r", progress=False, device="cpu")
    run_ablation(out, QUICK, ("F",), model_cfg=SMALL, split="val", progress=False, device="cpu")
    return raw, out, res


def _metrics(folder) -> dict:
    return json.loads((folder / "metrics.json").read_text())


@pytest.fixture(scope="module")
def switched(chain, tmp_path_factory):
    """A copy of the folder, what each command gave on it, then the folder preprocessed again at 20 m."""
    raw, base, res = chain
    out = shutil.copytree(base, tmp_path_factory.mktemp("switched") / "out")
    before = {
        "evaluate": evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics,
        "plot": run_plot(out, "r", select="worst", n=2, split="val", device="cpu"),
        "robustness": run_robustness(out, "r", drops=(0,), split="val", progress=False, device="cpu").table,
        "run": res.metrics,
    }
    before["plot_bytes"] = [p.read_bytes() for p in before["plot"].files]
    assert run_preprocess("ngsim", raw, out, AT_20, workers=1, progress=False).computed["features"] == 1
    return raw, out, before


COMMANDS = ["evaluate", "evaluate-api", "evaluate-cli", "plot", "plot-cli", "robustness-level-0", "robustness-levels",
            "robustness-per-level", "ablate", "ablate-cli", "train-resume", "train-api-resume", "run"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_reads_the_runs_own_variant_or_refuses(switched, tmp_path, command):
    """Change an option, preprocess again: each command scores ``r`` on its own 30 m data (the same
    numbers, bit for bit) or refuses in one line naming the option; none scores it on the 20 m features."""
    raw, base, before = switched
    out = shutil.copytree(base, tmp_path / "out")
    assert read_manifest(out).preprocess_config.features.radius_m == 20.0  # the folder's current variant
    cli = CliRunner()

    def refused(args: list[str]):
        r = cli.invoke(app, args)
        lines = r.output.strip().splitlines()
        assert r.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.output
        assert "features.radius_m: 30.0 -> 20.0" in lines[0], r.output

    if command == "evaluate":
        assert evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics == before["evaluate"]
    elif command == "evaluate-api":  # import mftraj: mftraj.evaluate
        res = mftraj.evaluate(out, EvaluateConfig(run="r"), UseConfig(split="val", device="cpu"), progress=False)
        assert res.metrics == before["evaluate"]
    elif command == "evaluate-cli":
        r = cli.invoke(app, ["evaluate", str(out), "--run", "r", "--split", "val", "--no-progress", "--device", "cpu"])
        assert r.exit_code == 0, r.output
        assert _metrics(out / "eval" / "r-best-val") == before["evaluate"]
    elif command in ("plot", "plot-cli"):
        if command == "plot":
            res = run_plot(out, "r", select="worst", n=2, split="val", device="cpu")
        else:
            r = cli.invoke(app, ["plot", str(out), "--run", "r", "--n", "2", "--split", "val", "--device", "cpu"])
            assert r.exit_code == 0, r.output
            res = dataclasses.replace(before["plot"], folder=out / "plots" / before["plot"].folder.name)
            res = dataclasses.replace(res, files=[res.folder / p.name for p in before["plot"].files])
        assert res.samples == before["plot"].samples
        assert [p.read_bytes() for p in res.files] == before["plot_bytes"]
    elif command == "robustness-level-0":
        table = run_robustness(out, "r", drops=(0,), split="val", progress=False, device="cpu").table
        assert table["rows"] == before["robustness"]["rows"]
        assert table["rows"][0]["model_minADE"] == before["evaluate"]["minADE"]
    elif command == "robustness-levels":  # the levels are derived from the folder's current (20 m) data
        with pytest.raises(ConfigError, match=r"features.radius_m: 30.0 -> 20.0"):
            run_robustness(out, "r", drops=(0, 2), split="val", progress=False, device="cpu")
        refused(["robustness", str(out), "--run", "r", "--drops", "0,2", "--no-progress", "--device", "cpu"])
    elif command == "robustness-per-level":
        refused(["robustness", str(out), "--run", "r", "--drops", "0,2", "--train-per-level", "--no-progress",
                 "--device", "cpu"])
    elif command == "ablate":  # its runs were trained at 30 m; new ones would train on the 20 m data
        with pytest.raises(ConfigError, match=r"features.radius_m: 30.0 -> 20.0"):
            run_ablation(out, QUICK, ("F",), model_cfg=SMALL, split="val", progress=False, device="cpu")
    elif command == "ablate-cli":
        refused(["ablate", str(out), "--variants", "F", "--epochs", "1", "--batch-size", "16", "--max-minutes",
                 "0.005", "--no-progress", "--device", "cpu"])
    elif command == "train-resume":
        with pytest.raises(ConfigError, match=r"features.radius_m: 30.0 -> 20.0"):
            run_train(out, SMALL, QUICK, run="r", resume=True, device="cpu", progress=False)
    elif command == "train-api-resume":
        with pytest.raises(ConfigError, match=r"features.radius_m: 30.0 -> 20.0"):
            mftraj.train(out, SMALL, QUICK, run="r", resume=True, device="cpu", progress=False)
    elif command == "run":  # back at 30 m: a cache hit (nothing recomputed), the run reused, the same scores
        res = run_chain("ngsim", raw, out, TINY, SMALL, QUICK, run="r", progress=False, device="cpu")
        assert set(res.preprocess.computed.values()) == {0} and res.train.reused
        assert res.metrics == before["run"]
        assert read_manifest(out).preprocess_config.features.radius_m == 30.0
    else:
        raise AssertionError(command)


def test_predict_with_a_work_folder_reads_the_checkpoints_variant(chain, tmp_path):
    """``predict --work-dir``: a work folder preprocessed with other options in between gives the same file."""
    raw, base, _ = chain
    ck, work = base / "runs" / "r" / "best.pt", tmp_path / "work"
    first = run_predict(ck, raw, tmp_path / "a.parquet", work_dir=work, workers=1, progress=False, device="cpu")
    run_preprocess("ngsim", raw, work, AT_20, workers=1, progress=False)
    again = run_predict(ck, raw, tmp_path / "b.parquet", work_dir=work, workers=1, progress=False, device="cpu")
    assert first.rows == again.rows > 0
    assert pl.read_parquet(first.path).equals(pl.read_parquet(again.path))


def test_a_checkpoint_without_its_options_is_read_with_its_variants(chain, tmp_path):
    """``predict`` on a checkpoint from before the options were recorded: its own variant's, not the current."""
    raw, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    run_preprocess("ngsim", raw, out, AT_20, workers=1, progress=False)
    path = out / "runs" / "r" / "best.pt"
    ck = torch.load(path, weights_only=False)
    want = {k: ck[k] for k in ("preprocess_config", "feature_stats")}
    torch.save({k: v for k, v in ck.items() if k not in want}, path)
    _, got = load_for_predict(path)
    assert got["preprocess_config"]["features"]["radius_m"] == 30.0
    assert {k: got[k] for k in want} == want


def test_a_folder_from_before_variants_keeps_its_runs_data_when_preprocessed_again(chain, tmp_path):
    """A folder written before variants were recorded (manifest.json only): preprocessing it with another
    option records the earlier manifest as a variant first, so its run is still scored on its own data."""
    raw, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    want = evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics
    shutil.rmtree(out / "variants")
    run_preprocess("ngsim", raw, out, AT_20, workers=1, progress=False)
    assert len(read_variants(out)) == 2 and not verify(out)
    assert evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics == want


def test_run_with_other_options_is_refused_before_it_preprocesses(chain, tmp_path):
    """``mftraj run ... --run r --radius-m 25`` on a folder whose ``r`` was trained at 30 m: refused in one
    line naming the option, and nothing preprocessed (no new variant, the folder's manifest unchanged)."""
    raw, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    variants, manifest = sorted(p.name for p in (out / "variants").iterdir()), (out / "manifest.json").read_bytes()
    with pytest.raises(ConfigError, match=r"features.radius_m: 30.0 -> 25.0"):
        run_chain("ngsim", raw, out, AT_25, SMALL, QUICK, run="r", progress=False, device="cpu")
    r = CliRunner().invoke(app, ["run", "ngsim", str(raw), str(out), "--run", "r", "--radius-m", "25", "--stride", "15",
                                 "--no-progress", "--device", "cpu"])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1 and "features.radius_m: 30.0 -> 25.0" in lines[0], r.output
    assert sorted(p.name for p in (out / "variants").iterdir()) == variants
    assert (out / "manifest.json").read_bytes() == manifest


def test_a_run_whose_variant_is_gone_is_refused_in_one_line(chain, tmp_path):
    raw, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    run_preprocess("ngsim", raw, out, AT_20, workers=1, progress=False)
    shutil.rmtree(out / "variants")  # as a folder written before variants were kept: only the current one
    r = CliRunner().invoke(app, ["evaluate", str(out), "--run", "r", "--split", "val", "--no-progress"])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert lines[0].startswith(f"error: {out / 'runs' / 'r'}: trained on data") and "radius_m: 30.0 -> 20.0" in lines[0]


def test_a_checkpoint_without_statistics_is_standardised_with_its_variants(chain, tmp_path):
    """Checkpoints from before the statistics were recorded: their variant's, the same numbers."""
    raw, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    want = evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics
    run_preprocess("ngsim", raw, out, AT_20, workers=1, progress=False)
    path = out / "runs" / "r" / "best.pt"
    ck = torch.load(path, weights_only=False)
    torch.save({k: v for k, v in ck.items() if k != "feature_stats"}, path)
    assert evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics == want


def test_info_lists_the_variants_and_clean_removes_the_unused_ones(chain, tmp_path, monkeypatch):
    raw, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    run_preprocess("ngsim", raw, out, AT_25, workers=1, progress=False)
    run_preprocess("ngsim", raw, out, AT_20, workers=1, progress=False)  # current: 20 m
    rows = {v["options"][0] if v["options"] else "current": v for v in folder_variants(out)}
    assert set(rows) == {"current", "features.radius_m: 20.0 -> 25.0", "features.radius_m: 20.0 -> 30.0"}
    assert sorted(rows["features.radius_m: 20.0 -> 30.0"]["runs"]) == ["ablation-F", "r"]
    assert rows["current"]["current"] and not rows["current"]["runs"]
    assert all(v["size"] >= v["own"] > 0 for v in rows.values())
    text = format_info(folder_info(out))
    assert "data variants" in text and "ablation-F, r" in text and "features.radius_m: 20.0 -> 25.0" in text

    dry = CliRunner().invoke(app, ["clean", str(out), "--dry-run"])
    assert dry.exit_code == 0 and "would remove variant" in dry.output and "radius_m: 20.0 -> 25.0" in dry.output
    assert len(read_variants(out)) == 3  # nothing removed

    # killed between the record and the files: the variant is gone whole, no record lists a missing file
    def killed(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(manifest_module, "collect_garbage", killed)
    with pytest.raises(KeyboardInterrupt):
        clean_folder(out)
    monkeypatch.undo()
    assert len(read_variants(out)) == 2
    assert all(c.path(out, st).exists() for m in read_variants(out).values() for c in m.chunks for st in c.outputs)

    r = CliRunner().invoke(app, ["clean", str(out)])
    assert r.exit_code == 0, r.output
    listed = {c.path(out, st) for m in read_variants(out).values() for c in m.chunks for st in c.outputs}
    on_disk = {p for st in ("parsed", "tracks", "features", "samples") for p in (out / st).glob("*.parquet")}
    assert on_disk == listed and not verify(out)  # the orphans of the killed clean are gone too
    # the run's variant is kept: evaluate reads it, and switching back to it computes nothing
    assert evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics["n_samples"] > 0
    assert set(run_preprocess("ngsim", raw, out, TINY, workers=1, progress=False).computed.values()) == {0}


def test_reports_of_two_splits_are_both_kept(chain, tmp_path):
    """Section 2: a report folder is named by everything that changes its numbers; val then test keeps both."""
    _, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    cli = CliRunner()
    for split in ("val", "test"):
        for args in (["--run", "r"], [], ["--baseline", "cv"]):
            r = cli.invoke(app, ["evaluate", str(out), *args, "--split", split, "--no-progress", "--device", "cpu"])
            assert r.exit_code == 0, r.output
        run_robustness(out, "r", drops=(0,), split=split, progress=False, device="cpu")
        run_plot(out, "r", n=1, split=split, device="cpu")
        run_ablation(out, QUICK, ("F",), model_cfg=SMALL, split=split, progress=False, device="cpu")  # runs reused
    for split in ("val", "test"):
        for name in (f"r-best-{split}", f"baselines-{split}", f"baseline-cv-{split}"):
            assert _metrics(out / "eval" / name)["split"] == split, name
        table = json.loads((out / "robustness" / f"r-best-{split}-random-seed0-drops0" / "robustness.json").read_text())
        assert table["split"] == split
        assert (out / "plots" / f"r-best-{split}-worst1" / "contact.png").exists()
        assert json.loads((out / "ablation" / f"best-{split}-F" / "ablation.json").read_text())["split"] == split
    hidden = evaluate_run(out, "r", split="val", hide=("features",), progress=False, device="cpu")
    brier = evaluate_run(out, "r", split="val", probabilities="brier", progress=False, device="cpu")
    assert (hidden.folder.name, brier.folder.name) == ("r-best-val-no-features", "r-best-val-brier")
    assert _metrics(out / "eval" / "r-best-val")["probabilities"] == "given"  # neither overwrote the plain one


def test_robustness_per_level_reuses_its_base_run(chain, tmp_path):
    """Section 5: with the base run present, level 0 is that run as it is (not retrained, not refused when
    --epochs differs from its own), and the other levels train from its configs."""
    _, base, _ = chain
    out = shutil.copytree(base, tmp_path / "out")
    want = evaluate_run(out, "r", split="val", progress=False, device="cpu").metrics
    before = (out / "runs" / "r" / "last.pt").read_bytes()
    r = CliRunner().invoke(app, ["robustness", str(out), "--run", "r", "--train-per-level", "--drops", "0,2",
                                 "--epochs", "2", "--split", "val", "--no-progress", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    table = json.loads((out / "robustness" / "r-best-val-random-seed0-drops0-2-per-level" / "robustness.json").read_text())
    row0, row2 = table["rows"]
    assert row0["folder"] == "." and row0["model_minADE"] == want["minADE"]  # the base run itself
    assert (out / "runs" / "r" / "last.pt").read_bytes() == before  # untouched
    base_rec = json.loads((out / "runs" / "r" / "config.json").read_text())
    level = json.loads((out / row2["folder"] / "runs" / "r" / "config.json").read_text())
    assert level["model_config"] == base_rec["model_config"] and level["train_config"]["epochs"] == 2
    assert {k: v for k, v in level["train_config"].items() if k != "epochs"} == {
        k: v for k, v in base_rec["train_config"].items() if k != "epochs"}
    assert level["data_key"] != base_rec["data_key"]
