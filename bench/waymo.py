"""Whole-preprocess cost per scenario on generated Waymo Open Motion shards, Argoverse 2 beside it.

Generates WOMD scenarios (``synth waymo``: 31-89 tracks, 91 steps, in shards of
``--shard-scenarios``) once at the largest size, the smaller sizes being the first shards of it,
and Argoverse 2 scenarios at the same sizes; runs ``run_preprocess`` (list, parse, impute,
features, samples, all workers) on each in a fresh process, numba's kernel cache warmed first,
and prints per size: wall time, CPU time (the process and its workers) per scenario and the peak
RSS summed over the process tree, sampled every 50 ms. Flat means the CPU ms per scenario and
the peak RSS do not grow with the size. The last lines project the full WOMD training split
(487,000 scenarios in 1,000 shards) from the largest run's wall rate (start-up included, so it
errs high) and from its CPU time over 2 cores. Generated records carry no map (about 190 KB
against the real scenario's 953 KB): where ``../shared/data/waymo-motion`` is found, the real
record's framing, CRCs and decoding per record are timed and printed, the part of a real
scenario's cost the generated ones lack.

    python bench/waymo.py [--sizes 500,5000] [--workers N] [--shard-scenarios 100] [--no-av2]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from argoverse2 import measure_child  # noqa: E402  (peak RSS and CPU of a process and its workers)

FULL_TRAINING = 487_000  # scenarios of the WOMD training split, in 1,000 shards
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "waymo-motion" / "motion_data_one_scenario.tfrecord"

CHILD = """
import sys, time
from pathlib import Path
from mftraj.pipeline.stages.preprocess import run_preprocess
dataset, raw, out, workers = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4])
t = time.perf_counter()
res = run_preprocess(dataset, raw, out, workers=workers, progress=False)
print(time.perf_counter() - t, res.n_scenes)
"""


def run_once(dataset: str, raw: Path, out: Path, workers: int) -> tuple[float, int, int, float]:
    """(seconds, scenarios, peak tree RSS in bytes, CPU seconds of the tree) of one preprocess in a fresh process."""
    stdout, peak, cpu = measure_child(CHILD, [dataset, str(raw), str(out), str(workers)], f"{dataset} preprocess")
    seconds, scenes = stdout.split()[-2:]
    return float(seconds), int(scenes), peak, cpu


def _link_shards(src: Path, dst: Path, n: int) -> None:
    """``dst`` holding the first shards of ``src`` (training, then testing, then validation) until they
    hold ``n`` scenarios or more, hard-linked under the same folder names."""
    from mftraj.pipeline.tfrecord import iter_records

    shards = sorted(src.rglob("*.tfrecord-*"), key=lambda p: (p.parent.name != "training", p.parent.name, p.name))
    have = 0
    for p in shards:
        if have >= n:
            break
        (dst / p.parent.name).mkdir(parents=True, exist_ok=True)
        os.link(p, dst / p.parent.name / p.name)
        have += sum(1 for _ in iter_records(p))


def _real_record_ms() -> str:
    if not REAL.exists():
        return "real scenario not found: the map's reading cost is not measured"
    from mftraj.pipeline.adapters import waymo
    from mftraj.pipeline.tfrecord import iter_records

    best = {}
    for _ in range(20):
        t0 = time.perf_counter()
        ((_, _, data),) = iter_records(REAL)
        t1 = time.perf_counter()
        msg = waymo.decode(data, "real")
        t2 = time.perf_counter()
        waymo.scenario_columns(msg, "real")
        t3 = time.perf_counter()
        for k, v in (("frame+crc", t1 - t0), ("decode", t2 - t1), ("columns", t3 - t2)):
            best[k] = min(best.get(k, 1e9), v)
    return (f"real scenario ({REAL.stat().st_size / 1e3:.0f} KB record, {len(msg.tracks)} tracks): framing + CRCs "
            f"{1e3 * best['frame+crc']:.2f} ms, protobuf decode {1e3 * best['decode']:.2f} ms, valid states to "
            f"columns {1e3 * best['columns']:.2f} ms (best of 20)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="500,5000", help="scenario counts, e.g. 250,1000")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--shard-scenarios", type=int, default=100, help="scenarios per generated shard (one chunk each)")
    ap.add_argument("--no-av2", action="store_true", help="skip the Argoverse 2 reference runs")
    args = ap.parse_args()
    sizes = sorted(int(v) for v in args.sizes.split(","))

    from mftraj.pipeline.synth.argoverse2 import write_argoverse2
    from mftraj.pipeline.synth.waymo import write_waymo
    from mftraj.pipeline.tfrecord import iter_records

    work = Path(tempfile.mkdtemp(prefix="mftraj-bench-womd-"))
    try:
        t = time.perf_counter()
        write_waymo(work / "warm-womd", 4, seed=99, shard_scenarios=4)
        run_once("waymo", work / "warm-womd", work / "warm-out", 1)  # numba's cache loaded or compiled once
        write_waymo(work / "womd-all", sizes[-1], seed=0, shard_scenarios=args.shard_scenarios)
        for n in sizes:
            _link_shards(work / "womd-all", work / f"womd-{n}", n)
            if not args.no_av2:  # the same count as the WOMD folder holds
                have = sum(1 for p in (work / f"womd-{n}").rglob("*.tfrecord-*") for _ in iter_records(p))
                write_argoverse2(work / f"av2-{n}", have, seed=0)
        os.sync()  # the generated files on disk before any timing
        print(f"generated in {time.perf_counter() - t:.1f} s (incl. warm-up); {args.workers} workers, "
              f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; WOMD shards of {args.shard_scenarios}")
        runs = {}
        for n in sizes:
            for ds in ("waymo",) + (() if args.no_av2 else ("argoverse2",)):
                raw = work / (f"womd-{n}" if ds == "waymo" else f"av2-{n}")
                seconds, scenes, peak, cpu = run_once(ds, raw, work / f"out-{ds}-{n}", args.workers)
                runs[ds, n] = (scenes, seconds, cpu)
                print(f"{ds:>10} {scenes:>6} scenarios: {seconds:7.1f} s wall, {1000 * seconds / scenes:6.1f} ms/scenario "
                      f"wall, CPU {1000 * cpu / scenes:6.1f} ms/scenario, peak RSS {peak / 2**20:6.0f} MiB")
                shutil.rmtree(work / f"out-{ds}-{n}", ignore_errors=True)
        print(_real_record_ms())
        scenes, seconds, cpu = runs["waymo", sizes[-1]]
        print(f"projected full WOMD training split ({FULL_TRAINING:,} scenarios, 1,000 shards): "
              f"{FULL_TRAINING * seconds / scenes / 3600:.2f} h from the {scenes}-scenario run's wall rate, "
              f"{FULL_TRAINING * cpu / scenes / 2 / 3600:.2f} h from its CPU time on 2 cores (target < 8 h)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
