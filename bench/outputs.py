"""Two runs of ``bench/hashes.sh`` (before / after a change), compared table by table, not byte by byte.

A changed stage version renames every output after it (the file names hold the cache keys), so the
hash lists of ``bench/hashes.sh`` only say "different". This says how: for each preprocessed folder
and stage, chunk by chunk (files matched by chunk name), whether the tables are equal; for the
features, on the rows computed on both sides, the largest relative difference of each criterion
column (floor 1e-6 in the denominator, float32 values), and how many rows one side left null (an
Argoverse row no sample reads, under features version 3); for the samples, whether the table is
equal and whether the training-feature statistics in its metadata moved.

Usage::

    bash bench/hashes.sh /tmp/h-before /tmp/pp-old > /dev/null
    bash bench/hashes.sh /tmp/h-after > /dev/null
    python bench/outputs.py /tmp/h-before /tmp/h-after
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import polars as pl

from mftraj.pipeline.stages.store import parquet_meta

FOLDERS = ("av1", "ngsim", "av2")
STAGES = ("parsed", "tracks", "features", "samples")


def chunks(folder: Path, stage: str) -> dict[str, Path]:
    """Chunk name (the file name's first two fields; the rest is the cache key) -> file."""
    return {"-".join(p.name.split("-")[:2]): p for p in sorted((folder / stage).glob("*.parquet"))}


def compare(before: Path, after: Path, name: str) -> None:
    print(f"== {name}")
    for stage in STAGES:
        a, b = chunks(before / name, stage), chunks(after / name, stage)
        if a.keys() != b.keys():
            print(f"  {stage}: chunks differ ({len(a)} / {len(b)})")
            continue
        equal, worst, nulls, rows, moved = 0, 0.0, 0, 0, 0
        for chunk in a:
            ta, tb = pl.read_parquet(a[chunk]), pl.read_parquet(b[chunk])
            rows += ta.height
            if stage == "features" and ta.columns == tb.columns and ta.height == tb.height:
                cols = ta.columns[4:]
                va, vb = ta[cols].to_numpy(), tb[cols].to_numpy()  # nulls read as NaN
                keep = ~(np.isnan(va).any(1) | np.isnan(vb).any(1))
                rel = np.abs(va[keep] - vb[keep]) / np.maximum(np.abs(va[keep]), 1e-6)
                gap = float(rel.max()) if keep.any() else 0.0
                worst, nulls = max(worst, gap), nulls + int((~keep).sum())
                equal += ta.select(ta.columns[:4]).equals(tb.select(tb.columns[:4])) and gap == 0.0 and keep.all()
            else:
                equal += ta.equals(tb)
            if stage == "samples":
                stats = [parquet_meta(p).get("train_feature_stats") for p in (a[chunk], b[chunk])]
                moved += stats[0] != stats[1]
        line = f"  {stage}: {equal} of {len(a)} chunks equal as tables ({rows:,} rows)"
        if stage == "features":
            line += (f"; rows computed on both sides: largest relative difference {worst:.1e}; "
                     f"null on one side: {nulls:,}")
        if stage == "samples":
            line += f"; training-feature statistics moved in {moved} of {len(a)}"
        print(line)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    args = ap.parse_args()
    for name in FOLDERS:
        compare(args.before, args.after, name)


if __name__ == "__main__":
    main()
