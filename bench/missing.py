"""Speed and size of ``mftraj make-missing`` against the naive per-sample derivation.

Ours derives one window per (scene, t), shared by every target at that t. The naive alternative
derives each sample on its own (the same drop, refill and graph code, called once per sample),
which is what a per-sample data loader would do. Both run side by side on the same windows.

    python bench/missing.py --quick      # the real Argoverse folder only (< 1 min)
    python bench/missing.py              # + one generated full-scale NGSIM recording (~10 min)

Prints wall time, rows and bytes of each derived set, the size extrapolated to full NGSIM (the
six 15-minute US-101 and I-80 recordings), and last ``ratio vs naive: N`` (per-window cost of
the naive derivation over ours, on the highway recording when it runs, else Argoverse).
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

import polars as pl
from mftraj.config import MissingConfig, PreprocessConfig, SamplesConfig
from mftraj.pipeline.samples import resolve
from mftraj.pipeline.stages.make_missing import _window_block, run_make_missing
from mftraj.pipeline.stages.manifest import read_manifest
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth

ROOT = Path(__file__).resolve().parents[1]
ARGO = ROOT.parent / "shared" / "data" / "argoverse1"
TMP = Path(tempfile.gettempdir())


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for st in ("tracks", "features", "samples") for p in (folder / st).glob("*.parquet"))


def derive(out: Path, cfg: MissingConfig) -> dict:
    shutil.rmtree(out / cfg.folder, ignore_errors=True)
    t0 = time.perf_counter()
    res = run_make_missing(out, cfg, progress=False)
    wall = time.perf_counter() - t0
    m = res.manifest
    return {"wall": wall, "rows": sum(c.rows for c in m.chunks), "windows": sum(c.windows for c in m.chunks),
            "samples": sum(m.split_counts().values()), "bytes": folder_bytes(res.folder)}


def side_by_side(out: Path, cfg: MissingConfig, n_windows: int) -> tuple[float, float, int]:
    """Seconds for the first ``n_windows`` windows of chunk 0: ours (one call) and naive (one per sample)."""
    m = read_manifest(out)
    pcfg = m.preprocess_config
    proto = resolve(pcfg.samples, m.dataset, m.rate_hz)
    c = m.chunks[0]
    tracks = pl.read_parquet(c.path(out, "tracks"))
    samples = pl.read_parquet(c.path(out, "samples")).sort("scene", "frame", "agent")
    keys = samples.select("scene", "frame").unique(maintain_order=True).head(n_windows)
    samples = samples.join(keys, on=["scene", "frame"], how="semi")
    args = (cfg, pcfg, proto.history, proto.future, m.rate_hz)
    _window_block(tracks, samples.head(2), *args)  # compile / warm up
    t0 = time.perf_counter()
    _window_block(tracks, samples, *args)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(samples.height):
        s = samples[i]
        part = tracks.filter((pl.col("scene") == s["scene"][0])
                             & pl.col("frame").is_between(s["frame"][0] - proto.history + 1, s["frame"][0] + proto.future))
        _window_block(part, s, *args)
    naive = time.perf_counter() - t0
    return ours, naive, samples.height


def report(name: str, r: dict) -> None:
    print(f"{name}: make-missing --drop 5 in {r['wall']:.1f} s: {r['windows']:,} windows, {r['samples']:,} samples, "
          f"{r['rows']:,} rows, {r['bytes'] / 1e6:.1f} MB on disk")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the Argoverse folder only")
    args = ap.parse_args()
    cfg = MissingConfig(drop=5)

    argo = TMP / "mftraj-bench-missing-argo"
    if not (argo / "manifest.json").exists():
        run_preprocess("argoverse1", ARGO, argo, PreprocessConfig(samples=SamplesConfig(
            split="ordered", split_counts=(1000, 200), train_targets="moving")), progress=False)
    report("argoverse (1,200 real scenarios)", derive(argo, cfg))
    ours, naive, n = side_by_side(argo, cfg, 100)
    print(f"argoverse, 100 windows ({n} samples): ours {ours:.2f} s, naive per sample {naive:.2f} s "
          f"-> {naive / ours:.1f}x")
    ratio = naive / ours
    if not args.quick:
        raw, out = TMP / "mftraj-bench-recording", TMP / "mftraj-bench-missing-ngsim"
        if not any(raw.glob("*.txt")):
            run_synth("ngsim", raw, dataclasses.replace(PRESETS["full"], n_recordings=1), layout="txt")
        if not (out / "manifest.json").exists():
            run_preprocess("ngsim", raw, out, PreprocessConfig(), workers=1, progress=False)
        r = derive(out, cfg)
        report("ngsim (one generated full-scale 15-min recording)", r)
        print(f"full NGSIM (6 such recordings): ~{6 * r['bytes'] / 1e9:.1f} GB, ~{6 * r['wall'] / 60:.0f} min on this machine")
        ours, naive, n = side_by_side(out, cfg, 5)
        print(f"ngsim, 5 windows ({n} samples): ours {ours:.2f} s, naive per sample {naive:.2f} s -> {naive / ours:.1f}x")
        ratio = naive / ours
    print(f"ratio vs naive: {ratio:.0f}")


if __name__ == "__main__":
    main()
