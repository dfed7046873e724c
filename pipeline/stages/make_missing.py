"""``mftraj make-missing``: derive the missing-frame variant of a preprocessed folder, cached.

The derived set lives in ``OUT_DIR/missing-drop{K}-{pattern}-seed{S}[-splits]/`` and has the
layout of a preprocessed folder (``manifest.json``, ``tracks/``, ``features/``, ``samples/``),
so ``mftraj train`` and ``mftraj evaluate`` take it as it is. Its scenes are windows
(``<scene>@<t>``, see :mod:`mftraj.pipeline.missing`): each holds the refilled rows of every
agent seen in that window and their recomputed features. That is all the drop changes, so it is
all that is stored: the targets' observed futures (scored, never fed) and the agents' attributes
are the base set's, and the batch reader reads the futures from ``..`` (``manifest["base"]``).
The derived ``tracks`` files hold only ``WINDOW_COLUMNS``; the ``features`` files only the
criteria, row for row in the order of ``tracks``, as one ``float32`` array per chunk
(``features/<chunk>-<key>.npy``): the batch reader memory-maps it as it is, so the features,
most of the set's bytes, are stored once (a compressed copy beside the reader's arrays would
double them for a ~1.2x compression of float noise).

Storage stays bounded because windows, not samples, are stored: all targets at one (scene, t)
share one window, so a highway recording costs about H times its own rows (16 history steps)
whatever its number of targets per frame. Each chunk is processed in blocks of windows and
streamed to disk, so memory does not grow with the recording either.

The samples keep their base identity (target, t, split, neighbour list), so the drop levels are
compared on exactly the same samples; the feature standardisation is the base set's training
statistics (a model trained on the base set sees its inputs on the same scale).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import polars as pl
from tqdm.auto import tqdm

from ...version import __version__
from ...config import ConfigError, MissingConfig, PreprocessConfig, config_hash, to_dict
from ..features import FEATURE_COLUMNS, KERNEL_VERSION
from ..missing import drop_and_refill, window_features, window_name, window_rows
from ..samples import resolve
from ..schema import InputError
from . import store
from .manifest import MANIFEST, ChunkRecord, Manifest, read_manifest, write_manifest

# 2: windows hold only their history rows; futures and attributes are read from the base set
# 3: their features are one memory-mappable .npy per chunk, the reader's own input (stored once)
MISSING_VERSION = 3
STAGES = ("tracks", "features", "samples")
WINDOW_COLUMNS = {"scene": pl.String(), "agent": pl.Int64(), "frame": pl.Int64(), "x": pl.Float64(),
                  "y": pl.Float64(), "observed": pl.Boolean(), "available": pl.Int64(), "segment": pl.Int32()}


def find_out_dir(given: Path | None, cwd: Path | None = None) -> Path:
    """The preprocessed folder to derive from: ``given``, else ``./out`` if it holds one, else ``.``."""
    if given is not None:
        return Path(given)
    cwd = Path(cwd or Path.cwd())
    for cand in (cwd / "out", cwd):
        if (cand / MANIFEST).exists() and not read_manifest(cand).is_missing_set:
            return cand
    raise InputError(f"no preprocessed folder in {cwd} or {cwd / 'out'}: give OUT_DIR, the folder "
                     "that mftraj preprocess wrote")


def _window_block(tracks: pl.DataFrame, samples: pl.DataFrame, cfg: MissingConfig, pcfg: PreprocessConfig,
                  history: int, rate_hz: float) -> tuple[pl.DataFrame, dict]:
    """The refilled history rows (with their features) of the windows of ``samples``, sorted by (scene, agent, frame).

    Only what the drop changes is returned: each window's positions and recomputed features. The
    targets' futures and the agents' attributes are the base set's and are read from there.
    """
    windows = samples.select("scene", t="frame", agent="agent")
    rows = window_rows(tracks, windows, history)
    filled = drop_and_refill(rows, cfg)
    # the graph leaves out static agents (node_types "dynamic"), so the features need each agent's type
    types = tracks.select("scene", "agent", "agent_type").unique(["scene", "agent"], keep="first")
    typed = filled.join(types, on=["scene", "agent"], how="left", maintain_order="left")
    feats = window_features(typed, rate_hz, pcfg.features)
    out = (
        filled.with_columns(available=pl.col("t"), scene=window_name(pl.col("scene"), pl.col("t")))
        .rename({"kept": "observed"})
        .drop("t")
        .sort("scene", "agent", "frame")
    )
    out = pl.concat([out, feats.select(FEATURE_COLUMNS)], how="horizontal")  # same order (both sorted)
    n_obs = rows.group_by("scene", "t", "agent").agg(e=(~(pl.col("is_target") & (pl.col("frame") == pl.col("t")))).sum())
    stats = {"windows": int(windows.select("scene", "t").n_unique()), "agent_windows": n_obs.height,
             "dropped_rows": int(rows.height - filled["kept"].sum()),
             "short_agent_windows": int((n_obs["e"] < cfg.drop).sum())}
    return out, stats


def _chunk(out_dir: Path, dst: Path, c: ChunkRecord, cfg: MissingConfig, pcfg: PreprocessConfig, keys: dict,
           history: int, rate_hz: float, block_windows: int) -> tuple[ChunkRecord, bool] | None:
    """Derive one chunk (streamed in blocks of windows).

    Returns its record and whether it was computed now (else reused), or None if it has no
    samples to derive. The record is kept in the samples file's metadata, so a reused chunk
    gives the same manifest.
    """
    paths = {st: dst / st / f"{c.name}-{keys[st][:12]}.parquet" for st in STAGES}
    paths["features"] = store.npy_path(dst / "features", c.name, keys["features"])
    if all(store.is_current(paths[st], keys[st]) for st in STAGES):
        return ChunkRecord.from_dict(store.parquet_meta(paths["samples"])), False
    samples = pl.read_parquet(c.path(out_dir, "samples")).filter(pl.col("split").is_in(list(cfg.splits)))
    if samples.height == 0:
        return None
    tracks = pl.read_parquet(c.path(out_dir, "tracks"), columns=["scene", "agent", "frame", "x", "y", "segment", "observed", "agent_type"])
    samples = samples.with_columns(_w=window_name(pl.col("scene"), pl.col("frame"))).sort("_w", "agent")
    names = samples["_w"].unique(maintain_order=True)
    totals = {"windows": 0, "agent_windows": 0, "dropped_rows": 0, "short_agent_windows": 0, "rows": 0}
    with store.ParquetStream(paths["tracks"], keys["tracks"]) as tw, \
            store.NpyStream(paths["features"]) as fw:
        for b in range(0, len(names), block_windows):
            block = samples.filter(pl.col("_w").is_in(names[b : b + block_windows].implode()))
            lo, hi = int(block["frame"].min()) - history + 1, int(block["frame"].max())
            part = tracks.filter(pl.col("scene").is_in(block["scene"].unique().implode())
                                 & pl.col("frame").is_between(lo, hi))
            rows, stats = _window_block(part, block.drop("_w"), cfg, pcfg, history, rate_hz)
            tw.write(rows.select([pl.col(k).cast(v) for k, v in WINDOW_COLUMNS.items()]))
            fw.write(rows.select([pl.col(f).cast(pl.Float32) for f in FEATURE_COLUMNS]).to_numpy())
            for k, v in stats.items():
                totals[k] += v
            totals["rows"] += rows.height
    derived = samples.with_columns(scene=pl.col("_w")).drop("_w").sort("scene", "agent", "frame")
    counts = derived.group_by("split").len().sort("split")
    record = ChunkRecord(name=c.name, keys=keys, outputs={st: str(p.relative_to(dst)) for st, p in paths.items()},
                         # where the reader finds the targets' futures (relative to the base folder)
                         base={"tracks": c.outputs["tracks"], "key": c.keys["tracks"]},
                         samples={r["split"]: r["len"] for r in counts.iter_rows(named=True)}, **totals)
    store.write_parquet(derived, paths["samples"], keys["samples"], record.to_dict())
    return record, True


@dataclass(frozen=True)
class MissingResult:
    """What :func:`run_make_missing` did."""

    folder: Path  # the derived set
    manifest: Manifest  # its manifest
    computed: int  # chunks computed now (the others were reused)
    seconds: float


def run_make_missing(out_dir: Path, cfg: MissingConfig, progress: bool = True,
                     block_windows: int = 256) -> MissingResult:
    """Derive (or bring up to date) the missing-frame set of ``out_dir``; returns its manifest and timings.

    A chunk is recomputed only when its base files, the options or the code version changed; the
    manifest is written last, so an interrupted run leaves the previous derived set usable and
    resumes chunk by chunk.
    """
    out_dir = Path(out_dir)
    base = read_manifest(out_dir)
    if base.is_missing_set:
        raise InputError(f"{out_dir}: already a missing-frame set; give the preprocessed folder it came from")
    pcfg = base.preprocess_config
    proto = resolve(pcfg.samples, base.dataset, base.rate_hz)
    if cfg.drop >= proto.history:
        raise ConfigError(f"make-missing: --drop {cfg.drop} must be below the window length H = {proto.history} "
                         "steps (the target's step at t is never dropped)")
    dst = out_dir / cfg.folder
    store.remove_temporaries(dst)
    t0 = time.time()
    chunks, computed = [], 0
    for c in tqdm(base.chunks, desc=f"make-missing drop {cfg.drop}", unit="chunk", disable=not progress):
        key = config_hash("missing", MISSING_VERSION, KERNEL_VERSION, cfg, pcfg.features,
                          proto.history, proto.future, c.keys["tracks"], c.keys["samples"])
        keys = {st: config_hash(key, st) for st in STAGES}
        res = _chunk(out_dir, dst, c, cfg, pcfg, keys, proto.history, base.rate_hz, block_windows)
        if res is not None:
            chunks.append(res[0])
            computed += res[1]
    if not chunks:
        raise InputError(f"{out_dir}: no samples in the splits {', '.join(cfg.splits)} to derive")
    manifest = Manifest(
        dataset=base.dataset, rate_hz=base.rate_hz, config=base.config, config_hash=base.config_hash,
        mftraj_version=__version__, base={"folder": "..", "plan_key": base.plan_key},
        missing={**to_dict(cfg), "version": MISSING_VERSION, "history": proto.history, "layout": "history"},
        stages={st: {"folder": st, "version": MISSING_VERSION} for st in STAGES},
        chunks=tuple(chunks), n_chunks=len(chunks), feature_stats=base.feature_stats,
    )
    store.atomic_write_json(dst / "features" / "stats.json", base.feature_stats)
    write_manifest(dst, manifest)
    return MissingResult(dst, manifest, computed, time.time() - t0)


def summary(manifest: Manifest) -> str:
    """One line for the CLI."""
    tot = {k: sum(getattr(c, k) for c in manifest.chunks)
           for k in ("windows", "agent_windows", "dropped_rows", "short_agent_windows")}
    n = manifest.split_counts()
    m = manifest.missing
    return (f"drop {m['drop']} of {m['history']} steps ({m['pattern']}, seed {m['seed']}): {tot['windows']} windows, "
            f"{tot['dropped_rows']} steps dropped, {tot['short_agent_windows']} of {tot['agent_windows']} agent-windows "
            f"had fewer than {m['drop']} to drop; samples " + ", ".join(f"{k} {v}" for k, v in sorted(n.items())))

