"""Where ``mftraj preprocess`` spends its time: wall and CPU seconds per stage and per scenario.

Runs the preprocess of one raw folder in this process with one worker and the thread settings
each worker of a default two-worker run gets (one polars thread, one numba thread), and wraps
the stage functions with timers. CPU time is ``getrusage`` (user + system, every thread of the
process), so on a machine shared with other jobs the CPU split stays meaningful while wall time
includes waiting for a core. ``parse`` is split into the CSV read + checks of the adapter and
the canonical table's ``conform`` / ``validate_tracks``, ``features`` into the centrality kernels
(with their array preparation) and the rest; ``write`` is the Parquet writes of all
stages and ``record`` the chunk's manifest record (counts read back from the files).

Usage::

    python bench/stages.py RAW_DIR [--dataset argoverse1|argoverse2] [--out DIR] [--chunk-scenes 256] [--profile FILE]
                           [--frames history|all]

``--frames all`` computes the features of every frame, the future ones too, as before features
version 3 (the naive alternative: rows no sample reads).
"""

from __future__ import annotations

import os

os.environ.setdefault("POLARS_MAX_THREADS", "1")  # what each of two workers gets on two cores

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

from mftraj.config import FeaturesConfig, PreprocessConfig  # noqa: E402
from mftraj.pipeline import features, kernels  # noqa: E402
from mftraj.pipeline.adapters import get_adapter  # noqa: E402
from mftraj.pipeline.stages import preprocess, store  # noqa: E402

TOTALS: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])  # stage -> [wall, cpu]
_ACTIVE: list[str] = []


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timed(name: str, fn):
    """``fn`` charging its own time to ``name`` (time inside a nested timed call is not double-counted)."""

    def wrapper(*a, **k):
        w0, c0 = time.perf_counter(), _cpu()
        _ACTIVE.append(name)
        try:
            return fn(*a, **k)
        finally:
            _ACTIVE.pop()
            dw, dc = time.perf_counter() - w0, _cpu() - c0
            TOTALS[name][0] += dw
            TOTALS[name][1] += dc
            if _ACTIVE:  # the caller's share excludes this
                TOTALS[_ACTIVE[-1]][0] -= dw
                TOTALS[_ACTIVE[-1]][1] -= dc

    return wrapper


# per dataset: the raw files' suffix and the scenario count the projection uses (Argoverse 1.1's
# train + val + test: 205,942 + 39,472 + 78,143)
DATASETS = {"argoverse1": ("*.csv", 323_557), "argoverse2": ("*.parquet", 249_876),
            "waymo": ("*.tfrecord-*", 487_000)}  # WOMD: shards of many scenarios (its training split)


def instrument(dataset: str) -> None:
    adapter = get_adapter(dataset)
    adapter.validate_tracks = timed("parse: validate", adapter.validate_tracks)
    adapter.conform = timed("parse: conform", adapter.conform)
    adapter.read_scene = timed("parse: read+check", adapter.read_scene)
    if hasattr(adapter, "read_scenes"):
        adapter.read_scenes = timed("parse: read+check", adapter.read_scenes)  # a chunk as one table
    name = "_centralities" if hasattr(features, "_centralities") else "compute_centralities"  # older checkouts
    setattr(features, name, timed("features: centralities", getattr(features, name)))
    preprocess.compute_imputed = timed("tracks", preprocess.compute_imputed)
    preprocess.validate_tracks = timed("tracks: validate", preprocess.validate_tracks)
    preprocess.compute_features = timed("features", preprocess.compute_features)
    preprocess.compute_samples = timed("samples", preprocess.compute_samples)
    preprocess.train_feature_stats = timed("samples: feature stats", preprocess.train_feature_stats)
    store.write_parquet = timed("write", store.write_parquet)
    preprocess.process_chunk = timed("record", preprocess.process_chunk)  # what is left of a chunk


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("raw_dir", type=Path)
    ap.add_argument("--dataset", choices=sorted(DATASETS), default="argoverse1")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temporary one)")
    ap.add_argument("--chunk-scenes", type=int, default=256)
    ap.add_argument("--profile", type=Path, default=None, help="also write a cProfile dump here")
    ap.add_argument("--frames", choices=("history", "all"), default="history", help="the features' rows (see above)")
    args = ap.parse_args()
    kernels.set_threads(1)
    out = args.out or Path(tempfile.mkdtemp(prefix="mftraj-stages-"))
    shutil.rmtree(out, ignore_errors=True)
    pattern, full = DATASETS[args.dataset]
    files = sorted(args.raw_dir.rglob(pattern))
    n = len(files)
    if args.dataset == "waymo":  # a file is a shard of many scenarios; the warm-up copies its first shard
        from mftraj.pipeline.tfrecord import iter_records

        n = sum(1 for f in files for _ in iter_records(f))
    cfg = PreprocessConfig(features=FeaturesConfig(frames=args.frames))
    if args.dataset == "argoverse1":  # Argoverse 2's split is its folder
        cfg = dataclasses.replace(cfg, samples=dataclasses.replace(cfg.samples, split="ordered",
                                                                   split_counts=(n - n // 6, n // 12)))
    # numba compiles (or loads its cache) on the first call: warm up on a copy of a few files
    warm = Path(tempfile.mkdtemp(prefix="mftraj-stages-warm-"))
    for p in files[:4]:
        dst = warm / p.relative_to(args.raw_dir)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(p, dst)
    warm_out = Path(tempfile.mkdtemp(prefix="mftraj-stages-warm-out-"))  # not inside: a folder there is a scenario
    preprocess.run_preprocess(args.dataset, warm, warm_out, cfg, workers=1, progress=False)
    shutil.rmtree(warm)
    shutil.rmtree(warm_out)
    instrument(args.dataset)
    w0, c0 = time.perf_counter(), _cpu()
    if args.profile:
        import cProfile

        cProfile.runctx("preprocess.run_preprocess(args.dataset, args.raw_dir, out, cfg, workers=1, progress=False, "
                        "chunk_scenes=args.chunk_scenes)", globals(), locals(), str(args.profile))
    else:
        preprocess.run_preprocess(args.dataset, args.raw_dir, out, cfg, workers=1, progress=False,
                                  chunk_scenes=args.chunk_scenes)
    wall, cpu = time.perf_counter() - w0, _cpu() - c0
    inside = sum(v[1] for v in TOTALS.values())
    TOTALS["listing, hashing, manifest"] = [wall - sum(v[0] for v in TOTALS.values()), cpu - inside]
    print(f"{n} scenarios, one worker, POLARS_MAX_THREADS={os.environ['POLARS_MAX_THREADS']}, numba threads 1, "
          f"--frames {args.frames}")
    print(f"{'stage':<28}{'wall s':>9}{'cpu s':>9}{'cpu ms/scen':>13}{'cpu %':>7}")
    for name, (w, c) in sorted(TOTALS.items(), key=lambda kv: -kv[1][1]):
        print(f"{name:<28}{w:9.2f}{c:9.2f}{1000 * c / n:13.2f}{100 * c / cpu:7.1f}")
    print(f"{'total':<28}{wall:9.2f}{cpu:9.2f}{1000 * cpu / n:13.2f}")
    print(f"projected {full:,} scenarios on 2 such workers: {cpu / n * full / 2 / 3600:.2f} h (cpu-bound)")
    if not args.out:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
