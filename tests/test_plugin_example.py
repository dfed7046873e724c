"""The example plugin of ``docs/examples/plugin`` (``mftraj-trajnet``), end to end through the command line.

CI installs it into the test environment (``.ci/run``, job 2) and sets ``MFTRAJ_REQUIRE_PLUGIN=1``:
these tests then use that installation and fail without it. Elsewhere (a checkout whose venv lacks
it) they install it the way ``importlib.metadata`` sees an installation: a ``*.dist-info`` folder
with the package's own ``entry_points.txt``, read from its ``pyproject.toml``, on ``PYTHONPATH``.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest

PLUGIN = Path(__file__).resolve().parents[1] / "docs" / "examples" / "plugin"
REQUIRE = os.environ.get("MFTRAJ_REQUIRE_PLUGIN", "") not in ("", "0")


def _installed() -> bool:
    return any(ep.name == "trajnet" for ep in importlib.metadata.entry_points(group="mftraj.datasets"))


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict[str, str]:
    """The environment of a process that sees the plugin as installed."""
    if _installed():
        return dict(os.environ)
    if REQUIRE:
        pytest.fail("MFTRAJ_REQUIRE_PLUGIN is set and docs/examples/plugin is not installed", pytrace=False)
    tomllib = pytest.importorskip("tomllib", reason="Python 3.11's tomllib reads the plugin's pyproject.toml")
    meta = tomllib.loads((PLUGIN / "pyproject.toml").read_text())["project"]
    site = tmp_path_factory.mktemp("site")
    info = site / f"{meta['name'].replace('-', '_')}-{meta['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {meta['name']}\nVersion: {meta['version']}\n")
    groups = meta["entry-points"]
    (info / "entry_points.txt").write_text("".join(
        f"[{g}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()) for g, eps in groups.items()))
    path = os.pathsep.join(p for p in (str(PLUGIN), str(site), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path}


def mftraj(env: dict, *args: str, ok: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "mftraj.cli", *map(str, args)], env=env, capture_output=True,
                       text=True, timeout=600)
    if ok:
        assert r.returncode == 0, f"mftraj {' '.join(map(str, args))}: {r.stdout[-1500:]}{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def raw(env, tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("trajnet-raw")
    r = mftraj(env, "synth", "trajnet", raw, "--recordings", "2", "--duration-s", "30", "--seed", "3")
    assert r.stdout.strip() == f"wrote 2 files to {raw}"
    return raw


# a sample every 5th frame, 4 neighbours: the one-epoch training of a ~2M-parameter model stays at a
# few batches on a loaded 2-core machine
PREPROCESS = ["--neighbours", "radius", "--neighbour-radius-m", "10", "--stride", "5", "--max-neighbours", "4",
              "--no-progress", "--workers", "1"]


@pytest.mark.slow
def test_plugin_dataset_preprocess_check_info_train_evaluate(env, raw, tmp_path):
    out = tmp_path / "out"
    r = mftraj(env, "check", "trajnet", raw)
    assert r.stdout.strip() == f"{raw}: OK"
    r = mftraj(env, "preprocess", "eth-ucy", raw, out, *PREPROCESS)  # by its alias
    assert "2 scenes" in r.stdout
    man = json.loads((out / "manifest.json").read_text())
    assert man["dataset"] == "trajnet" and man["rate_hz"] == 2.5
    # the plugin's own options are recorded with the parse config, their defaults too
    assert man["config"]["parse"]["options"] == {"trajnet_frame_step": 10, "trajnet_scale": 1.0}
    tracks = pl.read_parquet(out / man["chunks"][0]["outputs"]["tracks"])
    assert set(tracks["agent_type"]) == {"pedestrian"} and tracks["dataset"][0] == "trajnet"
    assert sum(sum(c["samples"].values()) for c in man["chunks"]) > 30
    r = mftraj(env, "info", out)
    assert r.stdout.startswith(f"{out}: trajnet at 2.5 Hz, 2 chunks")
    assert "mftraj's recording protocol on TrajNet files, modified" in r.stdout  # the plugin manifest's name

    mftraj(env, "train", out, "--epochs", "1", "--run", "one", "--batch-size", "64", "--no-progress")
    r = mftraj(env, "evaluate", out, "--run", "one", "--no-progress")
    (report,) = (out / "eval").glob("one-best-*")  # named by its split too (docs/samples.md)
    m = json.loads((report / "metrics.json").read_text())
    assert report.name == f"one-best-{m['split']}"
    assert m["dataset"] == "trajnet" and m["model"] == "mftraj:one:best" and m["n_samples"] > 0
    assert m["minFDE"] > 0 and m["baseline_cv"]["n_samples"] == m["n_samples"]


@pytest.mark.slow
def test_plugin_options_are_typed_recorded_and_keyed(env, raw, tmp_path):
    r = mftraj(env, "preprocess", "trajnet", raw, tmp_path / "bad", "--trajnet-frame-step", "0", ok=False)
    assert r.returncode == 2
    assert r.stderr.strip() == "error: trajnet: trajnet_frame_step (--trajnet-frame-step) must be >= 1, got 0"
    r = mftraj(env, "preprocess", "ngsim", raw, tmp_path / "bad", "--trajnet-scale", "2", ok=False)
    assert r.stderr.strip() == "error: --trajnet-scale is an option of the dataset trajnet, not ngsim"

    outs = {}
    for scale in ("1", "2"):
        out = tmp_path / f"scale{scale}"
        mftraj(env, "preprocess", "trajnet", raw, out, *PREPROCESS, "--trajnet-scale", scale)
        man = json.loads((out / "manifest.json").read_text())
        outs[scale] = (man, pl.read_parquet(out / man["chunks"][0]["outputs"]["parse"]))
    (m1, t1), (m2, t2) = outs["1"], outs["2"]
    assert m1["chunks"][0]["keys"]["parse"] != m2["chunks"][0]["keys"]["parse"]  # the option is in the key
    assert t2["x"].to_list() == [2 * v for v in t1["x"].to_list()]
    # --config of a plugin folder's manifest reproduces its options
    again = tmp_path / "again"
    mftraj(env, "preprocess", "trajnet", raw, again, "--config", tmp_path / "scale2" / "manifest.json",
           "--no-progress", "--workers", "1")
    assert json.loads((again / "manifest.json").read_text())["config"] == m2["config"]


def test_plugin_bad_file_is_one_line_naming_file_line_column(env, tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "a.txt").write_text("0.0\t1.0\t1.0\t2.0\n10.0\t1.0\tnan\t2.0\n")
    r = mftraj(env, "preprocess", "trajnet", raw, tmp_path / "out", "--no-progress", ok=False)
    assert r.returncode == 2
    assert r.stderr.strip() == f"error: {raw / 'a.txt'}: line 2, column x: nan is not finite"
    r = mftraj(env, "check", "trajnet", raw, ok=False)
    assert r.returncode == 1 and r.stdout.strip() == f"{raw / 'a.txt'}: line 2, column x: nan is not finite"



@pytest.mark.slow
def test_plugin_dataset_on_ray_equals_one_machine(env, raw, tmp_path, monkeypatch):
    """The Ray path: each task's worker process imports mftraj, whose config registers the plugin, so a
    chunk of a plugin's dataset runs there as here. The cluster is this test's own (its workers inherit
    the environment that sees the plugin), the command connects by --address."""
    ray = pytest.importorskip("ray")
    import hashlib
    import shutil
    import tempfile

    def digests(out: Path) -> dict[str, str]:
        return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(out.rglob("*")) if p.is_file()}

    args = ["--neighbours", "radius", "--stride", "5", "--no-progress"]
    mftraj(env, "preprocess", "trajnet", raw, tmp_path / "local", *args, "--workers", "1")
    for k, v in env.items():
        if k == "PYTHONPATH":
            monkeypatch.setenv(k, v)
    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths have a length limit
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=temp_dir, log_to_driver=False)
    try:
        address = ray.get_runtime_context().gcs_address
        r = mftraj(env, "preprocess", "trajnet", raw, tmp_path / "ray", *args, "--executor", "ray", "--address", address)
    finally:
        ray.shutdown()
        shutil.rmtree(temp_dir, ignore_errors=True)
    assert sorted(line.split(":")[0] for line in r.stdout.splitlines() if ": ran on " in line) == [
        "part-00000", "part-00001"]
    assert digests(tmp_path / "ray") == digests(tmp_path / "local")
