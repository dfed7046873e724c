"""Samples/s of the batch reader alone, beside the naive per-sample gather it replaces.

    python bench/loader.py                 # the real Argoverse scenarios in ../shared/data
    python bench/loader.py --quick         # fewer batches of the naive loader
    python bench/loader.py --out OUT_DIR   # any preprocessed folder

The naive alternative gathers each sample with pandas-style table filters per agent (what a
per-sample Dataset.__getitem__ typically does). Prints samples/s at batch 32 and 128 and the
ratio; the last line is ``ratio vs naive: N``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl

ROOT = Path(__file__).resolve().parents[1]


def naive_batch(tracks: pl.DataFrame, samples: pl.DataFrame, rows: np.ndarray, H: int, F: int) -> list:
    out = []
    for i in rows:
        s = samples.row(int(i), named=True)
        t = s["frame"]
        sc = tracks.filter((pl.col("scene") == s["scene"]) & (pl.col("frame") >= t - H + 1) & (pl.col("frame") <= t + F))
        agents = [s["agent"], *s["neighbours"]]
        hist = sc.filter(pl.col("agent").is_in(agents) & (pl.col("frame") <= t) & (pl.col("available") <= t))
        fut = sc.filter((pl.col("agent") == s["agent"]) & (pl.col("frame") > t) & pl.col("observed"))
        out.append((hist.select("x", "y").to_numpy(), fut.select("x", "y").to_numpy()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, help="a preprocessed folder [default: preprocess the real Argoverse scenarios]")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    from mftraj.config import PreprocessConfig, SamplesConfig
    from mftraj.model.reader import ShardReader
    from mftraj.pipeline.stages.preprocess import run_preprocess

    out = args.out
    if out is None:
        out = Path(tempfile.gettempdir()) / "mftraj-bench-loader"
        raw = ROOT.parent / "shared" / "data" / "argoverse1"
        cfg = PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(1000, 200)))
        run_preprocess("argoverse1", raw, out, cfg, progress=False)
    reader = ShardReader(out)
    idx = reader.indices("train")
    print(f"{out}: {reader.dataset}, {len(idx)} training samples, history {reader.protocol.history}, "
          f"future {reader.protocol.future}")
    reader.batch(idx[:32])  # compile
    rates = {}
    for bs in (32, 128):
        reps = max(1, 20000 // len(idx)) if len(idx) else 1
        t0 = time.perf_counter()
        n = 0
        for _ in range(reps):
            for b in reader.batches(idx, bs, shuffle=True, seed=n):
                n += len(b["index"])
        rates[bs] = n / (time.perf_counter() - t0)
        print(f"reader  batch {bs:>3}: {rates[bs]:>10,.0f} samples/s")
    from mftraj.pipeline.stages.manifest import read_manifest

    c = read_manifest(out).chunks[0]
    tracks = pl.read_parquet(c.path(out, "tracks"))
    samples = pl.read_parquet(c.path(out, "samples"))
    k = 32 if args.quick else 128
    t0 = time.perf_counter()
    naive_batch(tracks, samples, np.arange(min(k, samples.height)), reader.protocol.history, reader.protocol.future)
    naive = min(k, samples.height) / (time.perf_counter() - t0)
    print(f"naive   per-sample table filters: {naive:>10,.0f} samples/s")
    print(f"ratio vs naive: {rates[32] / naive:.0f}")


if __name__ == "__main__":
    sys.exit(main())
