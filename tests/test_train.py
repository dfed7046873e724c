"""The trainer: resume after SIGKILL equals an uninterrupted run, DDP over two CPU processes, evaluate --run."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import polars as pl
import pytest
import torch
from mftraj.config import ModelConfig, TrainConfig
from mftraj.model.evaluate import run_evaluate
from mftraj.model.train import load_run, model_predictor, run_train
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth

SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                    gn_groups=4)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    raw = tmp_path_factory.mktemp("raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=4))
    out = tmp_path_factory.mktemp("out")
    from mftraj.config import PreprocessConfig, SamplesConfig

    # a sample every 15 frames keeps the epochs short
    run_preprocess("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def straight(data):
    """An uninterrupted 4-epoch run, ``runs/straight``, that the tests below read."""
    torch.set_num_threads(1)
    return run_train(data, SMALL, TrainConfig(epochs=4, batch_size=16), run="straight", progress=False)


def script(out, run, epochs, extra=""):
    return textwrap.dedent(f"""
        import torch
        torch.set_num_threads(1)
        from mftraj.config import ModelConfig, TrainConfig
        from mftraj.model.train import run_train
        model = ModelConfig(**{dataclasses.asdict(SMALL)!r})
        run_train({str(out)!r}, model, TrainConfig(epochs={epochs}, batch_size=16), run={run!r},
                  progress=False{extra})
    """)


def weights(out, run, which="last"):
    return torch.load(out / "runs" / run / f"{which}.pt", weights_only=False)["model"]


@pytest.mark.slow
def test_resume_after_sigkill_equals_uninterrupted(data, straight):
    proc = subprocess.Popen([sys.executable, "-c", script(data, "killed", 4)], stderr=subprocess.DEVNULL)
    log = data / "runs" / "killed" / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and not (log.exists() and log.read_text().count("\n") >= 1):
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = log.read_text().count("\n")
    assert 1 <= done < 4, "the kill should land mid-run"
    res = run_train(data, SMALL, TrainConfig(epochs=4, batch_size=16), run="killed", resume=True, progress=False)
    assert [e["epoch"] for e in res.epochs] == [1, 2, 3, 4]
    a, b = weights(data, "straight"), weights(data, "killed")
    assert all(torch.equal(a[k], b[k]) for k in a)
    la = [json.loads(x) for x in (data / "runs" / "straight" / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in log.read_text().splitlines()]
    assert [x["train_loss"] for x in la] == [x["train_loss"] for x in lb]
    assert [x["val_minFDE"] for x in la] == [x["val_minFDE"] for x in lb]


@pytest.mark.slow
def test_run_refuses_to_overwrite_and_records_config(data, straight):
    with pytest.raises(ValueError, match="run exists"):
        run_train(data, SMALL, TrainConfig(epochs=1), run="straight", progress=False)
    cfg = json.loads((data / "runs" / "straight" / "config.json").read_text())
    assert cfg["model_config"]["d_behavior"] == 16 and cfg["train_config"]["epochs"] == 4 and cfg["data_key"]


@pytest.mark.slow
def test_training_lowers_the_loss_and_evaluate_scores_the_run(data, straight):
    model, ck = load_run(data, "straight")
    hist = [json.loads(x) for x in (data / "runs" / "straight" / "metrics.jsonl").read_text().splitlines()]
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    res = run_evaluate(data, {"mftraj": model_predictor(model, torch.device("cpu"))}, name="straight", progress=False).metrics
    assert res["model"] == "mftraj" and res["n_samples"] == res["baseline_cv"]["n_samples"] > 0
    assert len(res["rmse"]) == 5 and (data / "eval" / "straight" / "horizon.png").exists()
    # the paired edge is the difference of the two minFDEs on the same samples, not of two resamplings
    b = res["vs_linear_minFDE"]
    assert b["mean"] == pytest.approx(res["baseline_linear"]["minFDE"] - res["minFDE"], rel=1e-9, abs=1e-12)
    assert "paired bootstrap" in (data / "eval" / "straight" / "metrics.md").read_text()


def test_the_paired_interval_sees_a_shift_and_nothing_else(data):
    """evaluate's edge over the linear fit, on predictors whose answer is known: the linear fit itself
    has edge 0 and interval [0, 0] (a resampling that did not pair the two errors would spread it);
    the fit moved 2 m sideways is worse on almost every sample, so its whole interval lies below 0."""
    from mftraj.model.evaluate import fit_linear
    from mftraj.model.reader import ShardReader

    fit = fit_linear(ShardReader(data), progress=False)

    def shifted(batch):
        return fit.predict(batch) + np.array([0.0, 2.0])

    m = run_evaluate(data, {"copy": fit.predict, "shifted": shifted}, name="paired", progress=False).metrics
    same, worse = m["copy"]["vs_linear_minFDE"], m["shifted"]["vs_linear_minFDE"]
    assert m["copy"]["minFDE"] == m["baseline_linear"]["minFDE"]
    assert same["mean"] == 0.0 and same["ci95"] == [0.0, 0.0]
    assert worse["ci95"][0] <= worse["mean"] <= worse["ci95"][1] < 0.0
    assert worse["mean"] == pytest.approx(m["baseline_linear"]["minFDE"] - m["shifted"]["minFDE"], rel=1e-9)


@pytest.mark.slow
def test_ddp_two_cpu_processes_agree_and_only_rank0_writes(data, tmp_path):
    path = tmp_path / "ddp.py"
    path.write_text(script(data, "ddp", 1))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--standalone",
                          str(path)], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    folder = data / "runs" / "ddp"
    assert sorted(p.name for p in folder.iterdir()) == ["best.pt", "config.json", "last.pt", "metrics.jsonl"]
    lines = [json.loads(x) for x in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [1]  # one writer: no duplicated lines
    assert all(x["ranks_agree"] for x in lines)
    assert json.loads((folder / "config.json").read_text())["world_size"] == 2


@pytest.mark.slow
def test_print_model_lists_modules_and_total(data):
    from mftraj.cli import app
    from typer.testing import CliRunner

    out = CliRunner().invoke(app, ["train", str(data), "--print-model"])
    assert out.exit_code == 0, out.output
    last = out.output.strip().splitlines()[-1]
    assert last.startswith("total parameters: ") and abs(int(last.split()[-1]) - 1_961_000) < 0.05 * 1_961_000
    for name in ("behavior", "position", "interaction", "linformer", "decoder"):
        assert name in out.output
    out_c = CliRunner().invoke(app, ["train", str(data), "--print-model", "--ablation", "C"])
    assert int(out_c.output.strip().splitlines()[-1].split()[-1]) < int(last.split()[-1])


@pytest.mark.slow
def test_train_config_of_a_run_reproduces_its_options(data, tmp_path):
    """``mftraj train --config runs/NAME/config.json``: the new run records the options of the old one,
    and an option given on the command line beside it overrides just that option."""
    from mftraj.cli import app
    from mftraj.config import to_dict
    from typer.testing import CliRunner

    def train(*args):
        r = CliRunner().invoke(app, ["train", str(data), "--no-progress", *args])
        assert r.exit_code == 0, r.output
        return json.loads((data / "runs" / args[args.index("--run") + 1] / "config.json").read_text())

    small = tmp_path / "small.json"  # the small network, as a run record holds it (its sizes are no options)
    small.write_text(json.dumps({"model_config": to_dict(SMALL)}))
    a = train("--config", str(small), "--run", "cfg-a", "--epochs", "1", "--max-minutes", "0.005", "--batch-size", "8",
              "--lr", "0.002", "--schedule", "cosine", "--mirror", "--modes", "2", "--seed", "3")
    assert (a["model_config"]["n_modes"], a["train_config"]["lr"], a["train_config"]["mirror"]) == (2, 0.002, True)
    b = train("--config", str(data / "runs" / "cfg-a" / "config.json"), "--run", "cfg-b")
    assert (b["model_config"], b["train_config"]) == (a["model_config"], a["train_config"])
    c = train("--config", str(data / "runs" / "cfg-a" / "config.json"), "--run", "cfg-c", "--seed", "4")
    assert c["model_config"] == a["model_config"] and c["train_config"] == {**a["train_config"], "seed": 4}


@pytest.mark.slow
def test_train_seeds_reports_the_mean_and_spread_over_seeds(data, tmp_path):
    """``mftraj train --seeds 2 --seed 5``: runs <run> and <run>-s6 trained with seeds 5 and 6 (the
    names ``robustness --seeds`` gives), and
    OUT_DIR/seeds/<run>.json holds each run's best.pt epoch's val minFDE (as its metrics.jsonl
    says), their mean and sample standard deviation; the .md table is printed."""
    from mftraj.cli import app
    from mftraj.config import to_dict
    from typer.testing import CliRunner

    small = tmp_path / "small.json"
    small.write_text(json.dumps({"model_config": to_dict(SMALL)}))
    r = CliRunner().invoke(app, ["train", str(data), "--no-progress", "--config", str(small), "--run", "sd",
                                 "--seeds", "2", "--seed", "5", "--epochs", "2", "--batch-size", "16"])
    assert r.exit_code == 0, r.output
    doc = json.loads((data / "seeds" / "sd.json").read_text())
    assert doc["runs"] == ["sd", "sd-s6"] and doc["seeds"] == [5, 6]
    got = []
    for run, seed, epoch in zip(doc["runs"], doc["seeds"], doc["best_epochs"]):
        rec = json.loads((data / "runs" / run / "config.json").read_text())
        assert rec["train_config"]["seed"] == seed
        lines = [json.loads(x) for x in (data / "runs" / run / "metrics.jsonl").read_text().splitlines()]
        assert len(lines) == 2 and lines[epoch - 1]["val_minFDE"] == min(x["val_minFDE"] for x in lines)
        got.append(lines[epoch - 1]["val_minFDE"])
    s = doc["summary"]["val_minFDE"]
    assert s["values"] == got and got[0] != got[1]  # two seeds, two models
    assert s["mean"] == pytest.approx(np.mean(got)) and s["sd"] == pytest.approx(abs(got[0] - got[1]) / np.sqrt(2))
    assert "val_minFDE_k6" not in doc["summary"]  # K = 1: no best-of-six keys
    assert "| val_minFDE |" in r.output and "sd, sd-s6" in r.output


@pytest.mark.slow
def test_reader_builds_at_the_same_moment_do_not_collide(data, tmp_path):
    """DDP ranks open the reader at the same time: concurrent first builds must all succeed."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(data, copy, ignore=shutil.ignore_patterns("reader", "runs", "eval"))
    code = f"from mftraj.model.reader import ShardReader; print(ShardReader({str(copy)!r}).n_samples)"
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(3)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    assert len({o[0] for o in outs}) == 1
    assert len(list((copy / "reader").iterdir())) == 1  # one build, no temporaries left


@pytest.mark.parametrize("shape", [(0,), (7,), (5, 2), (3, 18)])
def test_streamed_npy_equals_np_save(tmp_path, shape):
    """The reader and make-missing write arrays block by block; the file must load as np.save's does,
    appear only when complete, and carry its key in its name."""
    from mftraj.pipeline.stages import store

    rng = np.random.default_rng(0)
    path = store.npy_path(tmp_path, "part-00001", "0123456789abcdef")
    for dtype in (np.float64, np.float32, np.int64, np.int8, np.bool_):
        a = (rng.normal(size=shape) * 100).astype(dtype)
        path.unlink(missing_ok=True)
        with store.NpyStream(path) as w:
            for part in np.array_split(a, 3) if len(a) else [a]:
                w.write(part)
                assert not path.exists()  # only the finished file appears
        got = np.load(path, mmap_mode="r")
        assert got.dtype == a.dtype and got.shape == a.shape and np.array_equal(got, a)
        assert store.output_key(path) == "0123456789abcdef"
    np.save(tmp_path / "ref.npy", a)
    assert path.stat().st_size == (tmp_path / "ref.npy").stat().st_size
    with pytest.raises(RuntimeError), store.NpyStream(tmp_path / "killed-0123456789abcdef.npy") as w:
        w.write(a)
        raise RuntimeError("killed midway")
    assert not (tmp_path / "killed-0123456789abcdef.npy").exists()  # a killed writer leaves only a temporary
    (tmp_path / "bad-0123456789abcdef.npy").write_bytes(b"not an array")
    assert store.output_key(tmp_path / "bad-0123456789abcdef.npy") is None


def test_mirror_reflects_only_the_flipped_samples(data):
    from mftraj.model.reader import ShardReader
    from mftraj.model.train import MIRRORED, mirror_batch, to_torch

    reader = ShardReader(data)
    b = to_torch(reader.batch(reader.indices("train")[:8]), torch.device("cpu"))
    flip = torch.tensor([True, False] * 4)
    m = mirror_batch(b, flip)
    for k in MIRRORED:
        assert torch.equal(m[k][flip][..., 1], -b[k][flip][..., 1]) and torch.equal(m[k][..., 0], b[k][..., 0])
        assert torch.equal(m[k][~flip], b[k][~flip])
    assert torch.equal(m["feat"], b["feat"])  # distances, hence the behavior features, do not change


def test_hiding_neighbours_equals_a_target_only_batch(data):
    from mftraj.model.model import MFTraj
    from mftraj.model.reader import ShardReader

    reader = ShardReader(data)
    b = reader.batch(reader.indices("test")[:16])
    assert b["agent_mask"][:, 1:].any()
    model = MFTraj(dataclasses.replace(SMALL, future_steps=reader.protocol.future, history_steps=reader.protocol.history))
    hidden = model_predictor(model, torch.device("cpu"), hide=("neighbours",))(b)
    alone = {k: (v[:, :1] if k in ("hist", "disp", "rel", "feat", "mask", "agent_mask") else v) for k, v in b.items()}
    np.testing.assert_allclose(hidden, model_predictor(model, torch.device("cpu"))(alone), atol=1e-5)
    full = model_predictor(model, torch.device("cpu"))(b)
    assert not np.allclose(full, hidden, atol=1e-5)
    no_feat = model_predictor(model, torch.device("cpu"), hide=("features",))(b)
    assert not np.allclose(full, no_feat, atol=1e-6)


@pytest.mark.slow
def test_six_modes_train_evaluate_predict_and_info(data):
    """`--modes 6` on the small generated set: two epochs, then every leaderboard key in evaluate's
    JSON, K = 6 minFDE strictly below K = 1, the three baselines with K = 1 keys only; predict writes the six
    trajectories with probabilities summing to 1; `mftraj info` shows K and the K = 6 metrics."""
    from mftraj.flows.predict import predict_folder
    from mftraj.flows.report import folder_info, format_info
    from mftraj.flows.run import evaluate_run
    from mftraj.model.reader import ShardReader

    torch.set_num_threads(1)
    six = dataclasses.replace(SMALL, n_modes=6)
    res = run_train(data, six, TrainConfig(epochs=2, batch_size=32), run="six", progress=False)
    assert {"val_minFDE_k1", "val_minFDE_k6", "val_brier_minFDE_k6"} <= set(res.epochs[-1])
    m = evaluate_run(data, "six", progress=False).metrics
    keys = ("minADE_k1", "minFDE_k1", "MR_k1", "minADE_k6", "minFDE_k6", "MR_k6", "brier_minFDE_k6")
    assert all(k in m and np.isfinite(m[k]) for k in keys) and m["k"] == 6
    assert m["minFDE_k6"] < m["minFDE_k1"] and m["minFDE_k6"] <= m["brier_minFDE_k6"] <= m["minFDE_k6"] + 1
    assert {"minADE", "minFDE", "MR", "rmse"} <= set(m)  # today's keys beside the new ones
    for b in ("baseline_cv", "baseline_linear", "baseline_linear_features"):
        assert {"minADE_k1", "minFDE_k1", "MR_k1"} <= set(m[b]) and not any(k.endswith("_k6") for k in m[b])
    md = (data / "eval" / f"six-best-{m['split']}" / "metrics.md").read_text()
    assert "brier-minFDE K=6" in md and "baseline_linear_features" in md

    model, _ = load_run(data, "six")
    reader = ShardReader(data)
    table = predict_folder(reader, model, torch.device("cpu"))
    assert table["mode"].n_unique() == 6 and table.height == reader.n_samples * 6 * reader.protocol.future
    sums = table.group_by("scene", "agent", "t_frame", "step").agg(p=pl.col("probability").sum())
    np.testing.assert_allclose(sums["p"].to_numpy(), 1.0, atol=1e-5)
    # the probability is the mode's, the same on each of its steps
    assert table.group_by("scene", "agent", "t_frame", "mode").agg(n=pl.col("probability").n_unique())["n"].max() == 1

    text = format_info(folder_info(data))
    row = next(line for line in text.splitlines() if line.startswith("six "))
    assert row.split()[2] == "6" and f"{res.best['val_minFDE']:.3f}" in row
    ev = next(line for line in text.splitlines() if line.startswith("six-best"))
    assert f"{m['minFDE_k6']:.3f}" in ev and f"{m['brier_minFDE_k6']:.3f}" in ev


def test_single_guess_readings_of_a_trained_k_mode_model(data, tmp_path):
    """``evaluate --run R --single-guess most-probable | weighted-mean | anchor`` on a 3-mode run: three
    report folders; each K = 1 number equals the same trajectory scored as a one-guess predictor
    (mode 0 as the network orders them, and the probability-weighted mean computed here with
    numpy); the best-of-K keys are the same in all three. Anchor is refused for a run without an
    anchor mode and for a predictions file (its modes are in probability order)."""
    from mftraj.cli import app
    from mftraj.config import ConfigError
    from mftraj.flows.run import evaluate_run
    from mftraj.model.evaluate import score
    from mftraj.model.predictions import run_evaluate_predictions
    from mftraj.model.reader import ShardReader
    from typer.testing import CliRunner

    torch.set_num_threads(1)
    # SMALL is a K = 1 config, whose anchor weight reads 0: the 3-mode run asks for the anchor
    run_train(data, dataclasses.replace(SMALL, n_modes=3, anchor_weight=1.0), TrainConfig(epochs=1, batch_size=32),
              run="three", progress=False)
    from mftraj.model.evaluate import default_split

    split = default_split(ShardReader(data))
    got = {}
    for guess, folder in (("most-probable", f"three-best-{split}"), ("weighted-mean", f"three-best-{split}-weighted-mean"),
                          ("anchor", f"three-best-{split}-anchor")):
        r = CliRunner().invoke(app, ["evaluate", str(data), "--run", "three", "--single-guess", guess, "--no-progress"])
        assert r.exit_code == 0, r.output
        got[guess] = json.loads((data / "eval" / folder / "metrics.json").read_text())
        assert got[guess]["single_guess"] == guess and got[guess]["k"] == 3
    model, _ = load_run(data, "three")
    reader = ShardReader(data)
    full = model_predictor(model, torch.device("cpu"), probabilities=True)

    def mode0(b):
        return full(b)[0][:, :1]

    def mean(b):
        pred, prob = full(b)
        return (np.einsum("nk,nkfd->nfd", prob / prob.sum(1, keepdims=True), pred))[:, None]

    alone = score(reader, reader.indices(split), {"anchor": mode0, "weighted-mean": mean})
    for guess in ("anchor", "weighted-mean"):
        for k in ("minADE", "minFDE", "MR", "minFDE_k1"):
            assert got[guess][k] == pytest.approx(alone[guess][k], rel=1e-6), (guess, k)
    assert got["anchor"]["minFDE"] != got["most-probable"]["minFDE"] != got["weighted-mean"]["minFDE"]
    for k in ("minADE_k3", "minFDE_k3", "MR_k3", "brier_minFDE_k3", "ece_k3", "top1_hit_k3"):
        assert got["most-probable"][k] == got["weighted-mean"][k] == got["anchor"][k], k
    # the nearest futures have no anchor mode: scored by their most probable guess, and saying so
    assert got["anchor"]["baseline_knn"]["single_guess"] == "most-probable"

    run_train(data, dataclasses.replace(SMALL, n_modes=3, anchor_weight=0.0),
              TrainConfig(epochs=1, batch_size=32, max_minutes=1e-4), run="three-wta", progress=False)
    with pytest.raises(ConfigError, match="anchor mode"):
        evaluate_run(data, "three-wta", single_guess="anchor", progress=False)
    with pytest.raises(ConfigError, match="does not keep"):
        run_evaluate_predictions(data, tmp_path / "any.parquet", single_guess="anchor", progress=False)


def test_time_budget_ends_the_epoch_in_progress(data):
    """One process stops at the step where ``max_minutes`` runs out, not at the end of its epoch."""
    cfg = TrainConfig(epochs=3, batch_size=16, max_minutes=1e-4, schedule="cosine")  # 6 ms: spent by step 1
    res = run_train(data, SMALL, cfg, run="budget", progress=False)
    (line,) = res.epochs
    assert 1 <= line["steps"] < 5  # the epoch has dozens of steps
    ck = torch.load(data / "runs" / "budget" / "last.pt", weights_only=False)
    assert ck["finished"] and line["lr"] < cfg.lr  # the cosine rate follows the budget
