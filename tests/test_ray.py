"""``mftraj preprocess --executor ray``: on a local Ray cluster the output folder is the one-machine run's,
file for file, also when a task's worker dies midway; without the extra, one line naming the install."""

import dataclasses
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from mftraj.cli import app
from mftraj.config import PreprocessConfig, SamplesConfig
from mftraj.optional import MissingExtra
from mftraj.pipeline.stages.manifest import verify
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth
from typer.testing import CliRunner

SPLIT = ["--split", "ordered", "--split-counts", "6,2"]  # synth folders are flat
CFG = PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(6, 2)))
CHUNK_SCENES = 2  # 8 scenarios -> 4 chunks -> 4 Ray tasks on 2 CPUs


def digests(out: Path) -> dict[str, str]:
    """SHA-256 of every file under ``out``, by relative path.

    Nothing is excluded: the folder holds no per-run scratch. ``.cache/`` (scene list, raw-file
    fingerprints keyed on size and mtime) is a function of the raw folder, shard records are removed
    once the manifest is written, and temporaries of killed writers must not survive either.
    """
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("argo-raw")
    run_synth("argoverse1", raw, dataclasses.replace(PRESETS["small"], n_scenarios=8, seed=5))
    return raw


@pytest.fixture(scope="module")
def outs(tmp_path_factory) -> Path:
    """One parent for every output folder: the manifest records the raw folder relative to the output
    folder, so folders compared byte for byte sit side by side."""
    return tmp_path_factory.mktemp("outs")


@pytest.fixture(scope="module")
def one_machine(raw, outs) -> dict[str, str]:
    out = outs / "one-machine"
    run_preprocess("argoverse1", raw, out, CFG, workers=1, chunk_scenes=CHUNK_SCENES, progress=False)
    return digests(out)


def _die_once_hook(marker: str):
    """A Ray worker setup hook: the first worker to write a ``tracks`` file dies in the middle of it.

    It claims ``marker`` (O_EXCL, so exactly one death in the whole cluster), writes the chunk's name
    into it, leaves half a temporary file as a real kill mid-write would, and ``os._exit``s: a system
    failure, which Ray retries. The chunk's ``parsed`` file is already written by then.
    """

    def hook() -> None:
        from mftraj.pipeline.stages import store

        write = store.write_parquet

        def write_or_die(df, path, key, meta=None):
            path = Path(path)
            if path.parent.name == "tracks":
                try:
                    fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                except FileExistsError:
                    pass
                else:
                    os.write(fd, "-".join(path.name.split("-")[:2]).encode())  # the chunk: part-00003
                    os.close(fd)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.with_name(f"{path.name}{store.TMP_MARK}{os.getpid()}").write_bytes(b"PAR1" + b"\0" * 100)
                    os._exit(1)
            return write(df, path, key, meta)

        store.write_parquet = write_or_die

    return hook


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A local two-CPU Ray cluster whose workers for this process's job die once (see the hook)."""
    ray = pytest.importorskip("ray", reason='needs the ray extra: pip install -e ".[test,ray]"')
    # Ray's socket paths must stay under the OS limit (107 bytes): pytest's tmp paths are too long.
    temp_dir = tempfile.mkdtemp(prefix="mftraj-ray-", dir="/tmp")
    marker = tmp_path_factory.mktemp("marker") / "killed"
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=temp_dir, log_to_driver=False,
             runtime_env={"worker_process_setup_hook": _die_once_hook(str(marker))})
    try:
        yield {"address": ray.get_runtime_context().gcs_address, "marker": marker}
    finally:
        ray.shutdown()
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.mark.slow
def test_cli_on_a_ray_cluster_equals_one_machine(cluster, raw, one_machine, outs):
    """The documented command, in its own process, connecting by ``--address``: same bytes, verified."""
    out = outs / "ray"
    cmd = [sys.executable, "-m", "mftraj.cli", "preprocess", "argoverse1", str(raw), str(out), *SPLIT,
           "--chunk-scenes", str(CHUNK_SCENES), "--no-progress", "--executor", "ray", "--address", cluster["address"]]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    ran = [line for line in res.stdout.splitlines() if ": ran on " in line]
    assert sorted(line.split(":")[0] for line in ran) == [f"part-{i:05d}" for i in range(4)]
    assert all(", node " in line and ", pid " in line for line in ran)
    assert digests(out) == one_machine
    assert len([k for k in one_machine if k.endswith(".parquet")]) == 16
    check = subprocess.run([sys.executable, "-m", "mftraj.cli", "verify", str(out)], capture_output=True, text=True)
    assert check.returncode == 0 and check.stdout.strip() == f"{out}: complete"


@pytest.mark.slow
def test_task_killed_midway_is_retried_and_output_identical(cluster, raw, one_machine, outs):
    out = outs / "ray-killed"
    res = run_preprocess("argoverse1", raw, out, CFG, chunk_scenes=CHUNK_SCENES, progress=False, executor="ray")
    killed = cluster["marker"].read_text()  # the hook ran in one worker and killed it
    assert killed in {f"part-{i:05d}" for i in range(4)}
    assert sorted(res.placement) == [f"part-{i:05d}" for i in range(4)]
    # each one-CPU task ran one polars thread and one kernel thread, as a worker of a full machine
    assert all(where["threads"] == {"polars": 1, "kernels": 1} for where in res.placement.values())
    # the killed attempt had written its chunk's parsed file; the retry reused it and did the rest
    assert res.computed == {"parse": 3, "tracks": 4, "features": 4, "samples": 4}
    assert digests(out) == one_machine  # the half-written temporary is gone too
    assert verify(out) == []
    cli = CliRunner().invoke(app, ["verify", str(out)])
    assert cli.exit_code == 0 and cli.output.strip() == f"{out}: complete"


def test_without_the_extra_executor_ray_is_one_line(raw, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    with pytest.raises(MissingExtra, match=r'pip install "mftraj\[ray\]"'):
        run_preprocess("argoverse1", raw, tmp_path / "a", CFG, progress=False, executor="ray")
    res = CliRunner().invoke(app, ["preprocess", "argoverse1", str(raw), str(tmp_path / "b"), *SPLIT,
                                   "--executor", "ray", "--no-progress"])
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --executor ray needs") and 'pip install "mftraj[ray]"' in lines[0]
    assert res.exception is None or isinstance(res.exception, SystemExit)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # refused before any work


def test_executor_options_are_checked_before_any_work(raw, tmp_path):
    for args, msg in ((["--executor", "spark"], "executor (--executor) must be one of local, ray"),
                      (["--address", "10.0.0.1:6379"], "--address needs --executor ray"),
                      (["--executor", "ray", "--workers", "2"], "--workers is for --executor local")):
        res = CliRunner().invoke(app, ["preprocess", "argoverse1", str(raw), str(tmp_path / "o"), *args])
        assert res.exit_code == 2 and msg in res.output, (args, res.output)
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_bad_input_in_a_task_is_the_local_one_line_error(cluster, raw, tmp_path):
    """A chunk's own error comes back as itself (file, row, column), not as Ray's wrapped traceback."""
    bad = tmp_path / "raw"
    shutil.copytree(raw, bad)
    victim = sorted(bad.iterdir())[-1]
    lines = victim.read_text().split("\n")
    lines[3] = lines[3].replace(lines[3].split(",")[3], "abc", 1)
    victim.write_text("\n".join(lines))
    with pytest.raises(ValueError) as local:
        run_preprocess("argoverse1", bad, tmp_path / "local", CFG, workers=1, chunk_scenes=CHUNK_SCENES, progress=False)
    with pytest.raises(ValueError) as on_ray:
        run_preprocess("argoverse1", bad, tmp_path / "ray", CFG, chunk_scenes=CHUNK_SCENES, progress=False,
                       executor="ray")
    assert victim.name in str(local.value) and str(on_ray.value) == str(local.value)
    assert type(on_ray.value) is type(local.value)


@pytest.mark.slow
def test_waymo_shards_on_a_ray_cluster_equal_one_machine(cluster, tmp_path_factory):
    """Waymo Open Motion on Ray: each shard's chunk is a task, and the folder is the one-machine run's."""
    base = tmp_path_factory.mktemp("womd")
    raw = base / "raw"
    run_synth("waymo", raw, dataclasses.replace(PRESETS["small"], n_scenarios=12, seed=2, shard_scenarios=4))
    one = run_preprocess("waymo", raw, base / "one", workers=1, progress=False)
    res = run_preprocess("waymo", raw, base / "ray", progress=False, executor="ray")
    chunks = [c.name for c in one.chunks]
    assert len(chunks) >= 3 and sorted(res.placement) == sorted(chunks)  # a shard per task, every one on Ray
    assert digests(base / "ray") == digests(base / "one")
    assert verify(base / "ray") == []
