"""``mftraj preprocess``: raw -> ``parsed/`` -> ``tracks/`` -> ``features/`` -> ``samples/``, chunk by chunk.

Scenes are independent, so the unit of work is a *chunk*: a fixed, deterministic group of
consecutive scenes (one scene for highway recordings, a few hundred Argoverse scenarios). Each
chunk's output of each stage is one Parquet file whose name and metadata carry a cache key:
the hash of the stage's config, its code version and the key of its input (for ``parse``: the
chunk's scenes and the SHA-256 of their raw files). A run recomputes a stage of a chunk only when
that key changed, so a rerun does no work, a changed imputation option redoes ``tracks`` and what
follows but not ``parse``, a new radius redoes ``features`` and ``samples`` only, and an edited raw
file redoes only its chunk.

``--shard I/N`` keeps the chunks whose index is I modulo N, so a job array spreads a dataset over
machines into the same folder. Each shard writes ``manifest.d/shard-I-of-N.json``; whichever
shard completes the set assembles ``manifest.json``. Memory is bounded by one chunk per worker.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import polars as pl
from tqdm.auto import tqdm

from ...version import __version__
from ...config import DATASET_REGISTRY, PreprocessConfig, config_hash, key_form
from ..adapters import SceneRef, canonical_name, get_adapter
from ..features import FEATURE_COLUMNS, FEATURES_VERSION, _run_starts, compute_features
from ..impute import compute_imputed
from ..jit import torch_threads_kept
from ..rawio import walk_raw, walk_tree
from ..samples import compute_samples, scene_splits, train_feature_stats
from ..samples import resolve as resolve_protocol
from ..schema import TRACK_SCHEMA, InputError, validate_tracks
from . import store
from .executors import check_executor, run_on_ray
from .manifest import ChunkRecord, Manifest, skipped_scenes, write_shard_manifest

log = logging.getLogger(__name__)

STAGES = {"parse": "parsed", "tracks": "tracks", "features": "features", "samples": "samples"}  # in order
# bump on output change. samples 2: Argoverse's t is the dataset's step (19, 49), no longer the first
# frame + history - 1, so a folder made with another --history-s (or --train-targets moving with one)
# holds other samples; at the default windows every sample is unchanged.
STAGE_VERSION = {"parse": 1, "tracks": 1, "features": FEATURES_VERSION, "samples": 2}
DEFAULT_CHUNK_SCENES = {name: spec.chunk_scenes for name, spec in DATASET_REGISTRY.items()}


@dataclass(frozen=True)
class Chunk:
    """A fixed group of consecutive scenes: the unit of work, caching and sharding."""

    index: int
    scenes: tuple[SceneRef, ...]

    @property
    def name(self) -> str:
        return f"part-{self.index:05d}"

    @property
    def files(self) -> list[str]:
        return sorted({f for s in self.scenes for f in s.files})


@dataclass(frozen=True)
class PreprocessResult:
    """What :func:`run_preprocess` did."""

    manifest: Path | None  # manifest.json; None until every shard of the job has finished
    chunks: tuple[ChunkRecord, ...]  # this shard's chunks
    computed: dict[str, int]  # stage -> chunks computed now (the others were reused)
    placement: dict[str, dict] = field(default_factory=dict)  # --executor ray: chunk -> where its task ran
    no_future: tuple[str, ...] = ()  # scenarios of train or val whose target has no future step to score

    @property
    def rows(self) -> int:
        return sum(c.rows for c in self.chunks)

    @property
    def n_scenes(self) -> int:
        return sum(len(c.scenes) for c in self.chunks)

    @property
    def skipped(self) -> dict[str, dict]:
        """This shard's scenes that ``skip_bad`` left out: scene -> its files and the reason."""
        return skipped_scenes(self.chunks)


def plan_chunks(scenes: list[SceneRef], chunk_scenes: int, by_file: bool = False) -> list[Chunk]:
    """Group the (name-sorted) scenes into chunks of ``chunk_scenes`` consecutive scenes; ``by_file``:
    the scenes of each raw file in their order there (``select``), a chunk never spanning two files."""
    if by_file:
        order = sorted(scenes, key=lambda s: (s.files, s.select))
        chunks: list[list[SceneRef]] = []
        for s in order:
            if not chunks or chunks[-1][-1].files != s.files or len(chunks[-1]) == chunk_scenes:
                chunks.append([])
            chunks[-1].append(s)
    scenes = sorted(scenes, key=lambda s: s.name)
    dups = sorted(n for n, k in Counter(s.name for s in scenes).items() if k > 1)
    if dups:
        dup = dups[0]
        raise InputError(f"two raw files give the same scene name {dup!r}; rename one")
    if by_file:
        return [Chunk(i, tuple(c)) for i, c in enumerate(chunks)]
    return [Chunk(i, tuple(scenes[j : j + chunk_scenes])) for i, j in enumerate(range(0, len(scenes), chunk_scenes))]


def list_scenes_cached(dataset: str, raw_dir: Path, cfg: PreprocessConfig, cache_dir: Path) -> list[SceneRef]:
    """The adapter's scene list, cached on the folder's listing (file names, sizes, mtimes; folder
    names) and options. The folders are in the key because a folder can be bad input without a
    file in it (an Argoverse 2 scenario folder without its parquet): added after a run, it must
    not be hidden by the listing that run cached."""
    if not raw_dir.is_dir():
        raise InputError(f"{raw_dir}: raw folder does not exist")
    tree = list(walk_tree(raw_dir))
    files = walk_raw(raw_dir, tree)
    if not files:
        raise InputError(f"{raw_dir}: raw folder is empty")
    stats = [(raw_dir / f).stat() for f in files]
    stamps = [[f, st.st_size, st.st_mtime_ns] for f, st in zip(files, stats)]
    key = config_hash("scenes", dataset, cfg.parse, stamps, [str(rel) for rel, _, _ in tree])
    cache = cache_dir / f"scenes-{key}.json"
    if cache.exists():
        return [SceneRef(s["name"], tuple(s["files"]), tuple(s["select"])) for s in json.loads(cache.read_text())]
    scenes = get_adapter(dataset).list_scenes(raw_dir, cfg.parse)
    if not scenes:
        raise InputError(f"{raw_dir}: no {dataset} scenes found")
    store.atomic_write_json(cache, [dataclasses.asdict(s) for s in scenes])  # type: ignore[arg-type]
    return scenes


def _output(out_dir: Path, stage: str, chunk: Chunk, key: str) -> Path:
    return out_dir / STAGES[stage] / f"{chunk.name}-{key[:12]}.parquet"


def process_chunk(dataset: str, raw_dir: Path, out_dir: Path, chunk: Chunk, keys: dict, cfg: PreprocessConfig,
                  splits: dict[str, str] | None = None) -> tuple[ChunkRecord, list[str]]:
    """Bring one chunk's ``parsed``, ``tracks``, ``features`` and ``samples`` files up to date.

    Returns its record and the stages computed now (the rest were reused).

    Runs in a worker process. A stage is computed only if its file with the current key is absent,
    and its input is read from disk when that is current (:class:`_ChunkStages`). The record is the
    same whether the files were computed now or reused (stage statistics live in each file's
    metadata, :func:`_chunk_record`), so manifests are deterministic.
    """
    stages = _ChunkStages(dataset, raw_dir, out_dir, chunk, keys, cfg, splits)
    try:
        computed = stages.bring_up_to_date()
    finally:
        # the tables go now, also on an error (whose traceback keeps this frame alive), so a worker's
        # memory stays at one chunk. (The stages were once closures referring to each other: a
        # reference cycle that kept every chunk's tables until Python's cyclic GC ran.)
        stages.data.clear()
    return _chunk_record(out_dir, chunk, keys, stages.paths), computed


class _ChunkStages:
    """One chunk's stages: each table is read from its file when that is current, else computed from
    the tables before it (read or computed in turn) and written, once per run."""

    def __init__(self, dataset: str, raw_dir: Path, out_dir: Path, chunk: Chunk, keys: dict,
                 cfg: PreprocessConfig, splits: dict[str, str] | None) -> None:
        self.adapter = get_adapter(dataset)
        self.raw_dir, self.chunk, self.keys, self.cfg, self.splits = raw_dir, chunk, keys, cfg, splits
        self.rate_hz = cfg.parse.rate_hz or self.adapter.RATE_HZ
        self.proto = resolve_protocol(cfg.samples, dataset, self.rate_hz)
        self.paths = {st: _output(out_dir, st, chunk, keys[st]) for st in STAGES}
        self.data: dict[str, pl.DataFrame] = {}
        self.computed: list[str] = []

    def bring_up_to_date(self) -> list[str]:
        """Compute every stage whose file is not current; return those computed, in order."""
        for stage in STAGES:
            if not store.is_current(self.paths[stage], self.keys[stage]):
                self.get(stage)
        return self.computed

    def get(self, stage: str) -> pl.DataFrame:
        if stage not in self.data:
            if store.is_current(self.paths[stage], self.keys[stage]):
                self.data[stage] = pl.read_parquet(self.paths[stage])
            else:
                self.data[stage], meta = getattr(self, f"_compute_{stage}")()
                store.write_parquet(self.data[stage], self.paths[stage], self.keys[stage], meta)
                self.computed.append(stage)
        return self.data[stage]

    def _compute_parse(self) -> tuple[pl.DataFrame, dict]:
        return _parse_chunk(self.adapter, self.raw_dir, self.chunk, self.cfg)

    def _compute_tracks(self) -> tuple[pl.DataFrame, dict]:
        parsed = self.get("parse")
        df = validate_tracks(compute_imputed(parsed, self.cfg.impute, self.rate_hz), f"tracks of {self.chunk.name}")
        return df, {**store.parquet_meta(self.paths["parse"]), "imputed": df.height - parsed.height}

    def _compute_features(self) -> tuple[pl.DataFrame, dict]:
        history = self.proto.per_scenario and self.cfg.features.frames == "history"
        df = compute_features(self.get("tracks"), self.cfg.features, self.proto.t_step if history else None)
        return df.with_columns(pl.col(FEATURE_COLUMNS).cast(pl.Float32)), {}

    def _compute_samples(self) -> tuple[pl.DataFrame, dict]:
        df = compute_samples(self.get("tracks"), self.proto, self.cfg.samples, self.splits)
        return df, {"train_feature_stats": train_feature_stats(self.get("features"), df)}


def _parse_chunk(adapter, raw_dir: Path, chunk: Chunk, cfg: PreprocessConfig) -> tuple[pl.DataFrame, dict]:
    """The chunk's canonical table and its ``parsed`` metadata: per-scene stats, and the columns
    beyond a format's that the adapter ignored."""
    df, scene_stats = _read_chunk(adapter, raw_dir, chunk, cfg)
    _log_scene_stats(scene_stats)
    ignored = _pop_ignored_columns(scene_stats)
    meta = {"scenes": scene_stats}
    if ignored:
        meta["ignored_columns"] = ignored
    return df, meta


def _read_chunk(adapter, raw_dir: Path, chunk: Chunk, cfg: PreprocessConfig) -> tuple[pl.DataFrame, dict]:
    if hasattr(adapter, "read_scenes"):  # many small scenes: read as one table (see the adapter)
        try:
            return adapter.read_scenes(raw_dir, list(chunk.scenes), cfg.parse)
        except InputError:
            if not cfg.parse.skip_bad:
                raise
            return _read_one_by_one(adapter, raw_dir, chunk, cfg)  # which scenes are bad, and why
    return _read_one_by_one(adapter, raw_dir, chunk, cfg)


def _log_scene_stats(scene_stats: dict) -> None:
    for name, stats in scene_stats.items():
        if stats.get("duplicates_dropped"):
            log.warning("%s: dropped %d duplicated rows", name, stats["duplicates_dropped"])
        if "skipped" in stats:
            log.warning("%s: skipped: %s", name, stats["skipped"])


def _pop_ignored_columns(scene_stats: dict) -> dict[str, list[str]]:
    """Take each scene's ``ignored_columns`` out of its stats and merge them: columns beyond a format's
    are named once per chunk (the manifest: once per folder), not per scene."""
    ignored: dict[str, set[str]] = {}
    for stats in scene_stats.values():
        for label, cols in stats.pop("ignored_columns", {}).items():
            ignored.setdefault(label, set()).update(cols)
    return {k: sorted(v) for k, v in sorted(ignored.items())}


def _chunk_record(out_dir: Path, chunk: Chunk, keys: dict, paths: dict[str, Path]) -> ChunkRecord:
    """The chunk's manifest record, from its current files alone (so the same whether computed or reused)."""
    meta = store.parquet_meta(paths["tracks"])
    sample_counts = pl.scan_parquet(paths["samples"]).group_by("split").len().collect()
    counts = _track_counts(pl.read_parquet(paths["tracks"], columns=["scene", "agent", "segment"]))
    return ChunkRecord(
        name=chunk.name,
        scenes={s.name: {"files": list(s.files), **meta["scenes"].get(s.name, {})} for s in chunk.scenes},
        keys=dict(keys),
        outputs={st: str(p.relative_to(out_dir)) for st, p in paths.items()},
        **counts,
        imputed_rows=meta["imputed"],
        ignored_columns=store.parquet_meta(paths["parse"]).get("ignored_columns"),
        samples={r["split"]: r["len"] for r in sample_counts.sort("split").iter_rows(named=True)},
        train_feature_stats=store.parquet_meta(paths["samples"])["train_feature_stats"],
    )


def _read_one_by_one(adapter, raw_dir: Path, chunk: Chunk, cfg: PreprocessConfig) -> tuple[pl.DataFrame, dict]:
    """A chunk read scene by scene; with ``skip_bad``, a scene whose file is bad input is left out and
    its stats say why (``{"skipped": the error, its raw folder left off}``), else its error is raised."""
    parts, scene_stats = [], {}
    for ref in chunk.scenes:
        try:
            part, scene_stats[ref.name] = adapter.read_scene(raw_dir, ref, cfg.parse)
        except InputError as e:
            if not cfg.parse.skip_bad:
                raise
            # relative to the raw folder: the manifest holds no machine's paths
            scene_stats[ref.name] = {"skipped": str(e).replace(f"{raw_dir}{os.sep}", "")}
            continue
        parts.append(part)
    if parts:
        return pl.concat(parts), scene_stats
    return pl.DataFrame(schema=TRACK_SCHEMA), scene_stats  # every scene skipped: the chunk holds none


def _track_counts(tracks: pl.DataFrame) -> dict[str, int]:
    """Rows, agents and segments of a track table sorted by (scene, agent, frame): as runs of equal
    keys, where counting distinct (scene, agent) pairs hashed strings (a chunk's slowest query)."""
    scene, agent = tracks["scene"].rle_id().to_numpy(), tracks["agent"].to_numpy()
    return {"rows": tracks.height, "agents": len(_run_starts(scene, agent)) - 1,
            "segments": len(_run_starts(scene, agent, tracks["segment"].to_numpy())) - 1}


def cluster_chunk(args: tuple) -> tuple[ChunkRecord, list[str]]:
    """:func:`process_chunk` as one task of a cluster (``--executor ray``), which may be a retry.

    A killed earlier attempt of this task may have left half-written temporaries of this chunk. No
    other task writes this chunk's files (the chunks of one plan are disjoint), so only such leftovers
    can match; the run-start cleanup in run_preprocess cannot see them, the retry happens within the run.
    """
    dataset, raw_dir, out_dir, chunk, keys, cfg, splits = args
    for folder in STAGES.values():
        store.remove_temporaries(out_dir / folder, prefix=f"{chunk.name}-")
    return process_chunk(dataset, raw_dir, out_dir, chunk, keys, cfg, splits)


def _worker_init(threads: int) -> None:
    # Workers share the cores: each gets its slice of threads for the numba kernels (polars: _pool).
    from .. import kernels

    kernels.set_threads(threads)


def worker_threads() -> tuple[int, int]:
    """(polars threads, kernel threads) of this process: what a worker runs with."""
    from .. import kernels

    return pl.thread_pool_size(), kernels.get_threads()


@contextmanager
def _pool(workers: int, threads: int) -> Iterator[ProcessPoolExecutor]:
    """``workers`` spawned processes with ``threads`` threads each for polars and the kernels.

    polars sizes its thread pool once, when it is imported, and a spawned worker imports it while
    unpickling its initializer (this module imports polars), before the initializer could set
    ``POLARS_MAX_THREADS``: so the variable is set here, in the environment the workers inherit,
    unless the user set it. (Set in the initializer it had no effect: every worker ran as many
    polars threads as the machine has cores.) ``OPENBLAS_NUM_THREADS`` the same way, to 1: LAPACK's
    own threads would fight the kernels' for the cores. Both only while the pool runs: the
    caller's environment is as it was afterwards.
    """
    import multiprocessing as mp

    want = {"POLARS_MAX_THREADS": str(threads), "OPENBLAS_NUM_THREADS": "1"}
    unset = [k for k in want if k not in os.environ]
    os.environ.update({k: want[k] for k in unset})
    try:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init, initargs=(threads,)) as pool:
            yield pool
    finally:
        for k in unset:
            os.environ.pop(k, None)


def run_preprocess(
    dataset: str,
    raw_dir: Path,
    out_dir: Path,
    cfg: PreprocessConfig | None = None,
    workers: int | None = None,
    shard: tuple[int, int] = (0, 1),
    chunk_scenes: int | None = None,
    progress: bool = True,
    executor: str = "local",
    address: str | None = None,
) -> PreprocessResult:
    """Run every preprocessing stage on this shard's chunks and return what it did.

    Parameters
    ----------
    dataset : ``ngsim``, ``highd``, ``argoverse1`` or ``argoverse2``.
    raw_dir, out_dir : the raw folder and the output folder (created if needed).
    cfg : the stage configs (defaults if None); ``cfg.parse.dataset`` is overwritten by ``dataset``.
    workers : processes working on chunks at once (default: the machine's cores); outputs do not
        depend on it.
    shard : (I, N): process only the chunks with index I modulo N.
    chunk_scenes : scenes per chunk (default per dataset); part of the plan, so keep it equal across
        the shards of one job.
    executor : ``local`` (processes on this machine) or ``ray`` (one Ray task per chunk, on the cluster
        at ``address``; see :mod:`.executors`); outputs do not depend on it.

    Returns
    -------
    The manifest's path (None until every shard has finished), this shard's chunk records,
    how many chunks each stage computed (the others were reused) and, with ``executor="ray"``,
    where each chunk's task ran.
    """
    check_executor(executor, address, workers)
    dataset = canonical_name(dataset)
    raw_dir, cfg = resolved_config(dataset, raw_dir, cfg)
    out_dir = Path(out_dir)
    _prepare_out_dir(out_dir)
    cache_dir = out_dir / ".cache"

    scenes = list_scenes_cached(dataset, raw_dir, cfg, cache_dir)
    chunks = plan_chunks(scenes, chunk_scenes or DEFAULT_CHUNK_SCENES[dataset], DATASET_REGISTRY[dataset].chunk_by_file)
    i_shard, n_shards = shard
    mine = [c for c in chunks if c.index % n_shards == i_shard]
    fingerprints = store.fingerprint_files(raw_dir, sorted({f for c in mine for f in c.files}),
                                           cache_dir / "fingerprints.json")
    jobs = _chunk_jobs(dataset, cfg, scenes, mine, fingerprints)

    with torch_threads_kept():  # in a process that also trains (mftraj run), the kernels launch numba's threads
        records, placement = _run_jobs(dataset, raw_dir, out_dir, cfg, jobs, workers, executor, address, progress)
    computed = {st: sum(st in ran for _, ran in records) for st in STAGES}
    part = _shard_manifest(dataset, raw_dir, out_dir, cfg, chunks, fingerprints, [r for r, _ in records])
    manifest_path = write_shard_manifest(out_dir, part, shard)
    no_future = _without_future(out_dir, part.chunks) if DATASET_REGISTRY[dataset].scenario else ()
    return PreprocessResult(manifest_path, part.chunks, computed, placement, no_future)


NAMED = 10  # scenarios named in the line on those without a future (then a count)


def _without_future(out_dir: Path, chunks: tuple[ChunkRecord, ...]) -> tuple[str, ...]:
    """The train and val scenarios whose target has no observed future step (a test-layout file,
    Argoverse 2's 50 steps, in a train/ or val/ folder), said in one line: their samples count in a
    report's samples but not in its scored ones. Read from the samples tables (three columns), so
    a cached folder says it too."""
    names = pl.concat([pl.read_parquet(c.path(out_dir, "samples"), columns=["scene", "split", "n_future"])
                       for c in chunks] or [pl.DataFrame(schema={"scene": pl.String, "split": pl.String,
                                                                 "n_future": pl.Int32})])
    names = names.filter((pl.col("split") != "test") & (pl.col("n_future") == 0))["scene"].unique(maintain_order=True)
    if len(names):
        shown = ", ".join(names[:NAMED].to_list()) + (f" and {len(names) - NAMED} more" if len(names) > NAMED else "")
        log.warning("%d scenarios of the train/val splits have no future to score (a test-layout file, only "
                    "the observed steps, outside a test/ folder?): %s", len(names), shown)
    return tuple(names.to_list())


def resolved_config(dataset: str, raw_dir: Path, cfg: PreprocessConfig | None) -> tuple[Path, PreprocessConfig]:
    """The raw folder and the config :func:`run_preprocess` works with (and records in the manifest,
    as :func:`mftraj.config.key_form` of it): ``cfg`` (default: the defaults) for ``dataset``."""
    dataset = canonical_name(dataset)
    cfg = cfg or PreprocessConfig()
    # the dataset's own options stay where they are its (a record of another dataset's carries that one's)
    own = cfg.parse.options if cfg.parse.dataset == dataset else None
    cfg = dataclasses.replace(cfg, parse=dataclasses.replace(cfg.parse, dataset=dataset, options=own))
    return raw_file(dataset, Path(raw_dir), cfg)


def raw_file(dataset: str, raw: Path, cfg: PreprocessConfig) -> tuple[Path, PreprocessConfig]:
    """The raw folder and config of ``raw``: as they are, unless the dataset's adapter reads single
    files too (``from_raw``: the tracks table), whose hook gives a file's folder and the config that
    reads only it (and a folder's config that reads all of it), so that the manifest, the cache keys
    and the fingerprints work on a folder as for every dataset."""
    from_raw = getattr(get_adapter(dataset), "from_raw", None)
    if from_raw is None:
        return raw, cfg
    folder, parse = from_raw(raw, cfg.parse)
    return folder, dataclasses.replace(cfg, parse=parse)


def _prepare_out_dir(out_dir: Path) -> None:
    """Create the output folder and remove what an interrupted earlier run left half-written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for folder in STAGES.values():
        store.remove_temporaries(out_dir / folder)


def _chunk_jobs(dataset: str, cfg: PreprocessConfig, scenes: list[SceneRef], mine: list[Chunk],
                fingerprints: dict) -> list[tuple[Chunk, dict[str, str], dict[str, str] | None]]:
    """(chunk, its stage keys, its scenes' splits) for each of this shard's chunks.

    A per-scenario (or per-recording) split is of the whole folder's scenes, not this shard's, so
    every shard assigns a scene the same split."""
    proto = resolve_protocol(cfg.samples, dataset, cfg.parse.rate_hz or get_adapter(dataset).RATE_HZ)
    scene_level = proto.per_scenario or proto.split == "recording"
    splits = None
    if scene_level:
        # an adapter may know each scene's split itself (the tracks table's split column), unless --split says
        own = getattr(get_adapter(dataset), "scene_splits", None)
        splits = own(scenes) if own and proto.per_scenario and cfg.samples.split is None else None
        splits = splits or scene_splits({s.name: list(s.files) for s in scenes}, proto, cfg.samples)
    jobs = []
    for c in mine:
        c_splits = {s.name: splits[s.name] for s in c.scenes} if splits else None
        jobs.append((c, _stage_keys(dataset, cfg, c, fingerprints, c_splits), c_splits))
    return jobs


def _stage_keys(dataset: str, cfg: PreprocessConfig, chunk: Chunk, fingerprints: dict,
                splits: dict[str, str] | None) -> dict[str, str]:
    """Each stage's cache key: its version and config, chained to its input's key (``parse``'s input:
    the chunk's scenes and the SHA-256 of their raw files)."""
    pkey = config_hash("parse", STAGE_VERSION["parse"], dataset, cfg.parse,
                       [dataclasses.asdict(s) for s in chunk.scenes],
                       {f: fingerprints[f]["sha256"] for f in chunk.files})
    tkey = config_hash("tracks", STAGE_VERSION["tracks"], pkey, cfg.impute)
    fkey = config_hash("features", STAGE_VERSION["features"], tkey, cfg.features)
    skey = config_hash("samples", STAGE_VERSION["samples"], tkey, fkey, cfg.samples, splits)
    return {"parse": pkey, "tracks": tkey, "features": fkey, "samples": skey}


def _run_jobs(dataset: str, raw_dir: Path, out_dir: Path, cfg: PreprocessConfig, jobs: list, workers: int | None,
              executor: str, address: str | None, progress: bool
              ) -> tuple[list[tuple[ChunkRecord, list[str]]], dict[str, dict]]:
    """:func:`process_chunk` on every job: on Ray, in this process, or in a pool of ``workers``.

    Returns the (record, stages computed) pairs sorted by chunk name and, on Ray, where each ran."""
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs) or 1))
    records: list[tuple[ChunkRecord, list[str]]] = []
    placement: dict[str, dict] = {}
    bar = tqdm(total=len(jobs), desc=f"preprocess {dataset}", unit="chunk", disable=not progress)
    if executor == "ray":
        # absolute paths: a task runs in another process, maybe on another node, from another folder
        tasks = [(c.name, (dataset, raw_dir.resolve(), out_dir.resolve(), c, keys, cfg, c_splits))
                 for c, keys, c_splits in jobs]
        records, placement = run_on_ray(cluster_chunk, tasks, address, echo=tqdm.write, on_done=bar.update)
    elif workers == 1:
        for c, keys, c_splits in jobs:
            records.append(process_chunk(dataset, raw_dir, out_dir, c, keys, cfg, c_splits))
            bar.update()
    else:
        with _pool(workers, max(1, (os.cpu_count() or 1) // workers)) as pool:
            futures = [pool.submit(process_chunk, dataset, raw_dir, out_dir, c, keys, cfg, c_splits)
                       for c, keys, c_splits in jobs]
            for fut in as_completed(futures):
                records.append(fut.result())
                bar.update()
    bar.close()
    records.sort(key=lambda r: r[0].name)
    return records, placement


def _shard_manifest(dataset: str, raw_dir: Path, out_dir: Path, cfg: PreprocessConfig, chunks: list[Chunk],
                    fingerprints: dict, records: list[ChunkRecord]) -> Manifest:
    """This shard's part of the manifest; its plan key tells which shards belong to one job."""
    # the stage versions are part of the plan: shards of other code versions never merge silently
    plan_key = config_hash("plan", dataset, cfg, [[s.name for s in c.scenes] for c in chunks], STAGE_VERSION)
    return Manifest(
        mftraj_version=__version__,
        dataset=dataset,
        raw_dir=os.path.relpath(raw_dir.resolve(), out_dir.resolve()),
        rate_hz=cfg.parse.rate_hz or get_adapter(dataset).RATE_HZ,
        config=key_form(cfg),  # as hashed: folders written before a field was added or renamed keep their bytes
        config_hash=config_hash(cfg),
        plan_key=plan_key,
        n_chunks=len(chunks),
        stages={st: {"folder": folder, "version": STAGE_VERSION[st]} for st, folder in STAGES.items()},
        raw_files=fingerprints,
        chunks=tuple(records),
    )
