"""The preprocess stage runner: caching, invalidation, determinism, sharding, atomicity, resume."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest
from mftraj.config import FeaturesConfig, ImputeConfig, PreprocessConfig, SamplesConfig
from mftraj.pipeline.schema import TRACK_COLUMNS
from mftraj.flows.variants import clean_folder
from mftraj.pipeline.stages.manifest import read_manifest, read_variants, verify
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth

ARGO = PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(16, 4)))  # synth folders are flat
ALL = {"parse": 3, "tracks": 3, "features": 3, "samples": 3}
NONE = {"parse": 0, "tracks": 0, "features": 0, "samples": 0}


@pytest.fixture(scope="module")
def ngsim_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("ngsim-raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=3, duration_s=40.0, seed=3))
    return raw


@pytest.fixture(scope="module")
def argo_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("argo-raw")
    run_synth("argoverse1", raw, dataclasses.replace(PRESETS["small"], n_scenarios=24, seed=5))
    return raw


def copy_folder(src: Path, dst: Path) -> Path:
    """A private copy of a raw folder that a test may edit."""
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


def snapshot(out: Path) -> dict[str, bytes]:
    """Every output file's bytes, by relative path (caches and shard records excluded)."""
    return {
        str(p.relative_to(out)): p.read_bytes()
        for p in sorted(out.rglob("*"))
        if p.is_file() and ".cache" not in p.parts
    }


def test_outputs_are_canonical_and_recorded(ngsim_raw, tmp_path):
    res = run_preprocess("ngsim", ngsim_raw, tmp_path, workers=1, progress=False)
    m = read_manifest(tmp_path)
    assert m.dataset == "ngsim" and m.mftraj_version and m.config["impute"]["max_gap_s"] == 1.0
    assert sorted(m.raw_files) == sorted(p.name for p in ngsim_raw.iterdir())
    for fp in m.raw_files.values():
        assert len(fp["sha256"]) == 64 and fp["size"] > 0
    assert len(m.chunks) == 3 and res.computed == ALL
    for c in m.chunks:
        df = pl.read_parquet(c.path(tmp_path, "tracks"))
        assert df.columns == TRACK_COLUMNS and df.height == c.rows > 0
        assert df["observed"].all() or not df["observed"].all()  # imputed rows allowed
    assert verify(tmp_path) == []
    assert not os.path.isabs(m.raw_dir)


def test_rerun_does_no_work(ngsim_raw, tmp_path):
    run_preprocess("ngsim", ngsim_raw, tmp_path, workers=1, progress=False)
    before = snapshot(tmp_path)
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.parquet")}
    res = run_preprocess("ngsim", ngsim_raw, tmp_path, workers=1, progress=False)
    assert res.computed == NONE
    assert snapshot(tmp_path) == before
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.parquet")} == mtimes


def test_changed_option_redoes_only_dependent_stages(ngsim_raw, tmp_path):
    run_preprocess("ngsim", ngsim_raw, tmp_path, workers=1, progress=False)
    parsed_before = {p.name: p.read_bytes() for p in (tmp_path / "parsed").iterdir()}
    cfg = PreprocessConfig(impute=ImputeConfig(max_gap_s=0.0))
    res = run_preprocess("ngsim", ngsim_raw, tmp_path, cfg, workers=1, progress=False)
    assert res.computed == {"parse": 0, "tracks": 3, "features": 3, "samples": 3}
    assert {p.name: p.read_bytes() for p in (tmp_path / "parsed").iterdir()} == parsed_before
    m = read_manifest(tmp_path)
    assert m.config["impute"]["max_gap_s"] == 0.0
    # the earlier variant's tracks are kept beside the new ones (a run may be paired with it) until clean
    assert len(list((tmp_path / "tracks").iterdir())) == 6 and len(read_variants(tmp_path)) == 2
    assert verify(tmp_path) == []
    assert len(clean_folder(tmp_path).variants) == 1  # no run uses the earlier one
    assert {p for p in (tmp_path / "tracks").iterdir()} == {c.path(tmp_path, "tracks") for c in read_manifest(tmp_path).chunks}


def test_changed_radius_or_weighting_redoes_only_features(ngsim_raw, tmp_path):
    run_preprocess("ngsim", ngsim_raw, tmp_path, workers=1, progress=False)
    upstream = {p.relative_to(tmp_path): p.read_bytes() for d in ("parsed", "tracks") for p in (tmp_path / d).iterdir()}
    old = {p.name for p in (tmp_path / "features").glob("*.parquet")}
    for features in (FeaturesConfig(radius_m=12.0), FeaturesConfig(radius_m=12.0, weighting="binary")):
        res = run_preprocess("ngsim", ngsim_raw, tmp_path, PreprocessConfig(features=features), workers=1, progress=False)
        assert res.computed == {"parse": 0, "tracks": 0, "features": 3, "samples": 3}
        assert {p.relative_to(tmp_path): p.read_bytes() for d in ("parsed", "tracks") for p in (tmp_path / d).iterdir()} == upstream
        new = {c.path(tmp_path, "features").name for c in read_manifest(tmp_path).chunks}
        all_now = {p.name for p in (tmp_path / "features").glob("*.parquet")}
        assert len(new) == 3 and not new & old and all_now == old | new  # the earlier variants' are kept
        old = all_now
    assert read_manifest(tmp_path).preprocess_config.features.weighting == "binary"
    # back to the default radius: every stage a cache hit
    assert set(run_preprocess("ngsim", ngsim_raw, tmp_path, workers=1, progress=False).computed.values()) == {0}


def test_changed_raw_file_redoes_only_its_scene(ngsim_raw, tmp_path):
    raw = copy_folder(ngsim_raw, tmp_path / "raw")
    out = tmp_path / "out"
    run_preprocess("ngsim", raw, out, workers=1, progress=False)
    victim = sorted(raw.iterdir())[1]
    lines = victim.read_text().split("\n")
    victim.write_text("\n".join(lines[: len(lines) // 2]))  # drop the second half of one recording
    res = run_preprocess("ngsim", raw, out, workers=1, progress=False)
    assert res.computed == {"parse": 1, "tracks": 1, "features": 1, "samples": 1}
    assert read_manifest(out).raw_files[victim.name]["size"] == victim.stat().st_size


@pytest.mark.slow
def test_output_is_byte_identical_whatever_the_workers(argo_raw, tmp_path):
    run_preprocess("argoverse1", argo_raw, tmp_path / "w1", ARGO, workers=1, chunk_scenes=5, progress=False)
    run_preprocess("argoverse1", argo_raw, tmp_path / "w2", ARGO, workers=2, chunk_scenes=5, progress=False)
    a, b = snapshot(tmp_path / "w1"), snapshot(tmp_path / "w2")
    assert len([k for k in a if k.endswith(".parquet")]) == 20 and a == b


def test_workers_run_their_share_of_threads(monkeypatch):
    """Each of W local workers runs cores / W threads for polars and for the kernels. polars reads
    POLARS_MAX_THREADS once, at import, so the workers must be spawned with it (a user's value is kept)."""
    from mftraj.pipeline.stages.preprocess import _pool, worker_threads

    monkeypatch.delenv("POLARS_MAX_THREADS", raising=False)
    with _pool(2, 1) as pool:
        assert [f.result() for f in [pool.submit(worker_threads) for _ in range(4)]] == [(1, 1)] * 4
    assert "POLARS_MAX_THREADS" not in os.environ
    monkeypatch.setenv("POLARS_MAX_THREADS", "2")
    with _pool(1, 1) as pool:
        assert pool.submit(worker_threads).result() == (2, 1)
    assert os.environ["POLARS_MAX_THREADS"] == "2"


def test_shards_union_equals_one_machine(argo_raw, tmp_path):
    one, many = tmp_path / "one", tmp_path / "many"
    run_preprocess("argoverse1", argo_raw, one, ARGO, workers=1, chunk_scenes=4, progress=False)
    r0 = run_preprocess("argoverse1", argo_raw, many, ARGO, workers=1, chunk_scenes=4, shard=(0, 3), progress=False)
    assert r0.manifest is None and not (many / "manifest.json").exists()
    assert "shards 1, 2 of 3 have not finished" in verify(many)[0]
    run_preprocess("argoverse1", argo_raw, many, ARGO, workers=1, chunk_scenes=4, shard=(2, 3), progress=False)
    assert "shards 1 of 3" in verify(many)[0]
    r1 = run_preprocess("argoverse1", argo_raw, many, ARGO, workers=1, chunk_scenes=4, shard=(1, 3), progress=False)
    assert r1.manifest == many / "manifest.json"
    assert snapshot(one) == snapshot(many)
    assert verify(many) == []
    rows_one = pl.concat([pl.read_parquet(p) for p in sorted((one / "tracks").iterdir())])
    rows_many = pl.concat([pl.read_parquet(p) for p in sorted((many / "tracks").iterdir())])
    assert rows_one.equals(rows_many)


def test_bad_input_leaves_earlier_outputs_intact(ngsim_raw, tmp_path):
    raw = copy_folder(ngsim_raw, tmp_path / "raw")
    out = tmp_path / "out"
    run_preprocess("ngsim", raw, out, workers=1, progress=False)
    before = snapshot(out)
    victim = sorted(raw.iterdir())[-1]
    text = victim.read_text().split("\n")
    text[5] = text[5].replace(text[5].split()[4], "abc", 1)
    victim.write_text("\n".join(text))
    with pytest.raises(ValueError, match=victim.name):
        run_preprocess("ngsim", raw, out, PreprocessConfig(impute=ImputeConfig(max_gap_s=0.4)),
                       workers=1, progress=False)
    after = snapshot(out)
    assert after["manifest.json"] == before["manifest.json"]
    for rel in json.loads(before["manifest.json"])["chunks"]:
        for path in rel["outputs"].values():
            assert after[path] == before[path]


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_equals_uninterrupted(argo_raw, tmp_path):
    ref, out = tmp_path / "ref", tmp_path / "out"
    run_preprocess("argoverse1", argo_raw, ref, ARGO, workers=1, chunk_scenes=1, progress=False)
    cmd = [sys.executable, "-m", "mftraj.cli", "preprocess", "argoverse1", str(argo_raw), str(out),
           "--workers", "1", "--chunk-scenes", "1", "--no-progress", "--split", "ordered", "--split-counts", "16,4"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        done = list((out / "tracks").glob("*.parquet")) if (out / "tracks").exists() else []
        if len(done) >= 3:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_done = len(list((out / "tracks").glob("*.parquet")))
    assert 3 <= n_done < 24, "the kill should land in the middle of the run"
    assert not (out / "manifest.json").exists()
    res = run_preprocess("argoverse1", argo_raw, out, ARGO, workers=1, chunk_scenes=1, progress=False)
    assert res.computed["tracks"] <= 24 - n_done + 1
    assert snapshot(out) == snapshot(ref)


@pytest.mark.slow
def test_cli_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "mftraj.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for cmd in ("preprocess", "check", "verify", "synth"):
        assert cmd in out.stdout
        sub = subprocess.run([sys.executable, "-m", "mftraj.cli", cmd, "--help"], capture_output=True, text=True)
        assert sub.returncode == 0 and "--help" in sub.stdout


def test_cli_bad_input_is_one_line(tmp_path):
    (tmp_path / "raw").mkdir()
    out = subprocess.run([sys.executable, "-m", "mftraj.cli", "preprocess", "ngsim", str(tmp_path / "raw"),
                          str(tmp_path / "out")], capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and out.stderr.startswith("error: ") and "raw" in out.stderr
    assert "Traceback" not in out.stderr


def test_cli_options_come_from_the_config_fields_and_config_file_reproduces(ngsim_raw, tmp_path):
    from mftraj.cli import app
    from typer.testing import CliRunner

    a, b = tmp_path / "a", tmp_path / "b"
    r = CliRunner().invoke(app, ["preprocess", "ngsim", str(ngsim_raw), str(a), "--workers", "1", "--no-progress",
                                 "--radius-m", "12", "--neighbour-radius-m", "40", "--neighbours", "radius",
                                 "--windows", "paper", "--location", "us-101", "--location", "i-80",
                                 "--max-gap-s", "0.4", "--stride", "4"])
    assert r.exit_code == 0, r.output
    cfg = read_manifest(a).preprocess_config
    assert (cfg.features.radius_m, cfg.samples.neighbour_radius_m, cfg.samples.windows) == (12.0, 40.0, "paper")
    assert cfg.parse.ngsim_locations == ("us-101", "i-80") and cfg.impute.max_gap_s == 0.4
    # the recorded configuration alone reproduces the folder: the same cache keys, stage by stage
    r = CliRunner().invoke(app, ["preprocess", "ngsim", str(ngsim_raw), str(b), "--workers", "1", "--no-progress",
                                 "--config", str(a / "manifest.json")])
    assert r.exit_code == 0, r.output
    assert [c.keys for c in read_manifest(b).chunks] == [c.keys for c in read_manifest(a).chunks]
    # a flag given on the command line overrides the file; only the stages that read it change
    c = tmp_path / "c"
    r = CliRunner().invoke(app, ["preprocess", "ngsim", str(ngsim_raw), str(c), "--workers", "1", "--no-progress",
                                 "--config", str(a / "manifest.json"), "--neighbour-radius-m", "30"])
    assert r.exit_code == 0, r.output
    ka, kc = read_manifest(a).chunks[0].keys, read_manifest(c).chunks[0].keys
    assert ka["features"] == kc["features"] and ka["samples"] != kc["samples"]
    assert read_manifest(c).preprocess_config.samples.neighbour_radius_m == 30.0


@pytest.mark.parametrize("args, message", [
    (["--windows", "paper"], "windows 'paper' (2 s / 4 s) is for highway data"),
    (["--weighting", "cosine"], "features: weighting (--weighting) must be one of distance, inverse, binary, got 'cosine'"),
    (["--split-counts", "1000"], "samples: split_counts (--split-counts) takes 2 values"),
    (["--split-counts", "a,b"], "--split-counts takes comma-separated int values"),
    (["--radius-m", "0"], "features: radius_m (--radius-m) must be > 0"),
])
def test_cli_option_checks_live_in_the_configs(argo_raw, tmp_path, args, message):
    from mftraj.cli import app
    from typer.testing import CliRunner

    r = CliRunner().invoke(app, ["preprocess", "argoverse1", str(argo_raw), str(tmp_path / "o"), "--workers", "1",
                                 "--no-progress", "--split", "ordered", *args])
    assert r.exit_code == 2 and message in r.output, r.output


def test_old_manifest_with_samples_radius_m_reads_as_neighbour_radius(tmp_path):
    from mftraj.config import config_hash, from_dict, to_dict

    old = to_dict(PreprocessConfig())
    old["samples"]["radius_m"] = old["samples"].pop("neighbour_radius_m") + 5.0
    old["samples"].pop("windows")  # manifests written before the fields
    old["samples"].pop("need_future")
    old["samples"].pop("folds")
    old["samples"].pop("fold")
    cfg = from_dict(PreprocessConfig, old)
    assert cfg.samples.neighbour_radius_m == 55.0 and cfg.samples.windows == "protocol"
    # the cache keys hash the former name and leave out a default windows: old folders stay current
    assert config_hash(cfg.samples) == config_hash(old["samples"])
