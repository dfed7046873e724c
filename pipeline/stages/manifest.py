"""``OUT_DIR/manifest.json``: what a preprocessed folder holds, assembled from one or many shards.

The manifest records the dataset, the full configuration and its hash, the package version, a
fingerprint (size, SHA-256) of every raw file used, and one record per chunk (its scenes, its
cache keys, its output files, row counts). Paths are relative to the output folder. A folder
written by N shard jobs has one ``manifest.d/shard-I-of-N.json`` per finished shard; the shard
that completes the set merges them into ``manifest.json``, which is byte-identical to the one a
single-machine run writes. Later stages read only ``manifest.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from . import store

MANIFEST = "manifest.json"
PARTS = "manifest.d"


def _part_path(out_dir: Path, shard: tuple[int, int]) -> Path:
    return out_dir / PARTS / f"shard-{shard[0]}-of-{shard[1]}.json"


def write_shard_manifest(out_dir: Path, part: dict, shard: tuple[int, int]) -> Path | None:
    """Record one shard's work; write ``manifest.json`` once all shards of the plan are there.

    Returns the path of ``manifest.json`` if it is now complete, else None.
    """
    if shard[1] == 1:
        return _finish(out_dir, part)
    store.atomic_write_json(_part_path(out_dir, shard), {**part, "shard": list(shard)})
    parts = _parts_of(out_dir, part["plan_key"], shard[1])
    if len(parts) < shard[1]:
        return None
    merged = dict(part)
    merged["chunks"] = sorted((c for p in parts for c in p["chunks"]), key=lambda c: c["name"])
    merged["raw_files"] = {f: fp for p in parts for f, fp in p["raw_files"].items()}
    merged["raw_files"] = dict(sorted(merged["raw_files"].items()))
    return _finish(out_dir, merged)


def _parts_of(out_dir: Path, plan_key: str, n: int) -> list[dict]:
    found = []
    for i in range(n):
        p = _part_path(out_dir, (i, n))
        if p.exists():
            d = json.loads(p.read_text())
            if d.get("plan_key") == plan_key:
                found.append({k: v for k, v in d.items() if k != "shard"})
    return found


def feature_stats(chunks: list[dict]) -> dict:
    """Mean and standard deviation of every feature column over the training split, from chunk sums."""
    n = sum(c["train_feature_stats"]["n"] for c in chunks)
    width = len(chunks[0]["train_feature_stats"]["sum"]) if chunks else 0
    total = [sum(c["train_feature_stats"]["sum"][i] for c in chunks) for i in range(width)]
    sq = [sum(c["train_feature_stats"]["sumsq"][i] for c in chunks) for i in range(width)]
    mean = [v / n if n else 0.0 for v in total]
    var = [max(q / n - m * m, 0.0) if n else 1.0 for q, m in zip(sq, mean)]
    # a constant column (e.g. all zero) is left unscaled rather than divided by ~0
    std = [math.sqrt(v) if v > 1e-12 else 1.0 for v in var]
    return {"n_rows": n, "mean": mean, "std": std}


def _finish(out_dir: Path, manifest: dict) -> Path:
    from ..features import FEATURE_COLUMNS

    stats = {"columns": FEATURE_COLUMNS, **feature_stats(manifest["chunks"])}
    store.atomic_write_json(out_dir / "features" / "stats.json", stats)
    manifest = {**manifest, "feature_stats": stats}
    path = out_dir / MANIFEST
    store.atomic_write_json(path, manifest)
    collect_garbage(out_dir, manifest)
    return path


def collect_garbage(out_dir: Path, manifest: dict) -> None:
    """Remove stage files no longer referenced by the complete manifest, and stale shard records."""
    keep = {out_dir / o for c in manifest["chunks"] for o in c["outputs"].values()}
    for st in manifest["stages"].values():
        folder = out_dir / st["folder"]
        if folder.exists():
            for p in folder.glob("*.parquet"):
                if p not in keep:
                    p.unlink(missing_ok=True)
    parts = out_dir / PARTS
    if parts.exists():
        for p in parts.glob("shard-*.json"):
            p.unlink(missing_ok=True)
        try:
            parts.rmdir()
        except OSError:  # another shard assembling at the same moment got there first
            pass


def read_manifest(out_dir: Path) -> dict:
    """The complete manifest of a preprocessed folder; a clear error if there is none yet."""
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        missing = verify(Path(out_dir))
        raise ValueError(f"{path}: no complete manifest" + (f" ({missing[0]})" if missing else ""))
    return json.loads(path.read_text())


def verify(out_dir: Path) -> list[str]:
    """What is missing or wrong in a preprocessed folder (an empty list when it is complete).

    Names missing shards of a sharded job, and chunk outputs that are absent or whose cache key
    does not match the manifest.
    """
    out_dir = Path(out_dir)
    path = out_dir / MANIFEST
    if not path.exists():
        parts = sorted((out_dir / PARTS).glob("shard-*-of-*.json")) if (out_dir / PARTS).exists() else []
        if not parts:
            return [f"{out_dir}: not a preprocessed folder (no {MANIFEST}, no {PARTS}/)"]
        problems = []
        by_plan: dict[tuple[str, int], set[int]] = {}
        for p in parts:
            d = json.loads(p.read_text())
            by_plan.setdefault((d["plan_key"], d["shard"][1]), set()).add(d["shard"][0])
        for (_, n), done in by_plan.items():
            missing = [str(i) for i in range(n) if i not in done]
            problems.append(f"{out_dir}: shards {', '.join(missing)} of {n} have not finished (done: {len(done)}/{n})")
        return problems
    manifest = json.loads(path.read_text())
    problems = []
    for c in manifest["chunks"]:
        for stage, rel in c["outputs"].items():
            p = out_dir / rel
            if not p.exists():
                problems.append(f"{p}: missing ({stage} of {c['name']})")
            elif store.parquet_key(p) != c["keys"][stage]:
                problems.append(f"{p}: cache key does not match the manifest ({stage} of {c['name']})")
    return problems
