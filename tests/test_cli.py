"""The command line: a bad value is one line ``error: ...`` before any work, whatever the command."""

import dataclasses
from pathlib import Path

import pytest
from mftraj.cli import app
from mftraj.pipeline.stages.preprocess import run_preprocess
from typer.testing import CliRunner

NGSIM_TXT = Path(__file__).resolve().parent / "data" / "ngsim" / "txt"


def files(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    """A preprocessed folder with no runs: what ablate and robustness would train into."""
    out = tmp_path_factory.mktemp("out")
    run_preprocess("ngsim", NGSIM_TXT, out, workers=1, progress=False)
    return out


@pytest.mark.parametrize("option", [["--checkpoint", "bogus"], ["--device", "gpu"]])
@pytest.mark.parametrize("command", ["run", "ablate", "robustness", "plot"])
def test_a_bad_checkpoint_or_device_is_refused_before_any_work(out, tmp_path, command, option):
    fresh = tmp_path / "fresh"  # run's output folder: preprocessing would create it
    args = {"run": ["run", "ngsim", str(NGSIM_TXT), str(fresh), "--epochs", "1"],
            "ablate": ["ablate", str(out), "--epochs", "1", "--variants", "F"],
            "robustness": ["robustness", str(out), "--run", "r", "--train-per-level", "--drops", "0", "--epochs", "1"],
            "plot": ["plot", str(out), "--run", "r"]}[command]
    before = files(out)
    r = CliRunner().invoke(app, [*args, *option])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and option[0] in lines[0], r.output
    assert files(out) == before and not fresh.exists()  # no runs/, no preprocessing output


@pytest.mark.parametrize("args, message", [
    (["evaluate", "{out}", "--baseline", "kalman"], "baseline (--baseline) must be one of cv, linear, linear_features"),
    (["evaluate", "{out}", "--hide", "neighbours"], "--hide needs --run"),
    (["evaluate", "{out}", "--run", "r", "--baseline", "cv"], "--run and --baseline: give one of them"),
    (["evaluate", "{out}", "--run", "r", "--hide", "map"], "hide (--hide) takes neighbours, features; got 'map'"),
    (["evaluate", "{out}", "--split", "dev"], "split (--split) must be one of train, val, test"),
    (["evaluate", "{out}", "--predictions", "p.parquet", "--baseline", "cv"], "--predictions and --baseline: give one"),
    (["plot", "{out}", "--run", "r", "--select", "random"], "select (--select) must be one of worst, best, lane-change"),
    (["plot", "{out}", "--run", "r", "--samples", "1,x"], "--samples takes comma-separated int values"),
    (["robustness", "{out}", "--run", "r", "--drops", "0,-3"], "drops (--drops) must be >= 0"),
    (["robustness", "{out}", "--run", "r", "--pattern", "zigzag"], "pattern (--pattern) must be one of random, burst"),
    (["ablate", "{out}", "--variants", "F,G"], "variants (--variants) takes A, B, C, D, E, F; got 'F,G'"),
    (["ablate", "{out}", "--variants", ","], "variants (--variants) takes A, B, C, D, E, F; got ''"),
    (["preprocess", "ngsim", str(NGSIM_TXT), "{fresh}", "--shard", "2/2"], "--shard 2/2: need 0 <= I < N"),
    (["run", "ngsim", str(NGSIM_TXT), "{fresh}", "--split", "ordered", "--split-counts", "1"], "split_counts"),
    (["synth", "ngsim", "{fresh}", "--preset", "huge"], "preset (--preset) must be one of small, full"),
    (["synth", "av2", "{fresh}", "--scenarios", "0"], "scenarios (--scenarios) must be >= 1"),
])
def test_the_checks_of_the_options_live_in_their_configs(out, tmp_path, args, message):
    fresh = tmp_path / "fresh"
    before = files(out)
    r = CliRunner().invoke(app, [a.format(out=out, fresh=fresh) for a in args])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.output
    assert files(out) == before and not fresh.exists()


def test_option_values_as_before():
    from mftraj.config import AblateConfig
    from mftraj.pipeline.synth import PRESETS, SynthOptions

    assert AblateConfig(variants=("a", "f")).variants == ("A", "F")  # lower case is taken, as before
    # Argoverse 2's own scenario counts per preset, through the same dataset names as the others
    assert SynthOptions().config("av2").n_scenarios == 200 and SynthOptions(preset="full").config("argoverse2").n_scenarios == 2000
    assert SynthOptions().config("argoverse").n_scenarios == PRESETS["small"].n_scenarios
    assert SynthOptions(seed=4, recordings=2).config("ngsim") == dataclasses.replace(PRESETS["small"], seed=4, n_recordings=2)


def test_synth_argoverse2_goes_through_run_synth(tmp_path):
    r = CliRunner().invoke(app, ["synth", "AV2", str(tmp_path / "raw"), "--scenarios", "3", "--seed", "1"])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "raw").rglob("scenario_*.parquet"))) == 3


def test_preprocess_help_names_the_aliases():
    r = CliRunner().invoke(app, ["preprocess", "--help"], terminal_width=200)
    # rich wraps the argument's help at the console's width (80 under pytest, whatever terminal_width
    # says) and boxes it: read the words with the box and the line breaks taken out
    text = " ".join(r.output.replace("\u2502", " ").split())
    assert "argoverse2 (alias av2)" in text and "argoverse1 (alias argoverse, av1)" in text, r.output
