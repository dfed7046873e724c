"""K modes, like with like (issue 38 §3): the six most probable of K > 6 chosen by the given
probabilities under either reading, best-of-k keys named by the k scored, and best.pt's criterion
by name (old checkpoints read as what they were); and (§9) a brier-mapped predictor refused as given
by ``score`` itself."""

import dataclasses
import json
import types

import numpy as np
import pytest
import torch
from mftraj.config import ConfigError, ModelConfig, TrainConfig
from mftraj.model.evaluate import markdown_table, score
from mftraj.model.metrics import (BEST_CRITERION, LAST_EPOCH, OLD_BEST_OF_K, MetricSums, best_criterion, best_of,
                                  brier_optimal)

F = 4
# ten modes; the true one (index 5 after sorting, FDE 0.1) is the sixth most probable at p = 0.04,
# and the others miss by 5 m. Brier's map keeps only the first few: mode 5 and modes 6-9 get 0 (tied).
PROB = np.array([[0.5, 0.2, 0.1, 0.08, 0.05, 0.04, 0.01, 0.01, 0.005, 0.005]])
TRUE = 5


class _Reader:
    """The few attributes :func:`score` reads: one sample, F steps, its truth at 0."""

    protocol = types.SimpleNamespace(future=F)
    rate_hz = 1.0

    def batches(self, idx, batch_size):
        yield {"index": np.arange(1), "fut": np.zeros((1, F, 2), np.float32), "fut_mask": np.ones((1, F), bool)}


def _ten_modes(order=None):
    """(pred, prob) with the modes shuffled by ``order`` (the model's own mode index is arbitrary)."""
    pred = np.zeros((1, 10, F, 2))
    pred[0, :, :, 0] = 5.0
    pred[0, TRUE, :, 0] = 0.1
    prob = PROB.copy()
    if order is not None:
        pred, prob = pred[:, order], prob[:, order]
    return pred, prob


def test_the_map_sets_the_true_mode_to_zero():
    """The setting of the case: brier_optimal gives the sixth mode p = 0, tied with the four after it."""
    p = brier_optimal(PROB)
    assert p[0, TRUE] == 0.0 and (p[0, TRUE:] == 0).all() and p[0, 0] > 0


@pytest.mark.parametrize("order", [None, [9, 8, 7, 6, 5, 4, 3, 2, 1, 0], [5, 0, 9, 1, 8, 2, 7, 3, 6, 4]])
def test_k10_brier_reading_keeps_the_given_six(order):
    """K = 10: minFDE_k6 is 0.1 as given and read for brier alike (before: 5.0 for brier, the tied
    zeros falling back to the model's mode index); only brier-minFDE differs between the readings."""
    fn = lambda b: _ten_modes(order)  # noqa: E731
    given = score(_Reader(), np.arange(1), {"m": fn})["m"]
    brier = score(_Reader(), np.arange(1), {"m": fn}, probabilities="brier")["m"]
    assert given["minFDE_k6"] == pytest.approx(0.1) and brier["minFDE_k6"] == pytest.approx(0.1)
    assert given["minFDE_k10"] == brier["minFDE_k10"] == pytest.approx(0.1)
    assert brier["minFDE"] == given["minFDE"] == pytest.approx(5.0)
    p6 = PROB[0, :6] / PROB[0, :6].sum()
    assert given["brier_minFDE_k6"] == pytest.approx(0.1 + (1 - p6[TRUE]) ** 2)
    assert brier["brier_minFDE_k6"] == pytest.approx(0.1 + 1.0)  # the map's p = 0 for the true mode


def test_predict_brier_reading_ranks_by_the_given_probabilities():
    """``mftraj predict --probabilities brier`` writes the modes in the order of the given
    probabilities: the true mode is still sixth, so the file scores minFDE_k6 = 0.1."""
    from mftraj.flows.predict import _brier_read

    order = [5, 0, 9, 1, 8, 2, 7, 3, 6, 4]
    pred, prob = _brier_read(lambda b: _ten_modes(order))({})
    assert np.allclose(pred[0, 5, :, 0], 0.1)  # the sixth written mode is the true one
    assert (np.diff(prob[0]) <= 0).all() and prob[0, 5] == 0.0


def test_fewer_than_six_modes_are_named_by_their_k():
    """K = 3: best_of names the set scored (3), the keys are _k3 and there is no _k6; the table's
    K=6 cells stay empty and a line gives the best of three by name."""
    assert best_of(3) == (3,) and best_of(6) == (6,) and best_of(10) == (6, 10) and best_of(1) == ()
    sums = MetricSums(3, F)
    err = np.tile(np.array([3.0, 1.0, 2.0])[None, :, None], (2, 1, F))
    sums.add(err, np.array([[0.5, 0.3, 0.2]] * 2), np.ones((2, F), bool))
    r = sums.result(1.0)
    assert r["minFDE_k3"] == 1.0 and not any(k.endswith("_k6") for k in r)
    six = MetricSums(6, F)
    six.add(np.ones((1, 6, F)), np.full((1, 6), 1 / 6), np.ones((1, F), bool))
    md = markdown_table({"three": r, "six": six.result(1.0)}, "val", "argoverse2")
    row = next(line for line in md.splitlines() if line.startswith("| three |"))
    assert row.count("| - ") == 5  # no best-of-six number for a best of three
    assert "three gives 3 trajectories, not 6" in md and "minFDE 1.00 m" in md and "_k3" in md


def test_best_criterion_of_old_and_new_records():
    """A record with a criterion says it; one without is read as its trainer chose: best of K when
    its lines' val_minFDE was below val_minFDE_k1 or had none beside it (before f322f22), the most
    probable mode since; one mode: its own; no validation line: the last epoch."""
    k3 = {"n_modes": 3}
    assert best_criterion({"best": {"criterion": "x"}}) == "x"
    old = {"model_config": k3, "history": [{"val_minFDE": 1.0, "val_minFDE_k1": 1.5}]}
    older = {"model_config": k3, "history": [{"val_minFDE": 1.0}]}
    new = {"model_config": k3, "history": [{"val_minFDE": 1.5, "val_minFDE_k1": 1.5}]}
    assert best_criterion(old) == best_criterion(older) == OLD_BEST_OF_K and best_criterion(new) == BEST_CRITERION
    assert best_criterion({"model_config": {"n_modes": 1}, "history": [{"val_minFDE": 1.0}]}) == BEST_CRITERION
    assert best_criterion({"model_config": k3, "history": [{"loss": 1.0}]}) == LAST_EPOCH


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from mftraj.config import PreprocessConfig, SamplesConfig
    from mftraj.pipeline.stages.preprocess import run_preprocess
    from mftraj.pipeline.synth import PRESETS, run_synth

    raw = tmp_path_factory.mktemp("raw")
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=1, duration_s=30.0, seed=4))
    out = tmp_path_factory.mktemp("out")
    run_preprocess("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1, progress=False)
    return out


SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                    gn_groups=4, n_modes=2)


def test_best_pt_records_its_criterion_and_old_checkpoints_read_as_they_were(data):
    """best.pt and metrics.jsonl name the criterion; a checkpoint edited to look like one from before
    f322f22 (no criterion, val_minFDE the best of K) loads as chosen by the best of K, and resuming it
    is refused; K = 2's validation keys are _k2, not _k6."""
    from mftraj.flows.report import folder_info
    from mftraj.model.train import load_run, run_train

    torch.set_num_threads(1)
    res = run_train(data, SMALL, TrainConfig(epochs=1, batch_size=32), run="two", progress=False)
    folder = data / "runs" / "two"
    ck = torch.load(folder / "best.pt", weights_only=False)
    assert ck["best"]["criterion"] == BEST_CRITERION == res.best["criterion"]
    line = json.loads((folder / "metrics.jsonl").read_text().splitlines()[-1])
    assert line["best_criterion"] == BEST_CRITERION
    assert "val_minFDE_k2" in line and not any(k.endswith("_k6") for k in line)
    assert next(r for r in folder_info(data)["runs"] if r["run"] == "two")["best_criterion"] == BEST_CRITERION

    old = {**ck, "best": {k: v for k, v in ck["best"].items() if k != "criterion"},
           "history": [{**h, "val_minFDE": h["val_minFDE_k1"] - 0.5} for h in ck["history"]]}
    for name in ("best.pt", "last.pt"):
        torch.save(old, folder / name)
    _, loaded = load_run(data, "two")
    assert loaded["best"]["criterion"] == OLD_BEST_OF_K
    with pytest.raises(ConfigError, match="best.pt was chosen by val_minFDE_best_of_k"):
        run_train(data, SMALL, TrainConfig(epochs=2, batch_size=32), run="two", resume=True, progress=False)


def test_score_refuses_a_brier_mapped_predictor_as_given():
    """§9: ``score`` itself refuses ``probabilities="given"`` for a predictor whose probabilities
    are mapped for brier (a file of ``mftraj predict --probabilities brier``), in one place."""
    mapped = type("Mapped", (), {"brier_read": True, "path": "mapped.parquet",
                                 "__call__": lambda self, b: _ten_modes()})()
    with pytest.raises(ConfigError, match=r"^mapped.parquet: its probabilities are mapped for brier-minFDE"):
        score(_Reader(), np.arange(1), {"m": mapped})
    assert score(_Reader(), np.arange(1), {"m": mapped}, probabilities="brier")["m"]["minFDE_k6"] == pytest.approx(0.1)
