"""The Waymo Open Motion challenge's minADE, minFDE, miss rate and mAP at 3, 5 and 8 s, overall and by agent type.

As ``waymo_open_dataset/metrics/motion_metrics.cc`` computes them with ``GetChallengeConfig()``
(:data:`CHALLENGE`): the 80 future steps at 10 Hz are scored at 2 Hz, the prediction step q
(0..15) being track step ``(q + 1) * 5 + 10``, i.e. future index ``5 q + 4`` here; the
measurement steps 5, 9 and 15 are 3, 5 and 8 s. Of each target's trajectories the first
``max_predictions`` = 6 are scored (here: the 6 most probable, the guesses being in order of
probability):

* minADE at step s: the least, over those trajectories, of the mean error over the prediction
  steps 0..s whose ground truth is valid (none valid: no measurement);
* minFDE at step s: the least error at step s (ground truth invalid there: no measurement), each
  minimum taken on its own (the trajectory of least ADE need not be the one of least FDE);
* miss rate at step s (ground truth invalid there: no measurement): 1 unless some trajectory's
  error at s, rotated into the frame of the ground truth's heading **at step s** (longitudinal
  along it, lateral across), has ``|lateral| <= lateral threshold * scale`` and ``|longitudinal|
  <= longitudinal threshold * scale``, with the thresholds of the step and ``scale`` from the
  target's speed at t (``velocity_x/y`` at step 10): 0.5 below 1.4 m/s, 1.0 above 11 m/s, linear
  in between (:func:`speed_scale`).

Each value is a mean over its measurements, per agent type (the type of the target's track) and
pooled over every type (``all``: the official ``AccumulateAcrossTypes``). Also given for K = 1, the
most probable trajectory alone.

* mAP at step s: each target is put in a trajectory-type bucket by :func:`classify` (the official
  ``ClassifyTrack`` on its states at t and at its last valid future step; right U-turns binned
  with right turns); each of its trajectories, most confident first, is a sample (its confidence,
  and true positive if it is not a miss and no more confident one was); a target counts once in
  its bucket's total where the truth is valid at s. A bucket's average precision is the area
  under its precision envelope (:func:`average_precision`, samples of equal confidence false
  positives first), and mAP the mean over the buckets that have samples.

Not computed: the overlap rate (it needs every other agent's boxes over the future); see
docs/datasets.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

# GetChallengeConfig(): 10 Hz tracks scored at 2 Hz, 10 history samples + current, 80 future
CHALLENGE = {"track_hz": 10, "prediction_hz": 2, "history": 10, "future": 80, "max_predictions": 6,
             "speed_lower": 1.4, "speed_upper": 11.0, "scale_lower": 0.5, "scale_upper": 1.0}
# seconds -> (measurement step, lateral, longitudinal miss threshold in m)
STEPS = {3: (5, 1.0, 2.0), 5: (9, 1.8, 3.6), 8: (15, 3.0, 6.0)}
RATIO = CHALLENGE["track_hz"] // CHALLENGE["prediction_hz"]
STATE = ("x", "y", "heading", "vx", "vy")


def speed_scale(speed: np.ndarray) -> np.ndarray:
    """The miss thresholds' scale for speeds (m/s) at t: 0.5 below 1.4, 1.0 above 11, linear between."""
    c = CHALLENGE
    v = np.asarray(speed, dtype=np.float64)
    frac = (v - c["speed_lower"]) / (c["speed_upper"] - c["speed_lower"])
    mid = c["scale_lower"] + (c["scale_upper"] - c["scale_lower"]) * frac
    return np.where(v < c["speed_lower"], c["scale_lower"], np.where(v > c["speed_upper"], c["scale_upper"], mid))


def future_index(prediction_step: int | np.ndarray) -> int | np.ndarray:
    """The index into the 80 future steps (0 = the step after t) of a 2 Hz prediction step."""
    return (np.asarray(prediction_step) + 1) * RATIO - 1


def per_target(err_xy: np.ndarray, mask: np.ndarray, heading: np.ndarray, speed: np.ndarray, k: int) -> dict:
    """Per target and measurement second, the values of the ``k`` first trajectories.

    ``err_xy`` [N, K, F, 2] prediction minus truth in the scene frame (any frame in which
    ``heading`` [N, F], the truth's heading at each future step, is measured), ``mask`` [N, F]
    the truth's validity, ``speed`` [N] at t. Returns ``{seconds: {"ade", "fde", "miss"}}``, each
    [N] with NaN where the official code takes no measurement.
    """
    e = np.asarray(err_xy, dtype=np.float64)[:, :k]
    dist = np.hypot(e[..., 0], e[..., 1])  # [N, k, F]
    scale = speed_scale(speed)
    out = {}
    for sec, (step, lat_thr, lon_thr) in STEPS.items():
        idx = future_index(np.arange(step + 1))
        m = mask[:, idx]  # [N, s+1]
        n = m.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            ade = np.where(n > 0, (np.where(m[:, None], dist[:, :, idx], 0.0).sum(2) / n[:, None]).min(1), np.nan)
        f = int(idx[-1])
        ok = mask[:, f]
        fde = np.where(ok, dist[:, :, f].min(1), np.nan)
        c, s = np.cos(heading[:, f])[:, None], np.sin(heading[:, f])[:, None]
        lon = e[:, :, f, 0] * c + e[:, :, f, 1] * s
        lat = -e[:, :, f, 0] * s + e[:, :, f, 1] * c
        each = (np.abs(lat) <= lat_thr * scale[:, None]) & (np.abs(lon) <= lon_thr * scale[:, None])  # [N, k]
        hit = each.any(1)
        out[sec] = {"ade": ade, "fde": fde, "miss": np.where(ok, (~hit).astype(np.float64), np.nan), "hit": each,
                    "valid": ok}
    return out


# ClassifyTrack's constants (motion_metrics_utils.cc)
MAX_SPEED_STATIONARY, MAX_DISPLACEMENT_STATIONARY = 2.0, 5.0  # m/s, m
MAX_LATERAL_STRAIGHT, MIN_LONGITUDINAL_U_TURN, MAX_HEADING_STRAIGHT = 5.0, -5.0, np.pi / 6.0
TRAJECTORY_TYPES = ("stationary", "straight", "straight_right", "straight_left", "right_turn", "left_turn",
                    "left_u_turn")  # right U-turns are binned with right turns, as the official mAP does


def classify(start: dict[str, np.ndarray], end: dict[str, np.ndarray]) -> np.ndarray:
    """The trajectory type [N] (an index of :data:`TRAJECTORY_TYPES`, -1: no valid future state) of
    targets from their states at t and at their last valid future step (``x, y, heading, vx, vy``
    each [N], NaN where none): the official ``ClassifyTrack``, whose heading difference is not wrapped."""
    dx, dy = end["x"] - start["x"], end["y"] - start["y"]
    c, s = np.cos(-start["heading"]), np.sin(-start["heading"])
    nx, ny = dx * c - dy * s, dx * s + dy * c  # the displacement in the frame of the heading at t
    dh = (end["heading"] - start["heading"]).astype(np.float32)
    fast = np.maximum(np.hypot(start["vx"], start["vy"]), np.hypot(end["vx"], end["vy"]))
    with np.errstate(invalid="ignore"):
        t = np.where(np.abs(dh) < MAX_HEADING_STRAIGHT, np.where(np.abs(ny) < MAX_LATERAL_STRAIGHT, 1, np.where(ny < 0, 2, 3)),
                     np.where((dh < -MAX_HEADING_STRAIGHT) & (ny < 0), 4, np.where(nx < MIN_LONGITUDINAL_U_TURN, 6, 5)))
        t = np.where((fast < MAX_SPEED_STATIONARY) & (np.hypot(dx, dy) < MAX_DISPLACEMENT_STATIONARY), 0, t)
    return np.where(np.isnan(end["x"]), -1, t)


def average_precision(confidence: np.ndarray, true_positive: np.ndarray, total: int) -> float:
    """The official ``ComputeMeanAveragePrecision`` of one bucket: samples by falling confidence (ties:
    false positives first), precision and recall (of ``total`` targets) after each, and the area under
    the precision envelope, walked from the last sample back."""
    if len(confidence) == 0:
        return 0.0
    tp = np.asarray(true_positive, bool)[np.lexsort((np.asarray(true_positive, bool), -np.asarray(confidence)))]
    cum = np.cumsum(tp)
    precision, recall = cum / np.arange(1, len(tp) + 1), cum / total
    hp, hr, area = precision[-1], recall[-1], 0.0
    for i in range(len(tp) - 1, -1, -1):
        if precision[i] > hp:
            area += hp * (hr - recall[i])
            hp, hr = precision[i], recall[i]
    return float(area + hr * hp)


class WaymoMetricSums:
    """The challenge metrics of one predictor over a split, accumulated batch by batch.

    :meth:`add` takes a batch's errors [B, K, F, 2] in the scene frame (guesses in order of
    probability), the truth's mask [B, F], heading [B, F], speed at t [B] and agent type [B].
    :meth:`result` gives ``{"k1": {type or "all": {"3s": {"minADE", "minFDE", "MR", "n_ADE",
    "n_FDE", "n_MR"}, "5s": ..., "8s": ...}}, "k6": ...}``; for K > 1 also ``k<min(K, 6)>``, the
    challenge's best of its first six (a model of three guesses has ``k3``).
    """

    def __init__(self, k: int):
        # the challenge scores the first max_predictions (6) trajectories, or all of fewer
        self.ks = (1,) if k == 1 else (1, min(k, CHALLENGE["max_predictions"]))
        self.sums: dict[tuple[int, str, int], np.ndarray] = {}
        self.ap: dict[tuple[int, str, int, int], list] = {}  # (k, type, s, trajectory type) -> confidences, tps, targets

    def add(self, err_xy: np.ndarray, mask: np.ndarray, heading: np.ndarray, speed: np.ndarray,
            agent_type: np.ndarray, prob: np.ndarray | None = None, trajectory_type: np.ndarray | None = None) -> None:
        """``prob`` [B, K] the guesses' confidences (falling) and ``trajectory_type`` [B] (:func:`classify`):
        both given, the mAP samples are kept too."""
        types = np.asarray(agent_type, dtype=object)
        for kk in self.ks:
            for sec, vals in per_target(err_xy, mask, heading, speed, kk).items():
                for t in np.unique(types):
                    sel = types == t
                    acc = self.sums.setdefault((kk, str(t), sec), np.zeros(6))
                    for j, name in enumerate(("ade", "fde", "miss")):
                        v = vals[name][sel]
                        v = v[~np.isnan(v)]
                        acc[2 * j] += v.sum()
                        acc[2 * j + 1] += len(v)
                    if prob is None or trajectory_type is None:
                        continue
                    hit = vals["hit"][sel]
                    first = hit & (np.cumsum(hit, 1) == 1)  # a true positive only where none more confident was
                    keep = vals["valid"][sel] & (trajectory_type[sel] >= 0)
                    for tt in np.unique(trajectory_type[sel][keep]):
                        b = keep & (trajectory_type[sel] == tt)
                        bucket = self.ap.setdefault((kk, str(t), sec, int(tt)), [[], [], 0])
                        bucket[0].append(np.asarray(prob, np.float64)[sel][b, :kk].ravel())
                        bucket[1].append(first[b].ravel())
                        bucket[2] += int(b.sum())

    def result(self) -> dict:
        out: dict = {}
        for kk in self.ks:
            table = {}
            types = sorted({t for (k2, t, _) in self.sums if k2 == kk})
            for t in ["all", *types]:
                table[t] = {}
                for sec in STEPS:
                    acc = sum((v for (k2, t2, s2), v in self.sums.items() if k2 == kk and s2 == sec and t in ("all", t2)),
                              np.zeros(6))
                    with np.errstate(invalid="ignore", divide="ignore"):
                        mean = [float(acc[2 * j] / acc[2 * j + 1]) if acc[2 * j + 1] else float("nan") for j in range(3)]
                    table[t][f"{sec}s"] = {"minADE": mean[0], "minFDE": mean[1], "MR": mean[2],
                                           "n_ADE": int(acc[1]), "n_FDE": int(acc[3]), "n_MR": int(acc[5])}
                    aps = []
                    for tt in range(len(TRAJECTORY_TYPES)):  # the buckets pooled over the types for "all"
                        parts = [v for (k2, t2, s2, tt2), v in self.ap.items()
                                 if k2 == kk and s2 == sec and tt2 == tt and t in ("all", t2)]
                        conf = np.concatenate([c for p in parts for c in p[0]]) if parts else np.zeros(0)
                        if len(conf):
                            tps = np.concatenate([x for p in parts for x in p[1]])
                            aps.append(average_precision(conf, tps, sum(p[2] for p in parts)))
                    if self.ap:
                        table[t][f"{sec}s"]["mAP"] = float(np.mean(aps)) if aps else 0.0
            out[f"k{kk}"] = table
        return out


def target_states(out_dir: Path, chunks, idx: np.ndarray, future: int) -> dict[str, np.ndarray]:
    """For samples ``idx`` of a preprocessed folder (``chunks``: its manifest's, in index order), what
    the challenge metrics need beyond the batch: ``heading`` [N, F] of the target at each future
    step (NaN where unobserved), ``speed`` [N] at t and ``agent_type`` [N], read from the
    ``tracks`` files one chunk at a time; and ``trajectory_type`` [N] (:func:`classify`) from its
    states at t and at its last observed future step."""
    idx = np.asarray(idx, dtype=np.int64)
    heading = np.full((len(idx), future), np.nan)
    speed = np.full(len(idx), np.nan)
    agent_type = np.full(len(idx), "unknown", dtype=object)
    states = {k: {col: np.full(len(idx), np.nan) for col in STATE} for k in ("start", "end")}
    order = np.argsort(idx, kind="stable")
    start = 0
    for c in chunks:
        s = pl.read_parquet(c.path(out_dir, "samples"), columns=["scene", "agent", "frame"])
        lo, hi = np.searchsorted(idx[order], [start, start + s.height])
        if hi > lo:
            pos = order[lo:hi]
            want = s[idx[pos] - start].with_columns(pos=pl.Series(pos))
            tr = pl.read_parquet(c.path(out_dir, "tracks"), columns=["scene", "agent", "frame", "observed", "x", "y",
                                                                       "heading", "vx", "vy", "agent_type"])
            j = (want.join(tr.filter(pl.col("observed")), on=["scene", "agent"], suffix="_track")
                 .with_columns(d=pl.col("frame_track") - pl.col("frame")).filter(pl.col("d").is_between(0, future)))
            now = j.filter(pl.col("d") == 0)
            p = now["pos"].to_numpy()
            speed[p] = np.hypot(now["vx"].to_numpy(), now["vy"].to_numpy())
            agent_type[p] = now["agent_type"].to_numpy()
            fut = j.filter(pl.col("d") > 0)
            heading[fut["pos"].to_numpy(), fut["d"].to_numpy() - 1] = fut["heading"].to_numpy()
            last = fut.sort("pos", "d").group_by("pos", maintain_order=True).last()
            for name, rows in (("start", now), ("end", last)):
                for col in STATE:
                    states[name][col][rows["pos"].to_numpy()] = rows[col].to_numpy()
        start += s.height
    return {"heading": heading, "speed": speed, "agent_type": agent_type,
            "trajectory_type": classify(states["start"], states["end"])}


METRICS = ("minADE", "minFDE", "MR", "mAP")


def markdown(name: str, result: dict) -> list[str]:
    """Lines of a table of one predictor's challenge metrics: one row per agent type and K."""
    lines = [f"\n{name}: Waymo Open Motion challenge metrics (2 Hz, speed-scaled misses; K = the first K most "
             "probable trajectories)", "",
             "| K | agent type | " + " | ".join(f"{m} {s}s" for s in STEPS for m in METRICS) + " | targets |",
             "|---" * (3 + len(METRICS) * len(STEPS)) + "|"]
    for kk, table in result.items():
        for t, by_sec in table.items():
            cells = [f"{by_sec[f'{s}s'].get(m, float('nan')):.3f}" for s in STEPS for m in METRICS]
            lines.append(f"| {kk[1:]} | {t} | " + " | ".join(cells) + f" | {by_sec['3s']['n_FDE']} |")
    return lines
