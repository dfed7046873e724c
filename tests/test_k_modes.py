"""K modes, like with like (issue 38 §3): the six most probable of K > 6 chosen by the given
probabilities under either reading, and best-of-k keys named by the k scored; and (§9) a
brier-mapped predictor refused as given by ``score`` itself."""

import types

import numpy as np
import pytest
from mftraj.config import ConfigError
from mftraj.model.evaluate import markdown_table, score
from mftraj.model.metrics import MetricSums, best_of, brier_optimal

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


def test_score_refuses_a_brier_mapped_predictor_as_given():
    """§9: ``score`` itself refuses ``probabilities="given"`` for a predictor whose probabilities
    are mapped for brier (a file of ``mftraj predict --probabilities brier``), in one place."""
    mapped = type("Mapped", (), {"brier_read": True, "path": "mapped.parquet",
                                 "__call__": lambda self, b: _ten_modes()})()
    with pytest.raises(ConfigError, match=r"^mapped.parquet: its probabilities are mapped for brier-minFDE"):
        score(_Reader(), np.arange(1), {"m": mapped})
    assert score(_Reader(), np.arange(1), {"m": mapped}, probabilities="brier")["m"]["minFDE_k6"] == pytest.approx(0.1)
