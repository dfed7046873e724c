"""Seeded scenarios in the Waymo Open Motion wire format (``mftraj synth waymo``).

Writes ``training/training.tfrecord-NNNNN-of-MMMMM``, ``validation/...`` and ``testing/...``: TFRecord
shards of serialized ``Scenario`` messages (the fields :mod:`mftraj.pipeline.adapters.waymo` reads,
with scenario.proto's field numbers, serialized by the protobuf runtime through that module's
schema, framed by :mod:`mftraj.pipeline.tfrecord`), ``shard_scenarios`` scenarios per shard.
Each scenario: 91 steps at 10 Hz with ``current_time_index`` 10 (testing: the 11 observed steps
only, as released); the SDC (a vehicle seen throughout), one to eight ``tracks_to_predict`` of
every agent type (valid at step 10; vehicles, pedestrians and cyclists in about the release's
shares), up to two ``objects_of_interest``, and 30-80 other tracks seen for part of the scenario,
some with dropped steps inside their span. No map: a map-free reader skips it (the real
scenario's record is 953 KB, mostly map; these are about 100-250 KB). Motion is kinematic (speed and
yaw rate drift smoothly), for tests and benches, not a traffic model. One generator per scenario
(seed, index), so a scenario does not depend on how many are written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..adapters.waymo import MESSAGES, STEPS, T_STEP
from ..tfrecord import write_records

DT_S = 0.1
SPLITS = (("training", 0.8), ("validation", 0.1), ("testing", 0.1))  # the release: 487k / 44k / 44k
# object_type codes (scenario.proto): 1 vehicle, 2 pedestrian, 3 cyclist, 4 other
TYPE_SHARES = {1: 0.7, 2: 0.22, 3: 0.06, 4: 0.02}
SPEED_MPS = {1: (0.0, 15.0), 2: (0.3, 1.8), 3: (2.0, 7.0), 4: (0.0, 1.0)}
SIZE_M = {1: (4.6, 2.0, 1.6), 2: (0.8, 0.8, 1.8), 3: (1.9, 0.8, 1.7), 4: (1.0, 1.0, 1.0)}


def _kinematics(rng: np.random.Generator, speed: np.ndarray, heading0: np.ndarray, start: np.ndarray):
    """Positions, headings and velocities [n, STEPS] of agents with drifting speed and yaw rate."""
    n = len(speed)
    moving = speed > 0.2
    accel = rng.normal(0.0, 0.3, (n, 1)) + np.cumsum(rng.normal(0.0, 0.05, (n, STEPS)), 1)
    v = np.clip(speed[:, None] + np.cumsum(accel * DT_S, 1), 0.0, None) * moving[:, None]
    yaw_rate = rng.normal(0.0, 0.06, (n, 1)) + np.cumsum(rng.normal(0.0, 0.004, (n, STEPS)), 1)
    h = heading0[:, None] + np.cumsum(yaw_rate * DT_S, 1) * moving[:, None]
    vx, vy = v * np.cos(h), v * np.sin(h)
    x = start[:, :1] + np.cumsum(vx * DT_S, 1)
    y = start[:, 1:] + np.cumsum(vy * DT_S, 1)
    return x, y, np.remainder(h + np.pi, 2.0 * np.pi) - np.pi, vx, vy


def scenario(seed: int, index: int, test: bool = False):
    """One generated ``Scenario`` message (testing: the 11 observed steps only)."""
    rng = np.random.default_rng([seed, index, 39])
    n_predict, n_other = int(rng.integers(1, 9)), int(rng.integers(30, 81))
    n = 1 + n_predict + n_other
    codes = list(TYPE_SHARES)
    types = np.array([1] + list(rng.choice(codes[:3], n_predict, p=[0.6, 0.3, 0.1]))
                     + list(rng.choice(codes, n_other, p=list(TYPE_SHARES.values()))))
    lo, hi = np.array([SPEED_MPS[t] for t in types]).T
    speed = rng.uniform(lo, hi)
    speed[0] = rng.uniform(5.0, 13.0)
    road = rng.uniform(-np.pi, np.pi)
    heading0 = np.where(types == 1, road + np.pi * (rng.random(n) < 0.3), rng.uniform(-np.pi, np.pi, n))
    heading0[0] = road
    offset = np.stack([rng.uniform(-60.0, 60.0, n), rng.uniform(-25.0, 25.0, n)], 1)
    offset[0] = 0.0
    offset[1 : 1 + n_predict] *= 0.5  # the tracks to predict near the SDC, as selected in the release
    c, s = np.cos(road), np.sin(road)
    start = rng.uniform(-8000.0, 8000.0, 2) + offset @ np.array([[c, s], [-s, c]])
    x, y, h, vx, vy = _kinematics(rng, speed, heading0, start)
    z = rng.normal(0.0, 0.3, n)
    # validity: the SDC throughout; a track to predict from <= step 10 to the end (a few drop a step
    # or leave early); the others over a span of 10-91 steps anywhere, some with dropped steps
    valid = np.zeros((n, STEPS), bool)
    valid[0] = True
    for k in range(1, n):
        if k <= n_predict:
            a, b = int(rng.integers(0, T_STEP + 1)), STEPS if rng.random() < 0.85 else int(rng.integers(60, STEPS))
        else:
            span = int(rng.integers(10, STEPS + 1))
            a = int(rng.integers(0, STEPS - span + 1))
            b = a + span
        valid[k, a:b] = True
        if rng.random() < 0.2:  # dropped steps inside the span
            drop = rng.integers(a, b, int(rng.integers(1, 4)))
            valid[k, drop] = False
        if k <= n_predict:
            valid[k, T_STEP] = True
    ids = rng.choice(np.arange(1, 5000), n, replace=False)
    order = rng.permutation(n)  # the SDC and the targets anywhere in the track list
    steps = T_STEP + 1 if test else STEPS
    msg = MESSAGES["Scenario"]()
    msg.scenario_id = rng.bytes(8).hex()
    msg.timestamps_seconds.extend(round(k * DT_S, 5) for k in range(steps))
    msg.current_time_index = T_STEP
    for k in order:
        t = msg.tracks.add(id=int(ids[k]), object_type=int(types[k]))
        ln, wd, ht = (float(v) * rng.uniform(0.85, 1.15) for v in SIZE_M[int(types[k])])
        for j in range(steps):
            if valid[k, j]:
                t.states.add(center_x=float(x[k, j]), center_y=float(y[k, j]), center_z=float(z[k]), length=ln,
                             width=wd, height=ht, heading=float(h[k, j]), velocity_x=float(vx[k, j]),
                             velocity_y=float(vy[k, j]), valid=True)
            else:
                t.states.add(valid=False)
    pos = np.argsort(order)  # track k's index in the message
    msg.sdc_track_index = int(pos[0])
    for k in range(1, 1 + n_predict):
        msg.tracks_to_predict.add(track_index=int(pos[k]), difficulty=int(rng.integers(1, 3)))
    msg.objects_of_interest.extend(int(ids[k]) for k in range(1, 1 + min(n_predict, int(rng.integers(0, 3)))))
    return msg


def write_waymo(out_dir: Path, n_scenarios: int, seed: int = 0, shard_scenarios: int = 100) -> list[Path]:
    """``n_scenarios`` scenarios over the three split folders (80 / 10 / 10 %, each split at least
    one where there are three or more), ``shard_scenarios`` per shard; the files written."""
    out_dir = Path(out_dir)
    counts = [max(1, round(n_scenarios * share)) if n_scenarios >= 3 else 0 for _, share in SPLITS[1:]]
    counts = [n_scenarios - sum(counts), *counts]
    files, first = [], 0
    for (folder, _), count in zip(SPLITS, counts):
        shards = -(-count // shard_scenarios)
        (out_dir / folder).mkdir(parents=True, exist_ok=True)
        for i in range(shards):
            lo, hi = first + i * shard_scenarios, first + min(count, (i + 1) * shard_scenarios)
            path = out_dir / folder / f"{folder}.tfrecord-{i:05d}-of-{shards:05d}"
            write_records(path, (scenario(seed, j, test=folder == "testing").SerializeToString() for j in range(lo, hi)))
            files.append(path)
        first += count
    return files
