"""Real releases are imperfect: focal tracks with dropped steps are imputed (history) and masked
(future) end to end; a scenario that cannot be used is a one-line error naming its file, or with
``skip_bad`` a recorded skip that ``verify`` and ``info`` list; extra columns are ignored and named
once in the manifest; a degenerate Argoverse 2 file names itself."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from conftest import ARGO_REAL
from mftraj.cli import app
from mftraj.config import ImputeConfig, ModelConfig, ParseConfig, PreprocessConfig, SamplesConfig
from mftraj.model.metrics import l2_errors, min_ade_fde
from mftraj.model.model import MFTraj
from mftraj.model.reader import ShardReader
from mftraj.pipeline.schema import InputError
from mftraj.pipeline.stages.manifest import read_manifest
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth.argoverse2 import write_argoverse2
from typer.testing import CliRunner

AV1_ORDERED = PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(0, 1)))


def _av2(root: Path, n: int = 4, seed: int = 1) -> list[Path]:
    write_argoverse2(root, n, seed=seed, split_shares=(0.0, 1.0, 0.0))
    return sorted(root.rglob("scenario_*.parquet"))


def _edit(path: Path, keep=None, **columns) -> None:
    t = pq.read_table(path)
    if keep is not None:
        t = t.filter(pa.array(keep(t)))
    for name, values in columns.items():
        arr = pa.array(values(t))
        t = t.set_column(t.schema.get_field_index(name), name, arr) if name in t.column_names else t.append_column(name, arr)
    pq.write_table(t, path)


def _focal(t: pa.Table) -> np.ndarray:
    return t.column("object_category").to_numpy() == 3


def _steps(t: pa.Table) -> np.ndarray:
    return t.column("timestep").to_numpy()


# ------------------------------------------------------------------------------ imputed and masked


def test_focal_track_with_dropped_steps_is_imputed_and_masked(tmp_path):
    files = _av2(tmp_path / "raw", n=2)
    hist_gap, long_gap, fut_gap = [10, 11, 12], list(range(20, 36)), [60, 75, 109]
    _edit(files[0], keep=lambda t: ~(_focal(t) & np.isin(_steps(t), hist_gap + long_gap + fut_gap)))
    out = tmp_path / "out"
    run_preprocess("argoverse2", tmp_path / "raw", out, PreprocessConfig(), workers=1, progress=False)
    m = read_manifest(out)
    scene = files[0].parent.name
    stats = m.chunks[0].scenes[scene]
    assert stats["focal_steps_imputed"] == len(hist_gap) + len(long_gap)  # recorded, not silent
    r = ShardReader(out)
    tracks = r.chunk_tables("tracks")
    focal = tracks.filter((pl.col("scene") == scene) & (pl.col("role") == "focal"))
    filled = focal.filter(~pl.col("observed"))
    # the short gaps are bridged under max_gap_s (1 s = 10 steps); the 16-step gap splits the track
    assert set(filled["frame"]) == {10, 11, 12, 60, 75} and set(focal["segment"]) == {0, 1}
    samples = r.chunk_tables("samples")
    i = samples.with_row_index("i").filter(pl.col("scene") == scene)["i"][0]
    b = r.batch(np.array([i, 1 - i]))
    # history: the bridged steps are visible (their next observation is before t = 49), the long gap is not
    np.testing.assert_array_equal(np.flatnonzero(~b["mask"][0, 0]), np.array(long_gap))
    # future: the missing steps are masked, the rest observed; the other scenario's future is whole
    np.testing.assert_array_equal(np.flatnonzero(~b["fut_mask"][0]), np.array(fut_gap) - 50)
    assert b["fut_mask"][1].all()
    # metrics and the loss read only the observed steps: garbage under the mask changes neither
    pred = np.zeros((2, 1, 60, 2))
    fut2 = b["fut"].copy()
    fut2[~b["fut_mask"]] = 1e6
    a1 = min_ade_fde(l2_errors(pred, b["fut"]), b["fut_mask"])
    a2 = min_ade_fde(l2_errors(pred, fut2), b["fut_mask"])
    assert a1 == a2 and a1["n_scored"] == 1  # FDE needs the last step: only the whole future is scored
    model = MFTraj(ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4,
                               d_ff=32, gn_groups=4, future_steps=60, history_steps=50)).eval()
    torch.manual_seed(0)
    with torch.no_grad():
        o = model(b)
        l1, _ = model.loss(b, o)
        l2, _ = model.loss({**b, "fut": fut2}, o)
    assert torch.equal(l1, l2)


# ------------------------------------------------------------------------------ degenerate files


def test_degenerate_argoverse2_files_name_themselves(tmp_path):
    """A zero-row scenario file gave ``error: cannot concat empty list``."""
    files = _av2(tmp_path / "raw", n=3)
    _edit(files[1], keep=lambda t: np.zeros(t.num_rows, bool))
    res = CliRunner().invoke(app, ["preprocess", "av2", str(tmp_path / "raw"), str(tmp_path / "out"), "--workers", "1",
                                   "--no-progress"])
    assert res.exit_code != 0 and "cannot concat" not in res.output
    assert f"error: {files[1]}: no rows" in res.output and len(res.output.strip().splitlines()) == 1


def test_focal_track_not_observed_at_t_is_an_error_naming_the_file(tmp_path):
    files = _av2(tmp_path / "raw", n=1)
    _edit(files[0], keep=lambda t: ~(_focal(t) & (_steps(t) == 49)))
    with pytest.raises(InputError, match="has no row at timestep 49, the prediction time") as e:
        run_preprocess("argoverse2", tmp_path / "raw", tmp_path / "out", workers=1, progress=False)
    assert str(e.value).startswith(str(files[0]))


def test_argoverse1_agent_not_observed_at_t_is_an_error_naming_the_file(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    f = sorted(ARGO_REAL.glob("*.csv"))[0]
    df = pl.read_csv(f, schema_overrides={"TIMESTAMP": pl.Float64})
    t19 = df["TIMESTAMP"].unique().sort()[19]
    df.filter(~((pl.col("OBJECT_TYPE") == "AGENT") & (pl.col("TIMESTAMP") == t19))).write_csv(raw / f.name)
    with pytest.raises(InputError, match="the AGENT has no row at step 19") as e:
        run_preprocess("argoverse1", raw, tmp_path / "out", AV1_ORDERED, workers=1, progress=False)
    assert str(e.value).startswith(str(raw / f.name))


# ------------------------------------------------------------------------------ --skip-bad


def _broken_av2(root: Path) -> tuple[list[Path], dict[str, str]]:
    files = _av2(root, n=6, seed=2)
    _edit(files[1], keep=lambda t: np.zeros(t.num_rows, bool))
    _edit(files[3], position_x=lambda t: np.where(np.arange(t.num_rows) == 5, np.nan, t.column("position_x").to_numpy()))
    _edit(files[4], keep=lambda t: ~(_focal(t) & (_steps(t) == 49)))
    return files, {files[1].parent.name: "no rows", files[3].parent.name: "row 5, column position_x: nan",
                   files[4].parent.name: "has no row at timestep 49"}


@pytest.mark.parametrize("chunk_scenes", [64, 1])  # one chunk with good and bad scenes; chunks of one (all bad)
def test_skip_bad_records_every_skipped_scenario(tmp_path, chunk_scenes):
    files, bad = _broken_av2(tmp_path / "raw")
    out = tmp_path / "out"
    runner = CliRunner()
    args = ["preprocess", "av2", str(tmp_path / "raw"), str(out), "--workers", "1", "--no-progress",
            "--chunk-scenes", str(chunk_scenes)]
    res = runner.invoke(app, args)  # by default: the first bad file's one-line error
    assert res.exit_code != 0 and res.output.startswith(f"error: {files[1]}: no rows"), res.output
    res = runner.invoke(app, [*args, "--skip-bad"])
    assert res.exit_code == 0, res.output
    assert "skipped 3 of the 6 scenes as unusable (--skip-bad)" in res.output
    m = read_manifest(out)
    assert sorted(m.skipped) == sorted(bad)
    for name, why in bad.items():
        rec = m.skipped[name]
        assert why in rec["reason"] and rec["files"] == [f"val/{name}/scenario_{name}.parquet"]
        assert str(tmp_path) not in rec["reason"]  # relative to the raw folder, as the manifest's paths are
    r = ShardReader(out)
    assert r.n_samples == 3 and set(r.chunk_tables("samples")["scene"]) == {f.parent.name for f in files} - set(bad)
    said = {"verify": f"{out}: 3 scenes skipped as unusable (--skip-bad):", "info": "skipped scenes (3, --skip-bad):"}
    for cmd, line in said.items():  # each command's own line, not either one
        res = runner.invoke(app, [cmd, str(out)])
        assert res.exit_code == 0, res.output
        assert line in res.output.splitlines(), res.output
        for name, why in bad.items():
            assert any(name in line and why in line for line in res.output.splitlines()), (cmd, name)
    # a rerun reuses every chunk and records the same skips (the reasons live in the parse files)
    again = run_preprocess("argoverse2", tmp_path / "raw", out, PreprocessConfig(parse=ParseConfig(skip_bad=True)),
                           workers=1, progress=False, chunk_scenes=chunk_scenes)
    assert set(again.computed.values()) == {0} and sorted(again.skipped) == sorted(bad)
    assert read_manifest(out).skipped == m.skipped


def test_skip_bad_keeps_the_cache_keys_of_clean_folders(tmp_path):
    _av2(tmp_path / "raw", n=2)
    a = run_preprocess("argoverse2", tmp_path / "raw", tmp_path / "a", workers=1, progress=False)
    b = run_preprocess("argoverse2", tmp_path / "raw", tmp_path / "b", PreprocessConfig(parse=ParseConfig(skip_bad=True)),
                       workers=1, progress=False)
    assert not b.skipped and read_manifest(tmp_path / "b").skipped is None
    # a skipping run and a strict one never share a cached parse (a strict rerun must raise)
    assert a.chunks[0].keys["parse"] != b.chunks[0].keys["parse"]
    assert (tmp_path / "a" / "manifest.json").read_text().count("skip") == 0


# ------------------------------------------------------------------------------ extra columns


def test_extra_columns_are_ignored_and_named_once(tmp_path):
    raw1 = tmp_path / "av1"
    raw1.mkdir()
    for f in sorted(ARGO_REAL.glob("*.csv"))[:3]:
        df = pl.read_csv(f, schema_overrides={"TIMESTAMP": pl.Float64, "X": pl.Float64, "Y": pl.Float64})
        df.write_csv(raw1 / f.name)
        df.with_columns(SPEED=pl.lit(1.5), NOTE=pl.lit("")).write_csv(raw1 / f"x{f.name}")
    raw2 = tmp_path / "av2"
    files = _av2(raw2, n=3)
    for p in files[:2]:
        _edit(p, lidar_id=lambda t: np.arange(t.num_rows))
    split = SamplesConfig(split="ordered", split_counts=(0, 6))
    for dataset, raw, cfg, label, cols in (
            ("argoverse1", raw1, PreprocessConfig(samples=split), "Argoverse 1 scenario", ["NOTE", "SPEED"]),
            ("argoverse2", raw2, PreprocessConfig(), "Argoverse 2 scenario", ["lidar_id"])):
        out = tmp_path / f"{dataset}-out"
        run_preprocess(dataset, raw, out, cfg, workers=1, progress=False)
        m = read_manifest(out)
        assert m.ignored_columns == {label: cols}
        text = (out / "manifest.json").read_text()
        assert text.count(f'"{cols[0]}"') == 1  # once in the manifest, not per scene or chunk
        tracks = ShardReader(out).chunk_tables("tracks")
        if dataset == "argoverse1":  # the file with extra columns parses to the same rows as the one without
            for f in sorted(ARGO_REAL.glob("*.csv"))[:3]:
                plain = tracks.filter(pl.col("scene") == f.stem).drop("scene", "source_id")
                extra = tracks.filter(pl.col("scene") == f"x{f.stem}").drop("scene", "source_id")
                assert plain.height > 0 and plain.equals(extra)
        res = CliRunner().invoke(app, ["verify", str(out)])
        assert f"ignored the columns {', '.join(cols)} of the {label} files" in res.output
    # a missing column stays an error
    bad = tmp_path / "bad"
    bad.mkdir()
    f = sorted(ARGO_REAL.glob("*.csv"))[0]
    pl.read_csv(f).drop("CITY_NAME").with_columns(Z=pl.lit(0)).write_csv(bad / f.name)
    with pytest.raises(InputError, match=r"missing columns \['CITY_NAME'\]; extra columns \['Z'\]"):
        run_preprocess("argoverse1", bad, tmp_path / "bad-out", AV1_ORDERED, workers=1, progress=False)



# ------------------------------------------------------------------------------ nothing to score


def test_a_val_scenario_without_a_future_is_said_and_the_table_counts_the_scored(tmp_path, caplog):
    """A test-layout scenario (50 steps, no future) in val/ becomes a sample with nothing to score:
    preprocessing names it in one line, and the report's table says samples 3, scored 2 (its MR
    is over 2), where it said only "samples 3"."""
    from mftraj.model.evaluate import run_evaluate

    files = _av2(tmp_path / "raw", n=3)
    _edit(files[0], keep=lambda t: _steps(t) < 50)  # the focal track's (and every track's) future cut off
    sid = files[0].parent.name
    with caplog.at_level("WARNING", logger="mftraj.pipeline.stages.preprocess"):
        res = run_preprocess("argoverse2", tmp_path / "raw", tmp_path / "out", workers=1, progress=False)
    assert res.no_future == (sid,)
    said = [r.getMessage() for r in caplog.records if "no future to score" in r.getMessage()]
    assert said == [f"1 scenarios of the train/val splits have no future to score (a test-layout file, only the "
                    f"observed steps, outside a test/ folder?): {sid}"]
    m = run_evaluate(tmp_path / "out", split="val", baselines=("cv",), progress=False).metrics
    assert (m["baseline_cv"]["n_samples"], m["baseline_cv"]["n_scored"]) == (3, 2)
    md = (tmp_path / "out" / "eval" / "baselines-val" / "metrics.md").read_text()
    assert "| samples | scored |" in md and next(x for x in md.splitlines() if x.startswith("| baseline_cv |")).endswith(
        "| 3 | 2 |")
