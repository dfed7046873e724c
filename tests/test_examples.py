"""The examples of docs/ run as they are, so that they never go stale."""

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest
from conftest import SHARED_DATA, require_real
from mftraj.config import PreprocessConfig, SamplesConfig
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"
AV2_REAL = SHARED_DATA / "argoverse2-scenario"


@pytest.mark.slow
def test_own_model_example_trains_and_prints_its_table_beside_the_baselines(tmp_path):
    run_synth("ngsim", tmp_path / "raw", dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=4))
    run_preprocess("ngsim", tmp_path / "raw", tmp_path / "out", PreprocessConfig(samples=SamplesConfig(stride=15)),
                   workers=1, progress=False)
    res = subprocess.run([sys.executable, str(EXAMPLES / "own_model.py"), str(tmp_path / "out")], capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    rows = {line.split("|")[1].strip(): line for line in res.stdout.splitlines() if line.startswith("| ")}
    assert {"own", "baseline_cv", "baseline_linear", "baseline_linear_features"} <= rows.keys()
    assert "minFDE (m)" in rows["predictor"] and "RMSE 5s (m)" in rows["predictor"]
    assert "own: linear minus model minFDE" in res.stdout and "paired bootstrap 95 % interval" in res.stdout


def _example(name: str, *args, timeout: int = 600) -> subprocess.CompletedProcess:
    res = subprocess.run([sys.executable, str(EXAMPLES / name), *map(str, args)], capture_output=True, text=True,
                         timeout=timeout, env={**os.environ, "MPLBACKEND": "Agg"})
    assert res.returncode == 0, res.stderr[-3000:]
    return res


@pytest.fixture(scope="module")
def small_out(tmp_path_factory):
    root = tmp_path_factory.mktemp("examples")
    run_synth("ngsim", root / "raw", dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=4))
    run_preprocess("ngsim", root / "raw", root / "out", PreprocessConfig(samples=SamplesConfig(stride=15)),
                   workers=1, progress=False)
    return root / "out"


def test_every_example_is_short_and_run_here():
    tested = set(re.findall(r'"(\w+\.py)"', Path(__file__).read_text()))
    for path in EXAMPLES.glob("*.py"):
        assert len(path.read_text().splitlines()) <= 60, f"{path.name}: an example stays under ~60 lines"
        assert path.name in tested, f"{path.name} is run by no test here"


@pytest.mark.slow
def test_seed_tables_example_prints_means_spreads_and_intervals(small_out):
    res = _example("seed_tables.py", small_out, "--seeds", "2", "--epochs", "1", "--minutes", "0.01", "--small")
    tables = res.stdout.split("| model | variant |")
    assert len(tables) == 2 and "seeds 0-1 (mean ± sd over the 2)" in res.stdout
    rows = [line for line in res.stdout.splitlines() if line.startswith(("| A |", "| F |"))]
    assert len(rows) == 2 and all(line.count("±") == 3 and "[" in line for line in rows)
    levels = [line for line in res.stdout.splitlines() if re.match(r"\| [035] \|", line)]
    assert len(levels) == 3 and all(line.count("±") == 3 for line in levels)
    assert "ablation-F, ablation-F-s1" in res.stdout


@pytest.mark.slow
def test_feature_study_example_draws_one_scene(small_out, tmp_path):
    res = _example("feature_study.py", small_out, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 20_000 and "frames of agent" in res.stdout


@pytest.mark.slow
def test_av2_predictions_example_scores_six_modes_against_the_annotations(tmp_path):
    require_real(AV2_REAL)
    res = _example("av2_predictions.py", AV2_REAL, tmp_path / "work", "--minutes", "0.05")
    assert "1 focal track, 6 modes of 60 steps (360 rows)" in res.stdout
    assert "minFDE_k6" in res.stdout and "test split" in res.stdout
    table = pl.read_parquet(tmp_path / "work" / "test_predictions.parquet")
    assert table.height == 360 and table["mode"].n_unique() == 6
