"""The library leaves the process as it found it (issue 38 §7): importing every module and calling
the Python API changes no environment variable, calls no ``mallopt``, registers no fork hook and
removes no numba cache file; the ``mftraj`` command sets what its own process needs, and a pool
forked after a parallel gather still works (docs/data.md, "What the command sets for its process")."""

import multiprocessing as mp
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mftraj.model import reader as reader_module
from mftraj.model.reader import ShardReader

ROOT = Path(__file__).resolve().parents[1]

# run in a fresh interpreter: the spies are in place before anything of mftraj is imported
SCRIPT = r'''
import ctypes, json, os, pkgutil, sys, importlib
from pathlib import Path
calls = []
real = ctypes.CDLL
class Spy(real):
    def __getattr__(self, name):
        if name == "mallopt":
            calls.append("mallopt")
        return super().__getattr__(name)
ctypes.CDLL = Spy
real_hook = os.register_at_fork
def hook(**kw):
    if sys._getframe(1).f_globals.get("__name__", "").startswith("mftraj"):
        calls.append("register_at_fork")
    return real_hook(**kw)
os.register_at_fork = hook
# the third-party packages first: what they set on import is theirs (polars sets its allocator's
# _RJEM_MALLOC_CONF; torch._dynamo, which torch.optim imports, TORCHINDUCTOR_CACHE_DIR)
import numpy, numba, polars, pyarrow, scipy, torch, torch._dynamo, matplotlib, tqdm, typer  # noqa: E401
env = dict(os.environ)
import mftraj
pkg = Path(mftraj.__file__).parent
indexes = {p: p.stat().st_mtime_ns for p in pkg.rglob("*.nbi")}
skip = ("mftraj.tests", "mftraj.bench", "mftraj.docs", "mftraj.pipeline.executors_ray")
names = [m.name for m in pkgutil.walk_packages([str(pkg)], "mftraj.") if not m.name.startswith(skip)]
failed = {}
for name in names:
    try:
        importlib.import_module(name)
    except ImportError as e:  # an optional extra (ray) that is not installed
        failed[name] = str(e)
raw, out = Path(sys.argv[1]) / "raw", Path(sys.argv[1]) / "out"
import dataclasses
from mftraj.pipeline.synth import PRESETS, run_synth
run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=20.0, seed=4))
from mftraj.config import SamplesConfig
mftraj.preprocess("ngsim", raw, out, mftraj.PreprocessConfig(samples=SamplesConfig(stride=15)),
                  mftraj.ExecutionConfig(workers=2), progress=False)
small = mftraj.ModelConfig(d_behavior=8, d_position=8, vrnn_hidden=8, vrnn_latent=2, n_heads=2, lin_k=2, d_ff=16, gn_groups=4)
mftraj.train(out, small, mftraj.TrainConfig(epochs=1, batch_size=64), run="r", progress=False)
mftraj.evaluate(out, mftraj.EvaluateConfig(run="r"), progress=False)
gone = [str(p) for p in indexes if not p.exists()]
changed = {k: (env.get(k), v) for k, v in os.environ.items() if env.get(k) != v}
changed |= {k: (v, None) for k, v in env.items() if k not in os.environ}
print(json.dumps({"calls": calls, "changed": changed, "gone": gone, "imported": len(names), "failed": failed}))
'''


@pytest.mark.slow
def test_importing_and_the_python_api_change_nothing_process_wide(tmp_path):
    import json

    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "POLARS_MAX_THREADS")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT.parent), env.get("PYTHONPATH", "")])
    res = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True, env=env,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["imported"] > 50 and set(got["failed"]) <= {"mftraj.pipeline.stages.executors"}, got["failed"]
    assert got["calls"] == [] and got["changed"] == {} and got["gone"] == [], got


def test_the_command_sets_its_process_and_only_for_its_commands(monkeypatch):
    """``mftraj train`` keeps freed memory and one BLAS thread; ``mftraj preprocess`` refreshes the
    kernels' caches; ``mftraj info`` neither (the library functions never do)."""
    from mftraj import cli
    from mftraj.model import memory
    from mftraj.pipeline import kernels

    seen = []
    monkeypatch.setattr(memory, "keep_freed_memory", lambda: seen.append("mallopt"))
    monkeypatch.setattr(kernels, "refresh_caches", lambda: seen.append("refresh"))
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    cli.own_process("info")
    assert seen == [] and os.environ["OPENBLAS_NUM_THREADS"] == "1"
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")  # the user's setting wins
    cli.own_process("train")
    cli.own_process("preprocess")
    assert seen == ["mallopt", "refresh"] and os.environ["OPENBLAS_NUM_THREADS"] == "4"
    cli.own_process("run_command")
    assert seen[2:] == ["mallopt", "refresh"]


def _child_batch(out) -> tuple[bool, np.ndarray]:
    return reader_module._forked(), ShardReader(out).batch(np.arange(8))["hist"]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    import dataclasses

    from mftraj.config import PreprocessConfig, SamplesConfig
    from mftraj.pipeline.stages.preprocess import run_preprocess
    from mftraj.pipeline.synth import PRESETS, run_synth

    raw, out = tmp_path_factory.mktemp("raw"), tmp_path_factory.mktemp("out")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=20.0, seed=4))
    run_preprocess("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1, progress=False)
    return out


def test_a_pool_forked_after_a_parallel_gather_still_works(out):
    """Today's reason for the old fork hook: the parent gathers on numba's threads, then a forked
    child gathers too (serially: it knows it was forked by its pid) and gets the same batch."""
    reader = ShardReader(out)
    ref = reader.batch(np.arange(8))["hist"]  # the parallel kernel, in this process
    assert not reader_module._forked()
    with mp.get_context("fork").Pool(2) as pool:
        for forked, hist in pool.map(_child_batch, [out, out]):
            assert forked
            np.testing.assert_array_equal(hist, ref)
