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
from mftraj.model.train import linear_init, load_run, lr_at, model_predictor, run_train, to_torch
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


THREADS_KEPT = """
import sys, torch
from pathlib import Path
torch.set_num_threads(1)
torch.ones(1 << 20).sum()  # torch's threads start: a later omp_set_num_threads is what they run with
from mftraj.config import PreprocessConfig, SamplesConfig
from mftraj.model.reader import ShardReader
from mftraj.pipeline.stages.preprocess import run_preprocess
raw, out, fresh = map(Path, sys.argv[1:])
if raw.name == "raw":
    run_preprocess("ngsim", raw, fresh, PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1, progress=False)
else:
    r = ShardReader(out)
    r.batch(r.indices("train")[:8])
print(torch.get_num_threads())
"""


def test_numba_kernels_leave_torch_threads_as_asked(out, tmp_path):
    """A fresh process that asked torch for one thread, and ran a torch operator, still has one
    thread after its first parallel numba kernels: the features computed in the process, or the
    batch reader's gather. numba's OpenMP layer, launched there, sets the calling thread's OpenMP
    thread count, which torch's operators then ran with (two such trainings, 20x slower)."""
    raw = tmp_path / "raw"
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], duration_s=10.0, seed=5))
    for first in (raw, tmp_path / "no-raw"):  # preprocess, or read batches, as the first numba work
        res = subprocess.run([sys.executable, "-c", THREADS_KEPT, str(first), str(out), str(tmp_path / "fresh")],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        assert res.stdout.split() == ["1"], first


@pytest.mark.parametrize("modes,anchor", [(1, "shared"), (3, "shared"), (3, "dedicated")])
def test_linear_init_starts_every_mode_at_the_linear_fit(out, modes, anchor):
    reader = ShardReader(out)
    model = MFTraj(dataclasses.replace(SMALL, n_modes=modes, future_steps=reader.protocol.future, anchor=anchor,
                                       anchor_weight=1.0, history_steps=reader.protocol.history))
    linear_init(model, reader)
    batch = reader.batch(reader.indices("test")[:50])
    t = to_torch(batch, torch.device("cpu"))
    own = torch.cat([torch.where(t["mask"][:, 0, :, None], t["hist"][:, 0], 0.0).reshape(len(batch["index"]), -1),
                     t["mask"][:, 0].float()], -1)
    layers = [model.residual] + ([model.modes_residual] if anchor == "dedicated" else [])
    got = torch.cat([r(own) for r in layers], 1).view(len(batch["index"]), modes, reader.protocol.future, 2)
    got = got.detach().numpy()
    want = fit_linear(reader).predict(batch)  # [B, 1, F, 2]
    np.testing.assert_allclose(got, np.repeat(want, modes, 1), atol=1e-3)


@pytest.mark.parametrize("modes,anchor", [(1, "shared"), (3, "shared"), (3, "dedicated")])
def test_linear_init_fits_the_history_mlp_on_the_training_split_only(out, modes, anchor):
    """history_mlp: --linear-init fits it to the ridge fit's residuals and copies it into every mode; its
    fit moves no global random state, is no worse than the ridge fit on validation (its zero start
    competes), and reads no test sample (the same fit with the test split's futures scrambled)."""
    reader = ShardReader(out)
    cfg = dataclasses.replace(SMALL, n_modes=modes, future_steps=reader.protocol.future, anchor=anchor,
                              anchor_weight=1.0, history_steps=reader.protocol.history, history_mlp=32)
    torch.manual_seed(0)
    model = MFTraj(cfg)
    assert all(not h.net[-1].weight.detach().any() for h in (model.history, model.modes_history) if h)
    state = torch.get_rng_state()
    linear_init(model, reader, seed=1)
    assert torch.equal(state, torch.get_rng_state())
    heads = [model.history] + ([model.modes_history] if anchor == "dedicated" else [])
    batch = reader.batch(reader.indices("val"))
    t = to_torch(batch, torch.device("cpu"))
    own = torch.cat([torch.where(t["mask"][:, 0, :, None], t["hist"][:, 0], 0.0).reshape(len(batch["index"]), -1),
                     t["mask"][:, 0].float()], -1)
    with torch.no_grad():
        got = torch.cat([h(own) for h in heads], 1).view(len(own), modes, reader.protocol.future, 2).numpy()
    assert np.abs(got).max() > 0.01 and np.allclose(got, got[:, :1], atol=1e-6)  # moved, the same in every mode
    lin = fit_linear(reader).predict(batch)[:, 0]
    fde = lambda p: np.linalg.norm(p[:, -1] - batch["fut"][:, -1], axis=-1)[batch["fut_mask"][:, -1]].mean()
    assert fde(lin + got[:, 0]) <= fde(lin)
    # the fit is a function of the training and validation samples alone
    torch.manual_seed(0)
    again = MFTraj(cfg)
    test = reader.indices("test")
    real = reader.batch

    def scrambled(idx):
        b = real(idx)
        if np.isin(idx, test).any():
            b["fut"] = np.where(np.isin(idx, test)[:, None, None], 1e3, b["fut"]).astype(b["fut"].dtype)
        return b

    reader.batch = scrambled
    try:
        linear_init(again, reader, seed=1)
    finally:
        reader.batch = real
    assert all(torch.equal(v, again.state_dict()[n]) for n, v in model.state_dict().items())


def test_without_linear_init_the_history_mlp_still_reads_standardised_inputs(out):
    """history_mlp without --linear-init: the MLP is not fit before training, but its inputs are
    standardised by the training split, whose statistics the checkpoint keeps."""
    res = run_train(out, dataclasses.replace(SMALL, history_mlp=8), TrainConfig(epochs=1, batch_size=16),
                    run="history-no-init", progress=False)
    model, _ = load_run(out, res.folder.name, "last")
    reader = ShardReader(out)
    b = reader.batch(reader.indices("train"))
    m = b["mask"][:, 0]
    own = np.concatenate([np.where(m[..., None], b["hist"][:, 0], 0.0).reshape(len(m), -1), m], 1)
    np.testing.assert_allclose(model.history.mean.numpy(), own.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(model.history.scale.numpy(), np.maximum(own.std(0, ddof=1), 1e-3), rtol=1e-3)


def test_a_dedicated_anchor_is_the_k1_model_of_its_seed(out):
    """anchor dedicated: trained with linear init, mirroring and gradient clipping, mode 0 of a K = 3
    model is the K = 1 model of the same seed and options to the bit (weights and predictions), while
    its other modes move away from mode 0 and its scores are not uniform; with a history MLP too."""
    cfg = TrainConfig(epochs=2, batch_size=16, linear_init=True, mirror=True)
    small = dataclasses.replace(SMALL, history_mlp=16)
    k1 = run_train(out, small, cfg, run="k1", progress=False)
    k3 = run_train(out, dataclasses.replace(small, n_modes=3, anchor="dedicated", anchor_weight=1.0), cfg,
                   run="k3-dedicated", progress=False)
    a, b = (torch.load(r.folder / "last.pt", weights_only=False)["model"] for r in (k1, k3))
    assert a.keys() < b.keys() and all(torch.equal(v, b[n]) for n, v in a.items())
    reader = ShardReader(out)
    batch = reader.batch(reader.indices("test"))
    preds = {}
    for r in (k1, k3):
        model, _ = load_run(out, r.folder.name, "last")
        preds[r.folder.name] = model_predictor(model, torch.device("cpu"), probabilities=True)(batch)
    (p1, _), (p3, prob) = preds["k1"], preds["k3-dedicated"]
    assert p3.shape[1] == 3 and np.array_equal(p3[:, 0], p1[:, 0])
    assert np.abs(p3[:, 1:] - p3[:, :1]).max() > 0.1 and prob.std() > 0.01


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
