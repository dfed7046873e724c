"""Seeded urban scenarios in the exact Argoverse 2 motion-forecasting layout (``mftraj synth argoverse2``).

Writes ``<split>/<id>/scenario_<id>.parquet`` (every column of the real files, with their dtypes)
beside a placeholder ``log_map_archive_<id>.json`` (the map's top-level keys, no geometry: mftraj
never reads it). The density follows the real test scenario (58 tracks, about 22 present per
step): the AV, one focal and one to three scored vehicles and a few unscored tracks seen for the
whole 11 s, and about 50 fragments seen for 1 to 6 s, mostly vehicles and pedestrians with some
static, background and construction objects. Motion is kinematic (speed and yaw rate drift
smoothly), which is enough for tests and benches; it is not a traffic model and has no map.
Test scenarios hold the 50 observed steps only, as released. One generator per scenario
(seed, index), so a scenario does not depend on how many are written.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ...config import ConfigError
from ..formats import ARGOVERSE2

STEPS, OBSERVED, DT_S = 110, 50, 0.1
SPLIT_SHARES = (0.8, 0.1, 0.1)  # train / val / test, as the release (199,908 / 24,988 / about 25,000)
CITIES = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
# object_type shares of the fragments (about those of the real scenario's tracks)
FRAGMENT_TYPES = {"vehicle": 0.55, "pedestrian": 0.2, "static": 0.08, "riderless_bicycle": 0.05,
                  "background": 0.04, "cyclist": 0.03, "bus": 0.02, "motorcyclist": 0.01,
                  "construction": 0.01, "unknown": 0.01}
SPEED_MPS = {"vehicle": (0.0, 14.0), "bus": (0.0, 10.0), "pedestrian": (0.5, 1.8), "cyclist": (2.0, 6.0),
             "motorcyclist": (4.0, 14.0), "riderless_bicycle": (0.0, 0.0), "static": (0.0, 0.0),
             "background": (0.0, 0.0), "construction": (0.0, 0.0), "unknown": (0.0, 2.0)}
SCHEMA = ARGOVERSE2  # every column of the released files, with their dtypes


def _kinematics(rng: np.random.Generator, n: int, speed: np.ndarray, heading0: np.ndarray,
                start: np.ndarray) -> tuple[np.ndarray, ...]:
    """Positions, headings and velocities [n, STEPS] of n agents with drifting speed and yaw rate."""
    moving = speed > 0
    accel = rng.normal(0.0, 0.4, (n, 1)) + np.cumsum(rng.normal(0.0, 0.05, (n, STEPS)), 1)
    v = np.clip(speed[:, None] + np.cumsum(accel * DT_S, 1), 0.0, None) * moving[:, None]
    yaw_rate = rng.normal(0.0, 0.08, (n, 1)) + np.cumsum(rng.normal(0.0, 0.004, (n, STEPS)), 1)
    h = heading0[:, None] + np.cumsum(yaw_rate * DT_S, 1) * moving[:, None]
    vx, vy = v * np.cos(h), v * np.sin(h)
    x = start[:, :1] + np.cumsum(vx * DT_S, 1) + rng.normal(0.0, 0.02, (n, STEPS))  # sensor jitter
    y = start[:, 1:] + np.cumsum(vy * DT_S, 1) + rng.normal(0.0, 0.02, (n, STEPS))
    # the heading wrapped to [-pi, pi) by exact arithmetic: numpy's arctan2 takes a SIMD path that
    # differs from libm in the last bit on some CPUs, and the same seed must give the same files on any
    wrapped = np.remainder(h + np.pi, 2.0 * np.pi) - np.pi
    return x, y, wrapped, vx, vy


def scenario_table(seed: int, index: int, test: bool = False) -> tuple[str, pa.Table]:
    """One scenario (its id and its table, rows sorted by track then timestep)."""
    rng = np.random.default_rng([seed, index, 2])
    sid = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    n_scored, n_unscored, n_frag = int(rng.integers(1, 4)), int(rng.integers(2, 7)), int(rng.integers(40, 60))
    n_full = 2 + n_scored + n_unscored  # AV, focal, scored, unscored: seen at every step
    types = (["vehicle"] * (2 + n_scored) + list(rng.choice(["vehicle", "pedestrian", "bus"], n_unscored, p=[.8, .15, .05]))
             + list(rng.choice(list(FRAGMENT_TYPES), n_frag, p=list(FRAGMENT_TYPES.values()))))
    n = len(types)
    category = np.array([1, 3] + [2] * n_scored + [1] * n_unscored + [0] * n_frag)  # the AV is unscored
    road = rng.uniform(-np.pi, np.pi)
    lo, hi = np.array([SPEED_MPS[t] for t in types]).T
    speed = rng.uniform(lo, hi)
    speed[:2] = rng.uniform(6.0, 13.0, 2)  # the AV and the focal track drive
    # vehicles along the road (either way), everyone else in any direction
    along = np.isin(types, ["vehicle", "bus", "motorcyclist"])
    heading0 = np.where(along, road + np.pi * (rng.random(n) < 0.3), rng.uniform(-np.pi, np.pi, n))
    heading0[:2] = road
    offset = np.stack([rng.uniform(-40.0, 60.0, n), rng.uniform(-15.0, 15.0, n)], 1)
    offset[0], offset[1] = 0.0, (rng.uniform(5.0, 25.0), rng.uniform(-4.0, 4.0))
    c, s = np.cos(road), np.sin(road)
    origin = rng.uniform(0.0, 5000.0, 2)
    start = origin + offset @ np.array([[c, s], [-s, c]])
    x, y, h, vx, vy = _kinematics(rng, n, speed, heading0, start)

    present = np.zeros((n, STEPS), dtype=bool)
    present[:n_full] = True
    length = rng.integers(10, 61, n_frag)
    first = rng.integers(0, STEPS - length + 1)
    steps = np.arange(STEPS)
    present[n_full:] = (steps >= first[:, None]) & (steps < (first + length)[:, None])
    if test:
        present[:, OBSERVED:] = False
    base = int(rng.integers(10_000, 900_000))
    ids = ["AV"] + [str(base + i) for i in range(1, n)]
    track, step = np.nonzero(present)  # row-major: by track, then timestep
    rows = len(track)
    n_steps = OBSERVED if test else STEPS
    t0 = float(rng.integers(315_966_000, 315_999_000)) * 1e9
    table = pa.table({
        "observed": step < OBSERVED,
        "track_id": np.array(ids, dtype=object)[track],
        "object_type": np.array(types, dtype=object)[track],
        "object_category": category[track].astype(np.int64),
        "timestep": step.astype(np.int64),
        "position_x": x[track, step], "position_y": y[track, step], "heading": h[track, step],
        "velocity_x": vx[track, step], "velocity_y": vy[track, step],
        "scenario_id": np.full(rows, sid, dtype=object),
        "start_timestamp": np.full(rows, t0), "end_timestamp": np.full(rows, t0 + (STEPS - 1) * 1e8),
        "num_timestamps": np.full(rows, n_steps, dtype=np.int64),
        "focal_track_id": np.full(rows, ids[1], dtype=object),
        "city": np.full(rows, CITIES[int(rng.integers(len(CITIES)))], dtype=object),
        "map_id": np.full(rows, int(rng.integers(10_000, 100_000)), dtype=np.uint64),
        "slice_id": np.full(rows, str(uuid.UUID(bytes=rng.bytes(16), version=4)), dtype=object),
    }, schema=SCHEMA)  # fmt: skip
    return sid, table


def write_argoverse2(out_dir: Path, n_scenarios: int, seed: int = 0,
                     split_shares: tuple[float, float, float] = SPLIT_SHARES) -> list[Path]:
    """Write ``n_scenarios`` scenarios under ``out_dir/{train,val,test}/<id>/``; returns the files written.

    Scenario i goes to train, val or test by its own draw with ``split_shares``. The same
    arguments give the same files (ids, rows, splits).
    """
    if n_scenarios < 1:
        raise ConfigError(f"synth argoverse2: need at least 1 scenario, got {n_scenarios}")
    out_dir = Path(out_dir)
    cuts = np.cumsum(split_shares) / np.sum(split_shares)
    written = []
    for i in range(n_scenarios):
        u = np.random.default_rng([seed, i, 1]).random()
        split = ("train", "val", "test")[int(np.searchsorted(cuts, u, side="right"))]
        sid, table = scenario_table(seed, i, test=split == "test")
        folder = out_dir / split / sid
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"scenario_{sid}.parquet"
        pq.write_table(table, path, compression="snappy")
        map_path = folder / f"log_map_archive_{sid}.json"
        map_path.write_text(json.dumps({"lane_segments": {}, "drivable_areas": {}, "pedestrian_crossings": {}}))
        written += [path, map_path]
    return written
