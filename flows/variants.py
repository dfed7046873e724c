"""The data variants of a preprocessed folder: which runs each one serves, and ``mftraj clean``.

A folder keeps every variant it computed (``variants/<key>.json``, ``manifest.json`` the current
one; :mod:`mftraj.pipeline.stages.manifest`), so a run is always scored on its own data and
switching an option back is a cache hit. The price is disk: ``mftraj info`` lists each variant
with its options, its size, what removing it would free and the runs trained on it, and
``mftraj clean`` removes the variants no run uses (the current one is always kept, and so is one
a missing-frame set of the folder was derived from), with their flattened reader arrays.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..model.reader import reader_key
from ..model.train import config_differences
from ..pipeline.stages.store import TMP_MARK
from ..pipeline.stages.manifest import MANIFEST, Manifest, read_manifest, read_variants, remove_variants, variant_key


def _files(out_dir: Path, m: Manifest) -> set[Path]:
    return {c.path(out_dir, st) for c in m.chunks for st in c.outputs}


def _bytes(paths) -> int:
    return sum(p.stat().st_size for p in paths if p.is_file())


def _runs_by_variant(out_dir: Path) -> dict[str, list[str]]:
    """Data key -> the runs of ``out_dir`` trained on it (their ``config.json``)."""
    out: dict[str, list[str]] = {}
    for cfg in sorted((Path(out_dir) / "runs").glob("*/config.json")):
        out.setdefault(json.loads(cfg.read_text()).get("data_key"), []).append(cfg.parent.name)
    return out


def _derived_from(out_dir: Path) -> set[Path]:
    """The base files (tracks) the folder's missing-frame sets read their futures from."""
    used = set()
    for sub in sorted(Path(out_dir).glob("missing-*/" + MANIFEST)):
        for m in read_variants(sub.parent).values():
            used |= {Path(out_dir) / c.base["tracks"] for c in m.chunks if c.base}
    return used


def folder_variants(out_dir: Path) -> list[dict]:
    """Each variant of ``out_dir``, the current one first: its key, whether current, the options that
    differ from the current ones, its size, the bytes only it holds (what removing it frees), its runs."""
    out_dir = Path(out_dir)
    variants = read_variants(out_dir)
    current = read_manifest(out_dir)
    runs = _runs_by_variant(out_dir)
    files = {k: _files(out_dir, m) for k, m in variants.items()}
    derived = _derived_from(out_dir)
    rows = []
    for k, m in variants.items():
        others = set().union(*(f for j, f in files.items() if j != k))
        arrays = _bytes((out_dir / "reader" / reader_key(m)).glob("*"))  # the reader's flattened copy: its alone
        rows.append({"key": k, "current": k == variant_key(current), "options": config_differences(current.config, m.config),
                     "samples": m.split_counts(), "size": _bytes(files[k]) + arrays,
                     "own": _bytes(files[k] - others) + arrays, "runs": runs.get(k, []),
                     "derived": bool(files[k] & derived)})
    return rows


@dataclass(frozen=True)
class CleanResult:
    """What :func:`clean_folder` removed (or, with ``dry_run``, would remove)."""

    variants: list[dict]  # folder_variants' rows of the variants removed
    freed: int  # bytes
    dry_run: bool


def clean_folder(out_dir: Path, dry_run: bool = False) -> CleanResult:
    """Remove the variants of ``out_dir`` that no run uses (nor a missing-frame set derives from), never the
    current one; their stage files and reader arrays go with them. Atomic per variant: its record is
    removed first, so a variant is listed whole or not at all."""
    out_dir = Path(out_dir)
    rows = folder_variants(out_dir)
    drop = [r for r in rows if not (r["current"] or r["runs"] or r["derived"])]
    freed = sum(r["own"] for r in drop)
    if dry_run:
        return CleanResult(drop, freed, dry_run)
    variants = read_variants(out_dir)
    keep_readers = {reader_key(variants[r["key"]]) for r in rows if r not in drop}
    # the records first, then every stage file no remaining record lists (a killed clean's leftovers too)
    remove_variants(out_dir, [r["key"] for r in drop])
    for folder in sorted((out_dir / "reader").glob("*")) if (out_dir / "reader").exists() else ():
        if folder.is_dir() and folder.name not in keep_readers and TMP_MARK not in folder.name:
            gone = folder.with_name(f"{folder.name}{TMP_MARK}clean")  # renamed first: never opened half-removed
            folder.rename(gone)
            shutil.rmtree(gone)
    return CleanResult(drop, freed, dry_run)
