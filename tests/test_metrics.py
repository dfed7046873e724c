"""Metrics at dataset scale and for K > 1, by hand: the bootstrap in blocks, the accumulated sums,
mode order, the naming of single-guess and best-of-k numbers, and the nearest-futures baseline."""

import tracemalloc
from types import SimpleNamespace

import numpy as np
import pytest
from mftraj.config import ConfigError
from mftraj.model.baselines import NearestFutures, history_descriptor
from mftraj.model.evaluate import score
from mftraj.model.metrics import (
    MetricSums,
    brier_optimal,
    calibration_bins,
    calibration_error,
    min_ade_fde,
    order_modes,
    paired_bootstrap,
    ranked_metrics,
    rmse_by_step,
    ranked_per_sample,
    single_guess,
)


class FakeReader:
    """What :func:`score` reads of a ShardReader: the future length, the rate and batches in order."""

    def __init__(self, fut: np.ndarray, mask: np.ndarray, rate_hz: float = 1.0):
        self.fut, self.mask, self.rate_hz = fut, mask, rate_hz
        self.protocol = SimpleNamespace(future=fut.shape[1])

    def batches(self, idx, batch_size):
        for i in range(0, len(idx), batch_size):
            j = idx[i : i + batch_size]
            yield {"index": j, "fut": self.fut[j], "fut_mask": self.mask[j]}


def _two_modes(p_off: float, p_exact: float):
    """One sample, 5 steps at 1 Hz; mode 0 is 5 m off at every step, mode 1 exact."""
    fut = np.stack([np.arange(1.0, 6.0), np.zeros(5)], -1)[None]  # [1, 5, 2]
    reader = FakeReader(fut, np.ones((1, 5), bool))
    pred = np.stack([fut[0] + [5.0, 0.0], fut[0]])[None]  # [1, 2, 5, 2]

    def predict(batch):
        return pred[batch["index"]], np.array([[p_off, p_exact]])

    return score(reader, np.arange(1), {"m": predict})["m"]


def test_single_guess_numbers_are_the_most_probable_modes():
    """The issue's example: 5 m off at p = 0.1, exact at p = 0.9. The RMSE and minFDE read 0 (the
    most probable mode), not 5.0 (mode index 0); the best of K is 0 either way."""
    m = _two_modes(0.1, 0.9)
    assert m["rmse"] == [0.0] * 5 and m["rmse_by_step"] == [0.0] * 5
    assert m["minADE"] == m["minFDE"] == m["MR"] == m["minFDE_k1"] == 0.0
    # two modes: the best of two, named by the two scored (no best-of-six key for a best of two)
    assert m["minFDE_k2"] == 0.0 and m["brier_minFDE_k2"] == pytest.approx(0.1**2) and m["top1_hit_k2"] == 1.0
    assert not any(k.endswith("_k6") for k in m)
    # the same two modes with the probabilities swapped: the single guess is the 5 m one
    w = _two_modes(0.9, 0.1)
    assert w["rmse"] == pytest.approx([5.0] * 5) and w["minFDE"] == pytest.approx(5.0) and w["MR"] == 1.0
    assert w["minFDE_k1"] == pytest.approx(5.0) and w["minADE"] == pytest.approx(5.0)
    assert w["minFDE_k2"] == 0.0 and w["brier_minFDE_k2"] == pytest.approx(0.9**2) and w["top1_hit_k2"] == 0.0
    assert w["per_sample_FDE"].tolist() == [5.0] and w["per_sample_minFDE"].tolist() == [0.0]


def test_order_modes_by_hand():
    prob = np.array([[0.2, 0.5, 0.3], [0.4, 0.2, 0.4]])
    pred = np.arange(6.0).reshape(2, 3)  # a guess's payload: its index, offset by 3 in sample 1
    got, p = order_modes(pred, prob)
    assert got.tolist() == [[1, 2, 0], [3, 5, 4]]  # sample 1: the tie keeps the earlier guess first
    assert p.tolist() == [[0.5, 0.3, 0.2], [0.4, 0.4, 0.2]]


@pytest.mark.parametrize("k", [1, 3, 6, 8])
def test_sums_over_batches_are_the_whole_split_metrics(k):
    """Accumulated in batches of 1, 7 or all 60, the metrics equal the whole-array functions on the
    ordered guesses; best-of-k keys exist for k = min(6, K) and k = K only, each named _k<k> (a
    best of three has _k3 keys, no _k6 ones)."""
    rng = np.random.default_rng(k)
    N, F = 60, 4
    err = rng.gamma(2.0, 1.0, (N, k, F))
    prob = rng.dirichlet(np.ones(k), N)
    mask = rng.random((N, F)) < 0.85
    e, p = order_modes(err, prob)
    for bs in (1, 7, N):
        acc = MetricSums(k, F)
        for i in range(0, N, bs):
            acc.add(e[i : i + bs], p[i : i + bs], mask[i : i + bs])
        r = acc.result(rate_hz=2.0)
        np.testing.assert_allclose(r["rmse_by_step"], rmse_by_step(e, mask), rtol=1e-12)
        assert r["rmse"] == pytest.approx(list(rmse_by_step(e, mask)[[1, 3]]), rel=1e-12)
        one = min_ade_fde(e[:, :1], mask)
        assert (r["minADE"], r["minFDE"], r["MR"], r["n_scored"]) == pytest.approx(
            (one["minADE"], one["minFDE"], one["MR"], one["n_scored"]), rel=1e-12)
        top = ranked_metrics(err, prob, mask, 1)  # the leaderboard's, on the unordered guesses
        assert (r["minADE_k1"], r["minFDE_k1"], r["MR_k1"]) == pytest.approx((top["minADE"], top["minFDE"], top["MR"]))
        suffixed = {n for n in r if "_k" in n and not n.endswith("_k1")}
        want = set() if k == 1 else {f"{n}_k{kk}" for kk in {min(6, k), k}
                                     for n in ("minADE", "minFDE", "MR", "brier_minFDE", "top1_hit", "ece")}
        assert suffixed == want and r["k"] == k and r["n_samples"] == N
        for kk in {min(6, k), k} - {1} if k > 1 else ():
            best = ranked_metrics(err, prob, mask, kk)
            for n in ("minADE", "minFDE", "MR", "brier_minFDE", "top1_hit"):
                assert r[f"{n}_k{kk}"] == pytest.approx(best[n], rel=1e-12)
            whole = ranked_per_sample(err, prob, mask, kk)
            assert r[f"ece_k{kk}"] == pytest.approx(calibration_error(calibration_bins(whole["p"], whole["won"])),
                                                   rel=1e-12)
        scored = mask[:, -1]
        np.testing.assert_allclose(acc.fde, e[scored, 0, -1])
        np.testing.assert_allclose(acc.min_fde, e[scored, :, -1].min(1))


def test_top1_hit_by_hand():
    # sample 0: the most probable guess (p 0.6) has FDE 1, the other 2: a hit; sample 1: p 0.7 on FDE 3 of (3, 1): a miss;
    # sample 2: a tie of FDEs counts as a hit
    err = np.array([[[1.0], [2.0]], [[1.0], [3.0]], [[2.0], [2.0]]])
    prob = np.array([[0.6, 0.4], [0.3, 0.7], [0.5, 0.5]])
    assert ranked_metrics(err, prob, np.ones((3, 1), bool), 6)["top1_hit"] == pytest.approx(2 / 3)


def _whole_matrix_bootstrap(a, b, n=10_000, seed=0):
    """The bootstrap as it was: one [n, N] matrix of indices."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    means = d[np.random.default_rng(seed).integers(0, len(d), (n, len(d)))].mean(1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


@pytest.mark.parametrize("N", [7, 300, 1001])
def test_bootstrap_in_blocks_draws_the_whole_matrix(N):
    """Cut into blocks of whole resamples, or each resample cut into pieces, the same seed gives the
    interval of the whole [n, N] matrix: bit for bit, or (pieces summed in another order) to 1e-12."""
    rng = np.random.default_rng(N)
    a, b = rng.normal(3.0, 2.0, N), rng.normal(2.5, 2.0, N)
    want = _whole_matrix_bootstrap(a, b, n=2000, seed=5)
    assert paired_bootstrap(a, b, n=2000, seed=5)["ci95"] == want  # default block: whole resamples
    assert paired_bootstrap(a, b, n=2000, seed=5, block=3 * N + 1)["ci95"] == want  # three resamples a block
    pieces = paired_bootstrap(a, b, n=2000, seed=5, block=64 if N > 64 else 2)
    assert pieces["ci95"] == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert pieces["mean"] == pytest.approx(float((a - b).mean()))


def test_bootstrap_of_a_million_samples_is_bounded_in_memory():
    """N = 1,000,000 paired samples: the whole [n, N] matrix of indices and values would take 16 MB a
    resample (320 MB for these 20); the blocks hold 32 MB at most. The interval is the normal one."""
    N, n = 1_000_000, 20
    rng = np.random.default_rng(0)
    a, b = rng.normal(0.3, 1.0, N), rng.normal(0.0, 1.0, N)
    tracemalloc.start()
    try:
        r = paired_bootstrap(a, b, n=n, seed=1)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64e6, f"peak {peak / 1e6:.0f} MB"
    d = a - b
    se = d.std() / np.sqrt(N)
    lo, hi = r["ci95"]
    # 20 resamples: the 2.5 and 97.5 percentiles lie near the extremes of 20 normal draws (about 1.9 se)
    assert lo < d.mean() < hi and abs((hi - lo) / (2 * 1.96 * se) - 1) < 0.5
    assert abs(r["mean"] - 0.3) < 5 * se


def _bank_batch(hist, mask, fut, fut_mask):
    return {"hist": np.asarray(hist, float)[:, None], "mask": np.asarray(mask, bool)[:, None],
            "fut": np.asarray(fut, float), "fut_mask": np.asarray(fut_mask, bool)}


def test_nearest_futures_by_hand():
    """Three training targets with a whole future (moving +x at 1 and 2 m a step, +y at 1), one without
    (left out of the bank); two queries, one with its first history step missing."""
    knn = NearestFutures(k=2)
    knn.partial_fit(_bank_batch(
        hist=[[[-1, 0], [0, 0]], [[-2, 0], [0, 0]], [[0, -1], [0, 0]], [[-1.2, 0], [0, 0]]],
        mask=[[True, True]] * 4,
        fut=[[[1, 0], [2, 0]], [[2, 0], [4, 0]], [[0, 1], [0, 2]], [[9, 9], [9, 9]]],
        fut_mask=[[True, True], [True, True], [True, True], [True, False]]))
    knn.finish()
    assert len(knn.x) == 3
    query = {"hist": np.array([[[[-1.2, 0], [0, 0]]], [[[99, 99], [0, 0]]]]), "mask": np.array([[[True, True]], [[False, True]]])}
    np.testing.assert_allclose(history_descriptor(query), [[-1.2, 0, 0, 0], [0, 0, 0, 0]])
    pred, prob = knn.predict(query)
    # query 0: RMS distances over the 2 steps: 0.2 / sqrt 2 to the first, 0.8 / sqrt 2 to the second
    np.testing.assert_allclose(pred[0], [[[1, 0], [2, 0]], [[2, 0], [4, 0]]])
    w = 1 / (np.array([0.2, 0.8]) / np.sqrt(2) + 0.1)
    np.testing.assert_allclose(prob[0], w / w.sum())
    # query 1 sits at the origin throughout: 1 / sqrt 2 from the first and the third (a tie: bank order), 2 / sqrt 2 from the second
    np.testing.assert_allclose(pred[1], [[[1, 0], [2, 0]], [[0, 1], [0, 2]]])
    np.testing.assert_allclose(prob[1], [0.5, 0.5])
    with pytest.raises(ValueError, match="fewer than its 4 guesses"):
        small = NearestFutures(k=4)
        small.partial_fit(_bank_batch([[[0, 0], [0, 0]]], [[True, True]], [[[1, 0], [2, 0]]], [[True, True]]))
        small.finish()



def test_calibration_error_by_hand():
    # two samples, both 0.8 / 0.2; each guess is the best once: in the 0.8 bin the mean p is 0.8 and
    # the hit rate 0.5, in the 0.2 bin 0.2 and 0.5; each bin holds half the probabilities: ECE 0.3
    p = np.array([[0.8, 0.2], [0.8, 0.2]])
    assert calibration_error(calibration_bins(p, np.array([0, 1]))) == pytest.approx(0.3)
    # the 0.8 guess wins 4 times of 5: calibrated, ECE 0
    p5 = np.tile([0.8, 0.2], (5, 1))
    assert calibration_error(calibration_bins(p5, np.array([0, 0, 0, 0, 1]))) == pytest.approx(0.0, abs=1e-15)
    # sums of batches are the sums of the whole
    both = calibration_bins(p, np.array([0, 1])) + calibration_bins(p5, np.array([0, 0, 0, 0, 1]))
    whole = calibration_bins(np.concatenate([p, p5]), np.array([0, 1, 0, 0, 0, 0, 1]))
    np.testing.assert_array_equal(both, whole)
    assert np.isnan(calibration_error(np.zeros((10, 3))))


def test_brier_optimal_by_hand():
    """p_k = 1 - c / q_k over the kept guesses: 0.4 / 0.3 / 0.3 -> c = 12/55 -> 5/11, 3/11, 3/11;
    0.9 / 0.05 / 0.05 -> c = 9/185 -> 35/37, 1/37, 1/37; 0.7 / 0.25 / 0.05 drops the last guess
    (0.05 < c = 7/38) -> 14/19, 5/19, 0. Two guesses map to themselves (c = q_1 q_2)."""
    got = brier_optimal(np.array([[0.4, 0.3, 0.3], [0.05, 0.9, 0.05], [0.05, 0.7, 0.25], [0.2, 0.2, 0.6]]))
    want = [[5 / 11, 3 / 11, 3 / 11], [1 / 37, 35 / 37, 1 / 37], [0, 14 / 19, 5 / 19]]
    np.testing.assert_allclose(got[:3], want, rtol=1e-12, atol=1e-15)
    c = 2 / (5 + 5 + 1 / 0.6)  # all three kept
    np.testing.assert_allclose(got[3], [1 - c / 0.2, 1 - c / 0.2, 1 - c / 0.6], rtol=1e-12)
    np.testing.assert_allclose(brier_optimal(np.array([[0.3, 0.7], [0.9, 0.1]])), [[0.3, 0.7], [0.9, 0.1]], rtol=1e-12)
    np.testing.assert_array_equal(brier_optimal(np.array([[0.5], [1.0]])), [[1.0], [1.0]])
    np.testing.assert_allclose(brier_optimal(np.full((2, 6), 1 / 6)), np.full((2, 6), 1 / 6), rtol=1e-12)
    # unnormalised rows are read as brier-minFDE reads them, normalised; a zero stays zero
    np.testing.assert_allclose(brier_optimal(np.array([[0.8, 0.6, 0.6, 0.0]])), [[5 / 11, 3 / 11, 3 / 11, 0]],
                               rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("k", [3, 6, 9])
def test_brier_optimal_minimises_the_expected_term(k):
    """For probabilities q of which guess is the best, the expected term sum_k q_k (1 - p_k)^2 is no
    lower at q itself, at any of 400 random points of the simplex or a step along any of its edges
    than at brier_optimal(q); the map keeps the guesses' order, and its rows are probabilities."""
    rng = np.random.default_rng(k)
    q = rng.dirichlet(np.full(k, 0.6), 500)
    q[:50, -1] = 0.0  # a guess given 0
    q /= q.sum(1, keepdims=True)
    p = brier_optimal(q)

    def term(x):
        return (q * (1 - x) ** 2).sum(1)

    best = term(p)
    assert (p >= 0).all() and np.allclose(p.sum(1), 1, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.argsort(-p, 1, kind="stable")[:, 0], np.argsort(-q, 1, kind="stable")[:, 0])
    # strictly better, mostly (the rows with a guess at 0 and K = 3 are two guesses: the identity)
    assert (best <= term(q) + 1e-12).all() and (best[50:] < term(q)[50:] - 1e-6).mean() > 0.9
    for _ in range(400):
        assert (best <= term(rng.dirichlet(np.ones(k), len(q))) + 1e-12).all()
    for i in range(k):  # move 1e-4 of mass from guess i to guess j, where i has any
        for j in range(k):
            if i != j:
                x = p.copy()
                d = np.minimum(1e-4, x[:, i])
                x[:, i] -= d
                x[:, j] += d
                assert (best <= term(x) + 1e-12).all()


def test_brier_reading_changes_brier_and_calibration_only():
    """Three guesses, exact at p 0.5 and 5 m off at 0.25 each: brier-minFDE's term (1 - 0.5)^2 = 0.25
    as given, (1 - 0.6)^2 = 0.16 read for brier (0.6 / 0.2 / 0.2); every other number is equal."""
    fut = np.stack([np.arange(1.0, 6.0), np.zeros(5)], -1)[None]
    reader = FakeReader(fut, np.ones((1, 5), bool))
    pred = np.stack([fut[0] + [5.0, 0.0], fut[0], fut[0] + [0.0, 5.0]])[None]

    def predict(batch):
        return pred[batch["index"]], np.array([[0.25, 0.5, 0.25]])

    given = score(reader, np.arange(1), {"m": predict})["m"]
    brier = score(reader, np.arange(1), {"m": predict}, probabilities="brier")["m"]
    assert given["brier_minFDE_k3"] == pytest.approx(0.25) and brier["brier_minFDE_k3"] == pytest.approx(0.16)
    same = {k for k in given if not k.startswith(("brier_", "ece_", "per_sample"))}
    assert {k: given[k] for k in same} == {k: brier[k] for k in same} and given["minFDE"] == 0.0
    with pytest.raises(ConfigError, match=r"^probabilities must be one of given, brier, got 'sharp'$"):
        score(reader, np.arange(1), {"m": predict}, probabilities="sharp")


def test_weighted_mean_single_guess_by_hand():
    """Two samples, three modes of two steps; the weighted mean is sum_k p_k x_k with p normalised
    (sample 1's 2 / 1 / 1 become 0.5 / 0.25 / 0.25), worked out on paper."""
    pred = np.array([[[[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [0.0, 10.0]], [[0.0, 0.0], [0.0, -10.0]]],
                     [[[1.0, 1.0], [4.0, 0.0]], [[3.0, 1.0], [0.0, 8.0]], [[1.0, 5.0], [0.0, 0.0]]]])  # [2, 3, 2, 2]
    prob = np.array([[0.5, 0.3, 0.2], [0.5, 0.25, 0.25]])
    mean = single_guess(pred, prob, "weighted-mean")
    # sample 0, step 2: x = 0.5 * 10 = 5, y = 0.3 * 10 - 0.2 * 10 = 1
    # sample 1, step 1: x = 0.5 + 0.75 + 0.25 = 1.5, y = 0.5 + 0.25 + 1.25 = 2; step 2: x = 2, y = 2
    assert mean == pytest.approx(np.array([[[0.0, 0.0], [5.0, 1.0]], [[1.5, 2.0], [2.0, 2.0]]]))
    assert single_guess(pred, prob * 4, "weighted-mean") == pytest.approx(mean)  # unnormalised: the same
    top = single_guess(pred, np.array([[0.2, 0.5, 0.3], [0.4, 0.4, 0.2]]), "most-probable")
    assert top.tolist() == [pred[0, 1].tolist(), pred[1, 0].tolist()]  # a tie keeps the earlier mode
    with pytest.raises(Exception, match="single guess must be one of most-probable, weighted-mean, anchor"):
        single_guess(pred, prob, "median")
    # and on random modes, against the plain loop over samples and modes
    rng = np.random.default_rng(3)
    pred, prob = rng.normal(size=(7, 6, 4, 2)), rng.random((7, 6))
    loop = np.array([sum(prob[n, k] * pred[n, k] for k in range(6)) / prob[n].sum() for n in range(7)])
    assert single_guess(pred, prob, "weighted-mean") == pytest.approx(loop, abs=1e-12)


def test_weighted_mean_is_scored_under_the_k1_keys_only():
    """Two modes 4 m either side of the truth at p 0.5 each: the most probable mode is 4 m off at
    the end, their weighted mean exact. The single-guess keys (RMSE, minADE / minFDE / MR, _k1,
    per_sample_FDE) follow the option; the best-of-K keys score the modes whatever it is."""
    fut = np.stack([np.arange(1.0, 6.0), np.zeros(5)], -1)[None]  # [1, 5, 2]
    reader = FakeReader(fut, np.ones((1, 5), bool))
    off = np.stack([np.zeros(5), np.linspace(0.8, 4.0, 5)], -1)  # lateral, growing to 4 m
    pred = np.stack([fut[0] + off, fut[0] - off])[None]

    def predict(batch):
        return pred[batch["index"]], np.array([[0.5, 0.5]])

    top = score(reader, np.arange(1), {"m": predict})["m"]
    mean = score(reader, np.arange(1), {"m": predict}, single_guess="weighted-mean")["m"]
    assert top["single_guess"] == "most-probable" and mean["single_guess"] == "weighted-mean"
    assert top["minFDE"] == top["minFDE_k1"] == pytest.approx(4.0) and top["MR"] == 1.0
    assert top["minADE"] == pytest.approx(2.4) and top["rmse"][-1] == pytest.approx(4.0)
    assert mean["minFDE"] == mean["minFDE_k1"] == mean["minADE"] == mean["MR"] == 0.0
    assert mean["rmse"] == [0.0] * 5 and mean["per_sample_FDE"].tolist() == [0.0]
    best = {k for k in top if k.endswith("_k2") or k == "per_sample_minFDE"}
    assert len(best) == 7 and all(np.all(top[k] == mean[k]) for k in best)
    assert top["minFDE_k2"] == pytest.approx(4.0) and top["brier_minFDE_k2"] == pytest.approx(4.25)
    # a one-guess predictor has no single-guess choice to record, and is scored the same either way
    lone = score(reader, np.arange(1), {"m": lambda b: pred[b["index"], :1]}, single_guess="weighted-mean")["m"]
    assert "single_guess" not in lone and lone["minFDE"] == pytest.approx(4.0)


def test_anchor_single_guess_is_mode_zero_of_a_model_that_has_one():
    """Mode 0 exact at p 0.3, mode 1 5 m off at p 0.7: the anchor reading scores mode 0 (FDE 0) for
    a predictor that says it has an anchor, the most probable mode (FDE 5) for one that does not,
    and records which; the best-of-K keys are the modes' in both."""
    fut = np.stack([np.arange(1.0, 6.0), np.zeros(5)], -1)[None]  # [1, 5, 2]
    reader = FakeReader(fut, np.ones((1, 5), bool))
    pred = np.stack([fut[0], fut[0] + [5.0, 0.0]])[None]  # [1, 2, 5, 2]
    prob = np.array([[0.3, 0.7]])
    assert single_guess(pred, prob, "anchor").tolist() == pred[:, 0].tolist()

    def anchored(batch):
        return pred[batch["index"]], prob

    def plain(batch):
        return pred[batch["index"]], prob

    anchored.anchor_mode = True
    got = score(reader, np.arange(1), {"a": anchored, "p": plain}, single_guess="anchor")
    a, p = got["a"], got["p"]
    assert a["single_guess"] == "anchor" and a["minFDE"] == a["minFDE_k1"] == 0.0 and a["MR"] == 0.0
    assert p["single_guess"] == "most-probable" and p["minFDE"] == pytest.approx(5.0) and p["MR"] == 1.0
    assert a["per_sample_FDE"].tolist() == [0.0] and p["per_sample_FDE"].tolist() == [5.0]
    for k in ("minFDE_k2", "MR_k2", "brier_minFDE_k2", "top1_hit_k2", "per_sample_minFDE"):
        assert np.all(a[k] == p[k])
    assert a["minFDE_k2"] == 0.0 and a["brier_minFDE_k2"] == pytest.approx(0.7 ** 2)


def test_model_predictor_marks_an_anchor_mode_only_where_one_was_trained():
    """model_predictor's ``anchor_mode``: K > 1 with anchor_weight > 0 only (K = 1 has one mode;
    anchor_weight 0 trains mode 0 as any other winner)."""
    import torch
    from mftraj.config import ModelConfig
    from mftraj.model.model import MFTraj
    from mftraj.model.train import model_predictor

    cpu = torch.device("cpu")
    flags = [model_predictor(MFTraj(ModelConfig(n_modes=k, anchor_weight=w)), cpu).anchor_mode
             for k, w in ((6, 1.0), (6, 0.0), (1, 1.0))]
    assert flags == [True, False, False]
