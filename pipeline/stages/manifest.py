"""``OUT_DIR/manifest.json``: what a preprocessed folder holds, assembled from one or many shards.

The manifest records the dataset, the full configuration and its hash, the package version and
each stage's version, a fingerprint (size, SHA-256) of every raw file used, and one record per chunk (its scenes, its
cache keys, its output files, row counts). Paths are relative to the output folder. A folder
written by N shard jobs has one ``manifest.d/shard-I-of-N.json`` per finished shard; the shard
that completes the set merges them into ``manifest.json``, which is byte-identical to the one a
single-machine run writes; shards written with other stage versions refuse to merge (the versions
are part of the plan). Later stages read ``manifest.json`` (the current variant) or, for a run,
the variant it was trained on: every complete manifest is also kept as ``variants/<key>.json``
(:func:`variant_key`), and the stage files of every recorded variant are kept, so a folder holds
each data variant it computed until ``mftraj clean`` removes those no run uses.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

from ...config import PreprocessConfig, config_hash, from_dict
from ..schema import InputError
from . import store

MANIFEST = "manifest.json"
PARTS = "manifest.d"
VARIANTS = "variants"  # variants/<key>.json: every data variant the folder holds (manifest.json: the current one)


def _drop_none(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if getattr(obj, f.name) is not None}


@dataclass(frozen=True)
class ChunkRecord:
    """One chunk of a preprocessed folder (or of a missing-frame set): its files, keys and counts.

    Fields that only one kind of folder records are None in the other and absent from its JSON.
    """

    name: str  # part-00003
    keys: dict[str, str]  # stage -> cache key of the chunk's file
    outputs: dict[str, str]  # stage -> file, relative to the folder
    samples: dict[str, int]  # split -> samples
    rows: int  # track rows
    # preprocess
    scenes: dict[str, dict] | None = None  # scene -> its raw files and parse statistics
    agents: int | None = None
    segments: int | None = None
    imputed_rows: int | None = None
    train_feature_stats: dict | None = None  # n, sum, sumsq of each feature over the training split
    # file kind -> columns beyond its format, not read; moved to the manifest's own field once complete
    ignored_columns: dict[str, list[str]] | None = None
    # make-missing
    windows: int | None = None
    agent_windows: int | None = None
    dropped_rows: int | None = None
    short_agent_windows: int | None = None
    base: dict | None = None  # the base set's tracks file and key its futures are read from (history layout)

    def path(self, folder: Path, stage: str) -> Path:
        """The chunk's file of ``stage`` inside ``folder``."""
        return Path(folder) / self.outputs[stage]

    def to_dict(self) -> dict:
        return _drop_none(self)

    @classmethod
    def from_dict(cls, d: dict) -> ChunkRecord:
        return cls(**d)


@dataclass(frozen=True)
class Manifest:
    """``manifest.json``: what a preprocessed folder (or a missing-frame set inside one) holds.

    ``config`` is the preprocessing config as recorded (:func:`mftraj.config.key_form`, read back by ``from_dict``);
    :attr:`preprocess_config` is it typed. Fields that only one kind of folder (or a shard's
    partial record, which has no ``feature_stats`` yet) records are None.
    """

    mftraj_version: str
    dataset: str
    rate_hz: float
    config: dict
    config_hash: str
    stages: dict[str, dict]  # stage -> {"folder", "version"}
    chunks: tuple[ChunkRecord, ...]
    n_chunks: int
    feature_stats: dict | None = None  # columns, n_rows, mean, std over the training split
    # preprocess
    raw_dir: str | None = None  # relative to the folder
    plan_key: str | None = None
    raw_files: dict[str, dict] | None = None  # file -> size, sha256
    # make-missing
    base: dict | None = None
    missing: dict | None = None
    # preprocess, where there are some: scene -> {"files", "reason"} of the scenes --skip-bad left
    # out, and file kind -> the columns beyond its format that were ignored (named once here)
    skipped: dict[str, dict] | None = None
    ignored_columns: dict[str, list[str]] | None = None

    @property
    def preprocess_config(self) -> PreprocessConfig:
        return from_dict(PreprocessConfig, self.config)

    @property
    def is_missing_set(self) -> bool:
        return self.missing is not None

    def split_counts(self) -> dict[str, int]:
        """Samples per split over all chunks."""
        out: dict[str, int] = {}
        for c in self.chunks:
            for k, v in c.samples.items():
                out[k] = out.get(k, 0) + v
        return out

    def to_dict(self) -> dict:
        d = _drop_none(self)
        d["chunks"] = [c.to_dict() for c in self.chunks]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Manifest:
        d = {k: v for k, v in d.items() if k != "shard"}
        return cls(**{**d, "chunks": tuple(ChunkRecord.from_dict(c) for c in d["chunks"])})


def _part_path(out_dir: Path, shard: tuple[int, int]) -> Path:
    return out_dir / PARTS / f"shard-{shard[0]}-of-{shard[1]}.json"


def write_shard_manifest(out_dir: Path, part: Manifest, shard: tuple[int, int]) -> Path | None:
    """Record one shard's work; write ``manifest.json`` once all shards of the plan are there.

    Returns the path of ``manifest.json`` if it is now complete, else None.
    """
    if shard[1] == 1:
        return _finish(out_dir, part)
    store.atomic_write_json(_part_path(out_dir, shard), {**part.to_dict(), "shard": list(shard)})
    parts = _parts_of(out_dir, part, shard[1])
    if len(parts) < shard[1]:
        return None
    chunks = tuple(sorted((c for p in parts for c in p.chunks), key=lambda c: c.name))
    raw_files = dict(sorted({f: fp for p in parts for f, fp in p.raw_files.items()}.items()))
    return _finish(out_dir, dataclasses.replace(part, chunks=chunks, raw_files=raw_files))


def _versions(stages: dict[str, dict]) -> dict[str, int]:
    return {st: s["version"] for st, s in stages.items()}


def _parts_of(out_dir: Path, part: Manifest, n: int) -> list[Manifest]:
    """The shard records of ``part``'s plan. A record written with other stage versions (another
    mftraj, whose outputs may differ) is an error: merged, it would mix the outputs of two codes
    under one manifest; left aside, the folder would wait for it forever."""
    found = []
    for i in range(n):
        p = _part_path(out_dir, (i, n))
        if p.exists():
            d = json.loads(p.read_text())
            if _versions(d.get("stages", {})) != _versions(part.stages):
                raise InputError(f"{p}: written with stage versions {_versions(d.get('stages', {}))} (mftraj "
                                 f"{d.get('mftraj_version')}), not this shard's {_versions(part.stages)} (mftraj "
                                 f"{part.mftraj_version}); rerun shard {i}/{n} with this version")
            if d.get("plan_key") == part.plan_key:
                found.append(Manifest.from_dict(d))
    return found


def feature_stats(chunks: tuple[ChunkRecord, ...] | list[ChunkRecord]) -> dict:
    """Mean and standard deviation of every feature column over the training split, from chunk sums."""
    sums = [c.train_feature_stats for c in chunks]
    n = sum(s["n"] for s in sums)
    width = len(sums[0]["sum"]) if sums else 0
    total = [sum(s["sum"][i] for s in sums) for i in range(width)]
    sq = [sum(s["sumsq"][i] for s in sums) for i in range(width)]
    mean = [v / n if n else 0.0 for v in total]
    var = [max(q / n - m * m, 0.0) if n else 1.0 for q, m in zip(sq, mean)]
    # a constant column (e.g. all zero) is left unscaled rather than divided by ~0
    std = [math.sqrt(v) if v > 1e-12 else 1.0 for v in var]
    return {"n_rows": n, "mean": mean, "std": std}


def skipped_scenes(chunks: tuple[ChunkRecord, ...] | list[ChunkRecord]) -> dict[str, dict]:
    """Scene -> its raw files and why it was skipped, for the scenes ``--skip-bad`` left out."""
    return {name: {"files": rec["files"], "reason": rec["skipped"]}
            for c in chunks for name, rec in (c.scenes or {}).items() if "skipped" in rec}


def _finish(out_dir: Path, manifest: Manifest) -> Path:
    from ..features import FEATURE_COLUMNS

    stats = {"columns": FEATURE_COLUMNS, **feature_stats(manifest.chunks)}
    store.atomic_write_json(out_dir / "features" / "stats.json", stats)
    ignored: dict[str, set[str]] = {}
    for c in manifest.chunks:
        for label, cols in (c.ignored_columns or {}).items():
            ignored.setdefault(label, set()).update(cols)
    manifest = dataclasses.replace(
        manifest, feature_stats=stats, skipped=skipped_scenes(manifest.chunks) or None,
        ignored_columns={k: sorted(v) for k, v in sorted(ignored.items())} or None,
        chunks=tuple(dataclasses.replace(c, ignored_columns=None) for c in manifest.chunks),
    )
    return write_manifest(out_dir, manifest)


def variant_key(manifest: Manifest | tuple[ChunkRecord, ...]) -> str:
    """The key of a folder's data variant (a manifest, or its chunk records): the hash of its chunks'
    cache keys (every stage's config and code version, chained to the raw files' SHA-256). A run
    records it as its ``data_key``."""
    chunks = manifest.chunks if isinstance(manifest, Manifest) else manifest
    return config_hash([c.keys for c in chunks])


def _variant_path(out_dir: Path, key: str) -> Path:
    return Path(out_dir) / VARIANTS / f"{key}.json"


def write_manifest(out_dir: Path, manifest: Manifest) -> Path:
    """Write the complete ``manifest.json`` of ``out_dir`` (and its record among the folder's variants) and
    drop the files that no variant lists.

    The record ``variants/<key>.json`` is written first: a stage file is never listed by
    ``manifest.json`` alone, so an earlier variant stays whole (its files and its record) when the
    folder is preprocessed with other options, and switching back to it computes nothing. A folder
    written before variants were recorded has its ``manifest.json`` recorded first, so the runs
    trained on it keep their data too."""
    out_dir = Path(out_dir)
    path = out_dir / MANIFEST
    if path.exists():
        try:
            previous = Manifest.from_dict(json.loads(path.read_text()))
        except (ValueError, KeyError, TypeError):  # unreadable (JSON or config errors are ValueErrors): replaced
            previous = None
        if previous is not None and not _variant_path(out_dir, variant_key(previous)).exists():
            store.atomic_write_json(_variant_path(out_dir, variant_key(previous)), previous.to_dict())
    store.atomic_write_json(_variant_path(out_dir, variant_key(manifest)), manifest.to_dict())
    store.atomic_write_json(path, manifest.to_dict())
    collect_garbage(out_dir, manifest)
    return path


def read_variants(out_dir: Path) -> dict[str, Manifest]:
    """Every data variant a folder holds, by key (``manifest.json``'s first): the records under
    ``variants/``, and ``manifest.json`` itself (a folder written before variants were recorded)."""
    out_dir = Path(out_dir)
    found: dict[str, Manifest] = {}
    if (out_dir / MANIFEST).exists():
        m = read_manifest(out_dir)
        found[variant_key(m)] = m
    for p in sorted((out_dir / VARIANTS).glob("*.json")) if (out_dir / VARIANTS).exists() else ():
        if p.stem not in found:
            found[p.stem] = Manifest.from_dict(json.loads(p.read_text()))
    return found


def read_variant(out_dir: Path, key: str) -> Manifest | None:
    """The variant ``key`` of a folder (as :func:`read_variants` finds it), or None if it holds none such."""
    path = _variant_path(out_dir, key)
    if path.exists():
        return Manifest.from_dict(json.loads(path.read_text()))
    current = Path(out_dir) / MANIFEST
    if current.exists():
        m = read_manifest(out_dir)
        return m if variant_key(m) == key else None
    return None


def remove_variants(out_dir: Path, keys: list[str]) -> list[Path]:
    """Remove the variants ``keys`` (never the current one) and the files no remaining variant lists.

    Each record goes first (one atomic unlink), its files after: a variant is listed whole or not at
    all, so no record ever points to a deleted file; a removal killed half-way leaves only files no
    record lists, which the next one (or the next preprocess) removes. Returns the files removed."""
    out_dir = Path(out_dir)
    current = read_manifest(out_dir)
    if variant_key(current) in keys:
        raise ValueError("the current variant of a folder is not removed")
    for k in keys:
        _variant_path(out_dir, k).unlink(missing_ok=True)
    return collect_garbage(out_dir, current)


def collect_garbage(out_dir: Path, manifest: Manifest) -> list[Path]:
    """Remove stage files that neither the complete manifest nor any recorded variant lists, and stale
    shard records; returns the stage files removed."""
    variants = [manifest] + [Manifest.from_dict(json.loads(p.read_text()))
                             for p in ((out_dir / VARIANTS).glob("*.json") if (out_dir / VARIANTS).exists() else ())]
    keep = {c.path(out_dir, st) for m in variants for c in m.chunks for st in c.outputs}
    removed = []
    for st in manifest.stages.values():
        folder = out_dir / st["folder"]
        if folder.exists():
            for p in folder.glob("*.parquet"):
                if p not in keep:
                    p.unlink(missing_ok=True)
                    removed.append(p)
    parts = out_dir / PARTS
    if parts.exists():
        for p in parts.glob("shard-*.json"):
            p.unlink(missing_ok=True)
        try:
            parts.rmdir()
        except OSError:  # another shard assembling at the same moment got there first
            pass
    return removed


def read_manifest(out_dir: Path) -> Manifest:
    """The complete manifest of a preprocessed folder; a clear error if there is none yet."""
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        missing = verify(Path(out_dir))
        raise InputError(f"{path}: no complete manifest" + (f" ({missing[0]})" if missing else ""))
    return Manifest.from_dict(json.loads(path.read_text()))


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
    manifest = Manifest.from_dict(json.loads(path.read_text()))
    problems = []
    for c in manifest.chunks:
        for stage in c.outputs:
            p = c.path(out_dir, stage)
            if not p.exists():
                problems.append(f"{p}: missing ({stage} of {c.name})")
            elif store.output_key(p) != c.keys[stage]:
                problems.append(f"{p}: cache key does not match the manifest ({stage} of {c.name})")
    return problems


def skipped_lines(out_dir: Path) -> list[str]:
    """What ``mftraj verify`` and ``mftraj info`` say about a complete folder's skipped scenes and
    ignored columns: one line each, with the count first (nothing when there are none)."""
    m = read_manifest(Path(out_dir))
    lines = []
    if m.skipped:
        lines.append(f"{Path(out_dir)}: {len(m.skipped)} scenes skipped as unusable (--skip-bad):")
        lines += [f"  {name}: {rec['reason']}" for name, rec in m.skipped.items()]
    for label, cols in (m.ignored_columns or {}).items():
        lines.append(f"{Path(out_dir)}: ignored the columns {', '.join(cols)} of the {label} files (not in the format)")
    return lines
