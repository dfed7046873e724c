"""The Waymo Open Motion challenge metrics (model/womd_metrics.py) against values computed by hand:
the speed scale of the miss thresholds at both bounds and between, the 2 Hz measurement steps, the
lateral / longitudinal miss in the frame of the truth's heading at the measurement step, minADE and
minFDE as separate minima over the first K trajectories, no measurement where the truth is invalid,
and the per-type and pooled means."""

from __future__ import annotations

import numpy as np
import pytest
from mftraj.model.womd_metrics import STEPS, WaymoMetricSums, future_index, per_target, speed_scale

F = 80


def test_speed_scale_at_both_bounds_and_between() -> None:
    got = speed_scale(np.array([0.0, 1.0, 1.4, 6.2, 11.0, 11.5, 30.0]))
    # below 1.4 m/s: 0.5; at 1.4 the line starts at 0.5; 6.2 is half way to 11 -> 0.75; from 11: 1.0
    np.testing.assert_allclose(got, [0.5, 0.5, 0.5, 0.75, 1.0, 1.0, 1.0])
    assert speed_scale(np.array([1.4 + 0.96]))[0] == pytest.approx(0.5 + 0.5 * 0.1)  # a tenth of the way


def test_measurement_steps_are_the_challenge_2hz_steps() -> None:
    # prediction step q is track step (q + 1) * 5 + 10, i.e. future index 5 q + 4 (index 0: the step after t)
    assert [int(future_index(STEPS[s][0])) for s in (3, 5, 8)] == [29, 49, 79]  # 3.0, 5.0, 8.0 s after t
    assert STEPS == {3: (5, 1.0, 2.0), 5: (9, 1.8, 3.6), 8: (15, 3.0, 6.0)}


def _one(err_at: dict[int, tuple[float, float]], heading: float = 0.0, speed: float = 20.0, k: int = 1):
    """One target, ``k`` trajectories with the error vectors ``err_at`` {future index: (dx, dy)} (else 0)."""
    e = np.zeros((1, k, F, 2))
    for f, v in err_at.items():
        e[0, :, f] = v
    return per_target(e, np.ones((1, F), bool), np.full((1, F), heading), np.array([speed]), k)


@pytest.mark.parametrize("speed,scale", [(20.0, 1.0), (0.5, 0.5), (6.2, 0.75)])
def test_miss_thresholds_scale_with_the_speed_at_t(speed, scale) -> None:
    for sec, (_, lat, lon) in STEPS.items():
        f = int(future_index(STEPS[sec][0]))
        # heading 0: x is longitudinal, y lateral; just inside and just outside each scaled threshold
        assert _one({f: (0.0, 0.99 * lat * scale)}, speed=speed)[sec]["miss"][0] == 0
        assert _one({f: (0.0, 1.01 * lat * scale)}, speed=speed)[sec]["miss"][0] == 1
        assert _one({f: (0.99 * lon * scale, 0.0)}, speed=speed)[sec]["miss"][0] == 0
        assert _one({f: (-1.01 * lon * scale, 0.0)}, speed=speed)[sec]["miss"][0] == 1
        # both inside, but an error at another step does not count
        assert _one({f: (0.9 * lon * scale, -0.9 * lat * scale), f - 1: (100.0, 100.0)}, speed=speed)[sec]["miss"][0] == 0


def test_the_miss_is_measured_in_the_frame_of_the_truth_heading_at_the_step() -> None:
    f8 = 79
    # heading pi/2 at 8 s: an error of 5 m along y is longitudinal (threshold 6 m), along x lateral (3 m)
    assert _one({f8: (0.0, 5.0)}, heading=np.pi / 2)[8]["miss"][0] == 0
    assert _one({f8: (5.0, 0.0)}, heading=np.pi / 2)[8]["miss"][0] == 1
    # the heading at t does not matter, the one at the measurement step does
    e = np.zeros((1, 1, F, 2))
    e[0, 0, f8] = (0.0, 5.0)
    heading = np.zeros((1, F))
    heading[0, f8] = np.pi / 2
    assert per_target(e, np.ones((1, F), bool), heading, np.array([20.0]), 1)[8]["miss"][0] == 0
    heading[0, f8] = 0.0
    assert per_target(e, np.ones((1, F), bool), heading, np.array([20.0]), 1)[8]["miss"][0] == 1
    # 45 degrees: (3, 3) is 4.24 m longitudinal and 0 lateral: a hit; (3, -3) is 4.24 m lateral: a miss
    assert _one({f8: (3.0, 3.0)}, heading=np.pi / 4)[8]["miss"][0] == 0
    assert _one({f8: (3.0, -3.0)}, heading=np.pi / 4)[8]["miss"][0] == 1


def test_min_ade_and_min_fde_are_separate_minima_over_the_first_k_at_2hz() -> None:
    e = np.zeros((1, 7, F, 2))
    e[0, 0, :, 0] = 1.0  # trajectory 0: 1 m off everywhere: ADE 1, FDE 1
    e[0, 1, 29, 0] = 4.0  # trajectory 1: exact but at 3 s (index 29), 4 m off: ADE 4/6 at 3 s, FDE 4
    e[0, 1, 30:, 0] = 9.0  # beyond 3 s it is far off (not in the 3 s numbers)
    e[0, 2:6] = 50.0  # trajectories 2-5: far off
    e[0, 6] = 0.0  # trajectory 6, the 7th: perfect, but only the first 6 count
    e[0, 1, 3, 0] = 100.0  # an error at a 10 Hz step between the 2 Hz ones (index 3) is not scored
    out = per_target(e, np.ones((1, F), bool), np.zeros((1, F)), np.array([20.0]), 6)
    assert out[3]["ade"][0] == pytest.approx(4 / 6) and out[3]["fde"][0] == pytest.approx(1.0)
    assert out[3]["miss"][0] == 0  # trajectory 0: 1 m longitudinal at 3 s is inside 2 m
    # 8 s: trajectory 0 gives ADE 1 and FDE 1; trajectory 1 is 9 m off after 3 s
    assert out[8]["ade"][0] == pytest.approx(1.0) and out[8]["fde"][0] == pytest.approx(1.0)
    seven = per_target(e, np.ones((1, F), bool), np.zeros((1, F)), np.array([20.0]), 7)
    assert seven[8]["fde"][0] == 0.0 and seven[8]["ade"][0] == 0.0


def test_invalid_truth_is_no_measurement() -> None:
    e = np.zeros((2, 1, F, 2))
    e[:, 0, :, 1] = 0.5
    e[0, 0, 9, 1] = 3.5  # index 9 is 2 Hz step 1 (1 s)
    mask = np.ones((2, F), bool)
    mask[0, 29] = False  # target 0: no truth at 3 s -> no FDE and no miss at 3 s, but an ADE over the rest
    mask[1, future_index(np.arange(6))] = False  # target 1: no truth at any 2 Hz step up to 3 s
    out = per_target(e, mask, np.zeros((2, F)), np.array([20.0, 20.0]), 1)
    assert np.isnan(out[3]["fde"][0]) and np.isnan(out[3]["miss"][0])
    assert out[3]["ade"][0] == pytest.approx((0.5 * 4 + 3.5) / 5)  # 5 valid 2 Hz steps of 6
    assert np.isnan(out[3]["ade"][1]) and np.isnan(out[3]["fde"][1])
    assert out[5]["fde"][1] == pytest.approx(0.5) and out[5]["ade"][1] == pytest.approx(0.5)  # steps 6..9 valid

    acc = WaymoMetricSums(1)
    acc.add(e, mask, np.zeros((2, F)), np.array([20.0, 20.0]), np.array(["vehicle", "vehicle"]))
    r = acc.result()["k1"]["all"]["3s"]
    assert (r["n_ADE"], r["n_FDE"], r["n_MR"]) == (1, 0, 0) and np.isnan(r["minFDE"])


def test_means_by_agent_type_and_pooled() -> None:
    acc = WaymoMetricSums(6)
    e = np.zeros((3, 6, F, 2))
    e[0, :, :, 0] = 1.0  # a vehicle 1 m off
    e[1, :, :, 0] = 3.0  # a vehicle 3 m off (a miss at 3 s: longitudinal threshold 2 m)
    e[2, :, :, 1] = 0.8  # a pedestrian, slow (scale 0.5): 0.8 m lateral > 0.5 m at 3 s, < 1.5 m at 8 s
    acc.add(e, np.ones((3, F), bool), np.zeros((3, F)), np.array([20.0, 20.0, 1.0]),
            np.array(["vehicle", "vehicle", "pedestrian"]))
    r = acc.result()
    assert set(r) == {"k1", "k6"} and set(r["k6"]) == {"all", "pedestrian", "vehicle"}
    v, p, a = r["k6"]["vehicle"], r["k6"]["pedestrian"], r["k6"]["all"]
    assert v["3s"]["minFDE"] == pytest.approx(2.0) and v["3s"]["MR"] == pytest.approx(0.5)
    assert p["3s"]["MR"] == 1.0 and p["8s"]["MR"] == 0.0 and p["8s"]["minADE"] == pytest.approx(0.8)
    # pooled over the three targets, not a mean of the two type means
    assert a["3s"]["minFDE"] == pytest.approx((1 + 3 + 0.8) / 3) and a["3s"]["MR"] == pytest.approx(2 / 3)
    assert a["8s"]["n_FDE"] == 3 and a["8s"]["MR"] == pytest.approx(0.0)
    assert WaymoMetricSums(1).ks == (1,) and WaymoMetricSums(3).ks == (1, 3) and WaymoMetricSums(10).ks == (1, 6)


def test_average_precision_by_hand() -> None:
    from mftraj.model.womd_metrics import average_precision

    # sorted (0.9 T) (0.8 F) (0.7 T) of 3 targets: precision 1, 1/2, 2/3 at recall 1/3, 1/3, 2/3; the
    # envelope from the back: 2/3 over recall (1/3, 2/3], then 1 over [0, 1/3]: 2/9 + 1/3 = 5/9
    assert average_precision(np.array([0.7, 0.9, 0.8]), np.array([True, True, False]), 3) == pytest.approx(5 / 9)
    # a tie: the false positive counts first, so the true one's precision is 1/2, not 1
    assert average_precision(np.array([0.5, 0.5]), np.array([True, False]), 1) == pytest.approx(0.5)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 2) == 0.0


def test_classify_follows_the_official_thresholds() -> None:
    from mftraj.model.womd_metrics import TRAJECTORY_TYPES, classify

    # (end x, end y, end heading, end speed) from the origin heading +x at 10 m/s
    cases = {"stationary": (3.0, 0.0, 0.0, 0.0), "straight": (50.0, 4.0, 0.2, 10.0),
             "straight_left": (50.0, 6.0, 0.2, 10.0), "straight_right": (50.0, -6.0, -0.2, 10.0),
             "right_turn": (20.0, -20.0, -np.pi / 2, 10.0), "left_turn": (20.0, 20.0, np.pi / 2, 10.0),
             "left_u_turn": (-6.0, 10.0, np.pi, 10.0)}
    cases["right u-turn"] = (-6.0, -10.0, -np.pi, 10.0)  # binned with right turns
    ex, ey, eh, ev = (np.array(v) for v in zip(*cases.values()))
    n = len(ex)
    start = {"x": np.zeros(n), "y": np.zeros(n), "heading": np.zeros(n), "vx": np.full(n, 10.0), "vy": np.zeros(n)}
    start["vx"][0] = 0.0
    end = {"x": ex, "y": ey, "heading": eh, "vx": ev * np.cos(eh), "vy": ev * np.sin(eh)}
    got = [TRAJECTORY_TYPES[i] for i in classify(start, end)]
    assert got == [*list(cases)[:-1], "right_turn"]
    end["x"] = np.where(np.arange(n) == 1, np.nan, ex)
    assert classify(start, end)[1] == -1  # no valid future state: no bucket


def test_map_of_one_bucket_through_the_sums() -> None:
    # two straight vehicles at 8 s: target 0's second guess hits (first misses), target 1 none hits
    e = np.full((2, 2, F, 2), 50.0)
    e[0, 1] = 0.0
    prob = np.array([[0.6, 0.4], [0.7, 0.3]])
    acc = WaymoMetricSums(2)
    acc.add(e, np.ones((2, F), bool), np.zeros((2, F)), np.array([20.0, 20.0]), np.array(["vehicle", "vehicle"]),
            prob, np.array([1, 1]))
    # samples by confidence: 0.7 F, 0.6 F, 0.4 T, 0.3 F of 2 targets: precision 1/3 at recall 1/2
    # is the envelope over [0, 1/2]: AP = 1/6
    assert acc.result()["k2"]["vehicle"]["8s"]["mAP"] == pytest.approx(1 / 6)
    assert acc.result()["k1"]["all"]["8s"]["mAP"] == 0.0  # the first guesses never hit
