"""What the README's first command relies on: the linear warm start, the cosine schedule over the
epochs or the time budget, the first-run compilation notice, and highway plots that show lateral
motion and the error along the lane."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from mftraj.config import ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig
from mftraj.model.evaluate import fit_linear
from mftraj.model.model import MFTraj
from mftraj.model.plot import run_plot
from mftraj.model.reader import ShardReader
from mftraj.model.train import linear_init, lr_at, run_train, to_torch
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth

SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                    gn_groups=4)


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    raw = tmp_path_factory.mktemp("raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], duration_s=30.0, seed=3))
    out = tmp_path_factory.mktemp("out")
    run_preprocess("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=15)), progress=False)
    return out


@pytest.mark.parametrize("modes", [1, 3])
def test_linear_init_starts_every_mode_at_the_linear_fit(out, modes):
    reader = ShardReader(out)
    model = MFTraj(dataclasses.replace(SMALL, n_modes=modes, future_steps=reader.protocol.future,
                                       history_steps=reader.protocol.history))
    linear_init(model, reader)
    batch = reader.batch(reader.indices("test")[:50])
    t = to_torch(batch, torch.device("cpu"))
    own = torch.cat([torch.where(t["mask"][:, 0, :, None], t["hist"][:, 0], 0.0).reshape(len(batch["index"]), -1),
                     t["mask"][:, 0].float()], -1)
    got = model.residual(own).view(len(batch["index"]), modes, reader.protocol.future, 2).detach().numpy()
    want = fit_linear(reader).predict(batch)  # [B, 1, F, 2]
    np.testing.assert_allclose(got, np.repeat(want, modes, 1), atol=1e-3)


@pytest.mark.slow
def test_cosine_schedule_runs_from_lr_to_lr_final_over_the_run(out):
    cfg = TrainConfig(epochs=2, batch_size=32, lr=1e-3, lr_final=1e-5, schedule="cosine", linear_init=True)
    assert lr_at(cfg, 0, 0.0) == pytest.approx(1e-3) and lr_at(cfg, 1, 1.0) == pytest.approx(1e-5)
    assert lr_at(cfg, 0, 2.0) == pytest.approx(1e-5)  # past the budget: stays at lr_final
    res = run_train(out, SMALL, cfg, run="cosine", progress=False)
    lrs = [h["lr"] for h in res.epochs]  # each epoch logs the rate of its last step
    # the last step sits one step short of the run's end: near lr_final, not on it (a dozen steps here)
    assert 1e-3 > lrs[0] > lrs[1] and lrs[1] < 5e-5


@pytest.mark.slow
def test_uncompiled_kernels_lists_kernels_without_a_cache(tmp_path):
    code = ("import mftraj.pipeline.jit as w, mftraj.pipeline.synth.highway; "
            "print(sorted(k for k in w.uncompiled_kernels() if '.synth.' in k))")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty")}
    fresh = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert "mftraj.pipeline.synth." in fresh.stdout  # a cold cache: the synth kernels are listed
    run_synth("ngsim", tmp_path / "raw", dataclasses.replace(PRESETS["small"], duration_s=5.0, warmup_s=5.0))
    warm = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert warm.stdout.strip() == "[]"  # compiled (by this test's synth at the latest): nothing listed


@pytest.mark.slow
def test_uncompiled_kernels_counts_the_readers_kernels(tmp_path):
    """The first-run notice sees the batch reader's kernels; a kernel only a rare path runs does not hold it up."""
    code = ("import mftraj.pipeline.jit as w, mftraj.model.reader; "
            "print(sorted(k for k in w.uncompiled_kernels() if '.model.' in k))")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty")}
    cold = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert "mftraj.model.reader._gather'" in cold.stdout
    warm = subprocess.run([sys.executable, "-c", "import mftraj.model.reader as r, numpy as np; "
                           "import mftraj.pipeline.jit as w; r._agents(np.zeros(1, np.int64), np.zeros(1, np.int64), "
                           "np.zeros(2, np.int64), np.zeros(0, np.int64)); "
                           "print(sorted(k for k in w.uncompiled_kernels() if '.model.' in k))"],
                          env=env, capture_output=True, text=True, check=True)
    assert warm.stdout.strip() == "[]"  # one kernel of the module compiled: not a first run


@pytest.mark.slow
def test_highway_sample_figures_have_an_error_panel_and_a_stretched_lateral_axis(out, monkeypatch):
    from mftraj.pipeline.stages import store

    run_train(out, SMALL, TrainConfig(epochs=1, batch_size=16, max_minutes=0.01), run="plot", progress=False)
    figures, save = [], store.atomic_savefig
    monkeypatch.setattr(store, "atomic_savefig", lambda fig, path: (figures.append(fig), save(fig, path))[1])
    res = run_plot(out, "plot", select="worst", n=2)
    assert len(figures) == len(res.samples) + 1 == 3  # one per sample, then the contact sheet
    for fig in figures[:-1]:
        ax_map, ax_err = fig.axes[:2]
        assert ax_map.get_aspect() == "auto" and "stretched" in ax_map.get_ylabel()
        assert ax_err.get_xlabel() == "prediction time (s)" and len(ax_err.lines) == 5  # 2 x (x, y) + zero line
    assert all(ax.get_aspect() == "auto" for ax in figures[-1].axes if ax.lines)


@pytest.mark.slow
def test_a_changed_callee_file_recompiles_its_cached_callers(tmp_path):
    """numba keys a cached kernel by its own file only: a caller in one file keeps the old code of
    a callee changed in another (numba issue #1833) unless ``drop_stale_caches`` sees the digest of
    their files move and removes their cache indexes, as ``mftraj.pipeline.kernels`` does on import."""
    (tmp_path / "callee.py").write_text("from numba import njit\n\n@njit(cache=True)\ndef f():\n    return 1\n")
    (tmp_path / "caller.py").write_text("from numba import njit\nfrom callee import f\n\n"
                                        "@njit(cache=True)\ndef g():\n    return f()\n")
    code = (f"import sys; sys.path.insert(0, {str(tmp_path)!r}); import callee, caller; "
            "from mftraj.pipeline.jit import drop_stale_caches; print(drop_stale_caches([callee, caller])); "
            "print(caller.g())")

    def run() -> list[str]:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()

    assert run() == ["True", "1"]  # first run: stamped, compiled, cached
    assert run() == ["False", "1"]  # unchanged: the caches are kept
    assert list((tmp_path / "__pycache__").glob("caller.g-*.nbi"))  # cached where numba caches
    (tmp_path / "callee.py").write_text("from numba import njit\n\n@njit(cache=True)\ndef f():\n    return 2\n")
    assert run() == ["True", "2"]  # the caller's own cache would still return 1
