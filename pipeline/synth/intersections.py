"""Seeded road users at intersections, written in the INTERACTION and drone (inD, rounD, exiD, uniD) layouts.

No real rows of these datasets may be shipped (their licences), so the tests and benches read
these files. The motion is kinematic (speed and yaw rate drift smoothly; pedestrians walk,
cyclists ride, vehicles drive), enough to exercise every stage; it is not a traffic model and
has no map. The layouts are the real ones as far as public sources establish them
(:mod:`mftraj.pipeline.formats`, ``docs/datasets.md``). One generator per recording or case
(seed, dataset, index), so one file does not depend on how many are written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from ...config import DATASETS, ConfigError
from ..formats import (
    EXID_TRACKS_EXTRA,
    INTERACTION_CASES,
    INTERACTION_PEDESTRIAN,
    INTERACTION_TEST_EXTRA,
    INTERACTION_VEHICLE,
    LEVELX_RATE_HZ,
    LEVELX_RECORDING_META,
    LEVELX_TRACKS,
    LEVELX_TRACKS_META,
)
from .config import SynthConfig

# class -> (share, speed range m/s, length m, width m); VRUs have no box (0 x 0, as released)
DRONE_CLASSES = {
    "ind": {"car": (0.55, (4.0, 12.0), 4.5, 1.8), "truck_bus": (0.05, (3.0, 9.0), 10.0, 2.5),
            "pedestrian": (0.25, (0.8, 1.8), 0.0, 0.0), "bicycle": (0.15, (2.5, 6.0), 0.0, 0.0)},
    "round": {"car": (0.6, (4.0, 12.0), 4.5, 1.8), "van": (0.1, (4.0, 11.0), 5.5, 2.0),
              "truck": (0.05, (3.0, 9.0), 10.0, 2.5), "bus": (0.03, (3.0, 9.0), 12.0, 2.5),
              "motorcycle": (0.02, (5.0, 13.0), 2.2, 0.8), "bicycle": (0.1, (2.5, 6.0), 0.0, 0.0),
              "pedestrian": (0.1, (0.8, 1.8), 0.0, 0.0)},
    "exid": {"car": (0.75, (18.0, 33.0), 4.6, 1.9), "van": (0.08, (18.0, 30.0), 5.5, 2.0),
             "truck": (0.15, (20.0, 25.0), 15.0, 2.5), "motorcycle": (0.02, (20.0, 35.0), 2.2, 0.8)},
    "unid": {"car": (0.4, (3.0, 9.0), 4.5, 1.8), "van": (0.05, (3.0, 8.0), 5.5, 2.0),
             "truck_bus": (0.05, (3.0, 7.0), 10.0, 2.5), "bicycle": (0.2, (2.5, 6.0), 0.0, 0.0),
             "pedestrian": (0.3, (0.8, 1.8), 0.0, 0.0)},
}  # fmt: skip
LOCATIONS = {"ind": (1, 2, 3, 4), "round": (0, 1, 2), "exid": (0, 1, 2, 3, 4, 5, 6), "unid": (0,)}
AGENTS_PER_S = 0.6  # new road users per second of recording
LIFE_S = (6.0, 20.0)  # how long each is seen
INTERACTION_LOCATIONS = ("DR_USA_Intersection_EP0", "DR_USA_Roundabout_FT")
CASE_STEPS, OBSERVED = 40, 10


def _rng(seed: int, dataset: str, index: int, stream: int = 0) -> np.random.Generator:
    return np.random.default_rng([seed, DATASETS.index(dataset), index + 1, stream])


def _motion(rng: np.random.Generator, n_steps: int, dt: float, speed: float, heading: float,
            start: np.ndarray) -> tuple[np.ndarray, ...]:
    """x, y, heading (rad), vx, vy, ax, ay [n_steps] of one road user with drifting speed and yaw rate."""
    accel = rng.normal(0.0, 0.3) + np.cumsum(rng.normal(0.0, 0.03, n_steps))
    v = np.clip(speed + np.cumsum(accel * dt), 0.0, None)
    yaw_rate = rng.normal(0.0, 0.05) + np.cumsum(rng.normal(0.0, 0.002, n_steps))
    h = heading + np.cumsum(yaw_rate * dt)
    vx, vy = v * np.cos(h), v * np.sin(h)
    x = start[0] + np.cumsum(vx * dt) + rng.normal(0.0, 0.01, n_steps)
    y = start[1] + np.cumsum(vy * dt) + rng.normal(0.0, 0.01, n_steps)
    ax, ay = np.gradient(vx, dt), np.gradient(vy, dt)
    return x, y, h, vx, vy, ax, ay


# ------------------------------------------------------------------------------- the drone family


def drone_recording(dataset: str, cfg: SynthConfig, index: int) -> tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]:
    """The tracks, tracksMeta and recordingMeta tables of recording ``index`` of ``dataset``."""
    rng = _rng(cfg.seed, dataset, index)
    hz = round(LEVELX_RATE_HZ)
    n_frames = int(round(cfg.duration_s * hz))
    classes = DRONE_CLASSES[dataset]
    names = list(classes)
    shares = np.array([classes[c][0] for c in names])
    n_agents = max(2, int(rng.poisson(AGENTS_PER_S * cfg.duration_s)))
    parts, meta = [], []
    for k in range(n_agents):
        cls = names[int(rng.choice(len(names), p=shares / shares.sum()))]
        _, (lo, hi), length, width = classes[cls]
        life = int(rng.uniform(*LIFE_S) * hz)
        first = int(rng.integers(0, max(1, n_frames - hz)))
        last = min(n_frames - 1, first + life - 1)
        steps = last - first + 1
        x, y, h, vx, vy, ax, ay = _motion(rng, steps, 1.0 / hz, rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi),
                                          rng.uniform([0.0, -80.0], [120.0, 0.0]))
        c, s = np.cos(h), np.sin(h)
        track_id = k  # trackIds count from 0 within a recording
        cols = {
            "recordingId": np.full(steps, index), "trackId": np.full(steps, track_id),
            "frame": np.arange(first, last + 1), "trackLifetime": np.arange(steps),
            "xCenter": x.round(5), "yCenter": y.round(5), "heading": np.remainder(np.degrees(h), 360.0).round(5),
            "width": np.full(steps, width), "length": np.full(steps, length),
            "xVelocity": vx.round(5), "yVelocity": vy.round(5), "xAcceleration": ax.round(5),
            "yAcceleration": ay.round(5), "lonVelocity": (vx * c + vy * s).round(5),
            "latVelocity": (-vx * s + vy * c).round(5), "lonAcceleration": (ax * c + ay * s).round(5),
            "latAcceleration": (-ax * s + ay * c).round(5),
        }  # fmt: skip
        if dataset == "exid":  # lane-level columns (plausible values only: mftraj reads none of them)
            # the last tenth of a track straddles two lanelets: those fields hold two values "a;b"
            two = np.arange(steps) >= 0.9 * steps
            lanelet = np.where(two, f"{1000 + k % 5};{1001 + k % 5}", str(1000 + k % 5))
            offset = rng.normal(0, 0.2, steps).round(4).astype(str)
            pos = np.linspace(0, 50, steps).round(3).astype(str)
            none = np.full(steps, -1)
            cols |= {"traveledDistance": np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))]).round(3),
                     "latLaneCenterOffset": np.where(two, np.char.add(np.char.add(offset, ";"), offset), offset),
                     "laneWidth": np.where(two, "3.75;3.75", "3.75"), "laneletId": lanelet,
                     "laneChange": np.zeros(steps, dtype=np.int64), "lonLaneletPos": np.where(two, np.char.add(pos, ";0.0"), pos),
                     "laneletLength": np.where(two, "120.0;80.0", "120.0"), "leadId": none, "rearId": none,
                     "leftLeadId": none, "leftRearId": none, "leftAlongsideId": none.astype(str), "rightLeadId": none,
                     "rightRearId": none, "rightAlongsideId": none.astype(str)}  # fmt: skip
        parts.append(pl.DataFrame(cols))
        meta.append({"recordingId": index, "trackId": track_id, "initialFrame": first, "finalFrame": last,
                     "numFrames": steps, "width": width, "length": length, "class": cls})
    columns = LEVELX_TRACKS + (EXID_TRACKS_EXTRA if dataset == "exid" else ())
    tracks = pl.concat(parts).select(columns)
    tracks_meta = pl.DataFrame(meta).select(LEVELX_TRACKS_META)
    n_vru = sum(m["class"] in ("pedestrian", "bicycle") for m in meta)
    rec = pl.DataFrame([{
        "recordingId": index, "locationId": LOCATIONS[dataset][index % len(LOCATIONS[dataset])],
        "frameRate": float(hz), "speedLimit": 13.89, "weekday": "Tuesday", "startTime": 8.0 + index % 8,
        "duration": n_frames / hz, "numTracks": n_agents, "numVehicles": n_agents - n_vru, "numVRUs": n_vru,
        "latLocation": 50.78, "lonLocation": 6.06, "xUtmOrigin": 293000.0, "yUtmOrigin": 5629000.0,
        "orthoPxToMeter": 0.0126,
    }]).select(LEVELX_RECORDING_META)  # fmt: skip
    return tracks, tracks_meta, rec


def write_drone(dataset: str, cfg: SynthConfig, out_dir: Path) -> list[Path]:
    """``cfg.n_recordings`` recordings as ``data/XX_tracks.csv``, ``XX_tracksMeta.csv``,
    ``XX_recordingMeta.csv`` (XX = 00, 01, ...), the layout of the released ``data/`` folders."""
    folder = Path(out_dir) / "data"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for i in range(cfg.n_recordings):
        for table, suffix in zip(drone_recording(dataset, cfg, i), ("tracks", "tracksMeta", "recordingMeta")):
            path = folder / f"{i:02d}_{suffix}.csv"
            table.write_csv(path)
            written.append(path)
    return written


# -------------------------------------------------------------------------------------- INTERACTION


def interaction_case(cfg: SynthConfig, index: int, steps: int = CASE_STEPS) -> pl.DataFrame:
    """One 4 s case (case_id = index + 1) of ``steps`` frames: 3-6 cars seen throughout, a few cars
    and pedestrians/bicycles seen for part of it. Columns INTERACTION_CASES (no case_id yet)."""
    rng = _rng(cfg.seed, "interaction", index)
    n_full, n_part, n_ped = int(rng.integers(3, 7)), int(rng.integers(1, 4)), int(rng.integers(0, 3))
    rows = []
    for k in range(n_full + n_part + n_ped):
        ped = k >= n_full + n_part
        if k < n_full:
            first, last = 0, CASE_STEPS - 1
        else:
            first = int(rng.integers(0, CASE_STEPS - 10))
            last = int(min(CASE_STEPS - 1, first + rng.integers(10, CASE_STEPS)))
        n = last - first + 1
        speed = rng.uniform(0.8, 2.0) if ped else rng.uniform(3.0, 12.0)
        x, y, h, vx, vy, _, _ = _motion(rng, n, 0.1, speed, rng.uniform(-np.pi, np.pi),
                                        rng.uniform([950.0, 970.0], [1050.0, 1030.0]))
        frame = np.arange(first, last + 1) + 1
        rows.append(pl.DataFrame({
            "track_id": np.full(n, k + 1), "frame_id": frame, "timestamp_ms": frame * 100,
            "agent_type": np.full(n, "pedestrian/bicycle" if ped else "car"),
            "x": x.round(3), "y": y.round(3), "vx": vx.round(3), "vy": vy.round(3),
            "psi_rad": [None] * n if ped else np.remainder(h + np.pi, 2 * np.pi) - np.pi,
            "length": [None] * n if ped else np.full(n, round(rng.uniform(4.0, 5.2), 2)),
            "width": [None] * n if ped else np.full(n, round(rng.uniform(1.7, 2.0), 2)),
        }, schema_overrides={"psi_rad": pl.Float64, "length": pl.Float64, "width": pl.Float64}))
    out = pl.concat(rows).filter(pl.col("frame_id") <= steps)
    return out.with_columns(pl.col("psi_rad").round(3))


def write_interaction(cfg: SynthConfig, out_dir: Path, layout: str = "challenge") -> list[Path]:
    """INTERACTION files under ``out_dir``.

    ``challenge``: per location ``train/<loc>_train.csv``, ``val/<loc>_val.csv`` and
    ``test_multi-agent/<loc>_obs.csv`` holding ``cfg.n_scenarios`` cases split 70/15/15 (at least
    one each); test cases keep 10 frames and mark ``track_to_predict`` (the cars seen at every
    frame) and one ``interesting_agent`` among them. ``recorded``:
    ``recorded_trackfiles/<loc>/vehicle_tracks_000.csv`` and ``pedestrian_tracks_000.csv`` (ids
    P1, ...), ``cfg.n_scenarios`` cases laid end to end.
    """
    if layout not in ("challenge", "recorded"):
        raise ConfigError(f"synth interaction: layout must be challenge or recorded, got {layout!r}")
    out_dir = Path(out_dir)
    n = cfg.n_scenarios
    written = []
    for li, loc in enumerate(INTERACTION_LOCATIONS):
        cases = [interaction_case(cfg, li * 100_000 + i) for i in range(n)]
        if layout == "recorded":
            shifted = [c.with_columns(frame_id=pl.col("frame_id") + CASE_STEPS * i, track_id=pl.col("track_id") + 100 * i)
                       for i, c in enumerate(cases)]
            table = pl.concat(shifted).with_columns(timestamp_ms=pl.col("frame_id") * 100).sort("track_id", "frame_id")
            folder = out_dir / "recorded_trackfiles" / loc
            folder.mkdir(parents=True, exist_ok=True)
            veh = table.filter(pl.col("agent_type") == "car").select(INTERACTION_VEHICLE)
            ped = (table.filter(pl.col("agent_type") != "car").select(INTERACTION_PEDESTRIAN)
                   .with_columns(track_id=pl.format("P{}", pl.col("track_id"))))
            for name, t in (("vehicle_tracks_000.csv", veh), ("pedestrian_tracks_000.csv", ped)):
                t.write_csv(folder / name)
                written.append(folder / name)
            continue
        n_val = max(1, round(0.15 * n))
        n_train = max(1, n - 2 * n_val)
        for split, lo, hi in (("train", 0, n_train), ("val", n_train, n_train + n_val), ("test", n_train + n_val, n)):
            parts = []
            for i in range(lo, max(hi, lo + 1) if split != "test" else hi):
                c = cases[i % n].with_columns(case_id=pl.lit(float(i - lo + 1)))
                if split == "test":
                    full = c.group_by("track_id").agg(pl.len()).filter(pl.col("len") == CASE_STEPS)["track_id"]
                    cars = c.filter(pl.col("agent_type") == "car")["track_id"].unique()
                    ego = full.filter(full.is_in(cars.implode())).min()
                    c = c.filter(pl.col("frame_id") <= OBSERVED).with_columns(
                        track_to_predict=(pl.col("track_id").is_in(full.implode()) & (pl.col("agent_type") == "car")).cast(pl.Int64),
                        interesting_agent=(pl.col("track_id") == ego).cast(pl.Int64))
                parts.append(c)
            if not parts:
                continue
            folder = out_dir / ("test_multi-agent" if split == "test" else split)
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"{loc}_{'obs' if split == 'test' else split}.csv"
            cols = INTERACTION_CASES + (INTERACTION_TEST_EXTRA if split == "test" else ())
            pl.concat(parts).select(cols).sort("case_id", "track_id", "frame_id").write_csv(path)
            written.append(path)
    return written
