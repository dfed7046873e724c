"""``mftraj.model.data``: a preprocessed folder as a PyTorch data source, for your own models.

It owns the order of the batches (shuffle, seed, epoch, bucketing, the DDP shard of a rank: the
trainer's, which uses this module) and their delivery as tensors through a
``torch.utils.data.IterableDataset`` that yields whole batches, gathered at once by the reader
(:class:`mftraj.model.reader.ShardReader`), under ``DataLoader(num_workers=N)`` with fork or
spawn. It never runs a stage: the folder comes from ``mftraj preprocess``.

    folder = Folder("out")                 # folder.splits == {"train": 230, "val": 27, "test": 16}
    loader = DataLoader(folder.batches("train", batch_size=32, shuffle=True, seed=0),
                        batch_size=None, num_workers=2)
    for epoch in range(3):
        loader.dataset.set_epoch(epoch)
        for batch in loader: ...

The batch contract. ``B`` samples; ``A`` agent slots, the widest sample of the batch (slot 0 the
target, then its neighbours in slot order); ``H`` history steps ending at the prediction time t
(t included), ``F`` future steps t + 1 .. t + F, both at ``Folder.rate_hz``. Positions are in
metres (NGSIM's feet are converted when parsed), in the sample's *local* frame: relative to the
target's position at t and, on Argoverse, rotated so that the target's heading (from step
t - heading_steps to t) points along +x; highway data is not rotated. The scene frame is
``origin + local @ rotation.T``. Every value where its mask is False is 0.

=============  ================  =======  ===========================================================
key            shape             dtype    meaning
=============  ================  =======  ===========================================================
``hist``       [B, A, H, 2]      float32  local position of each agent at each history step (m)
``disp``       [B, A, H, 2]      float32  ``hist[h] - hist[h - 1]`` where both steps are visible (m)
``rel``        [B, A, H, 2]      float32  ``hist[:, a] - hist[:, 0]`` at the same step: relative to the target (m)
``feat``       [B, A, H, 18]     float32  the behaviour features (``FEATURE_COLUMNS``), standardised:
                                          ``(x - mean) / std`` with the training split's statistics
``mask``       [B, A, H]         bool     the agent has a row at that step known by t (observed, or
                                          imputed from observations up to t): the causality rule
``agent_mask`` [B, A]            bool     the slot holds an agent (False: padding)
``fut``        [B, F, 2]         float32  the target's future, local frame (m), only where really observed:
                                          for the loss and scoring only, never a model input
``fut_mask``   [B, F]            bool     the future step was observed
``origin``     [B, 2]            float64  the target's position at t, scene frame (m)
``rotation``   [B, 2, 2]         float64  local -> scene rotation (identity on highway data)
``index``      [B]               int64    the sample's row in the sample index (``samples`` shards in order)
=============  ================  =======  ===========================================================

Only the features are standardised; positions are raw metres. ``docs/data.md`` says the same with
examples; :func:`feature_table` gives the cached features as a polars table for analysis.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TypedDict

import numpy as np
import polars as pl
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..config import BASELINES, ConfigError
from ..pipeline.features import FEATURE_COLUMNS
from ..pipeline.samples import describe_protocol
from ..pipeline.schema import InputError
from ..pipeline.stages.manifest import read_manifest
from .evaluate import Scores, compare
from .reader import SPLIT_CODES, ShardReader


class Batch(TypedDict):
    """One batch of the contract above, as :class:`Batches` yields it (CPU tensors). ``fut`` and
    ``fut_mask`` are the ground truth: for the loss and scoring only, never a model input
    (:meth:`Folder.score` hands a predictor the batch without them)."""

    hist: torch.Tensor  # [B, A, H, 2] float32
    disp: torch.Tensor  # [B, A, H, 2] float32
    rel: torch.Tensor  # [B, A, H, 2] float32
    feat: torch.Tensor  # [B, A, H, 18] float32, standardised
    mask: torch.Tensor  # [B, A, H] bool
    agent_mask: torch.Tensor  # [B, A] bool
    fut: torch.Tensor  # [B, F, 2] float32: loss only
    fut_mask: torch.Tensor  # [B, F] bool: loss only
    origin: torch.Tensor  # [B, 2] float64
    rotation: torch.Tensor  # [B, 2, 2] float64
    index: torch.Tensor  # [B] int64


# a predictor of Folder.score: a Batch without fut/fut_mask -> [B, K, F, 2], or (that, prob [B, K]); tensors or arrays
TorchPredictor = Callable[[dict], "torch.Tensor | np.ndarray | tuple"]

BUCKET_BATCHES = 32  # bucketing sorts each run of this many steps' samples by agent count


def epoch_order(idx: np.ndarray, n_agents: np.ndarray, batch_size: int, seed: int, epoch: int, world: int = 1,
                bucket: bool = True) -> np.ndarray:
    """The samples ``idx`` of one training epoch in step order, the same on every rank (rank r takes every world-th).

    Shuffled with a generator seeded by (seed, epoch). With ``bucket``, each run of 32 steps
    (``batch_size * world`` samples each) is sorted by agent count (``n_agents``, aligned with
    ``idx``) before the steps are shuffled again, so a batch pads to similar agent counts (the
    model computes on the present agents and their edges only, but the batch's arrays, the
    reader's gather and the Linformer's input are padded to its widest sample). Repeats samples
    at the end so that every rank gets the same whole number of batches.
    """
    rng = np.random.default_rng([seed, epoch])
    perm = rng.permutation(len(idx))
    step = batch_size * world
    n = -(-len(perm) // step) * step
    perm = np.resize(perm, n)
    if bucket:
        group = BUCKET_BATCHES * step
        for g in range(0, n, group):
            part = perm[g : g + group]
            perm[g : g + group] = part[np.argsort(n_agents[part], kind="stable")]
        batches = perm.reshape(-1, step)
        perm = batches[rng.permutation(len(batches))].reshape(-1)
    return idx[perm]


class Folder:
    """A preprocessed folder: its splits and their counts, its protocol, and batches of a split.

    Parameters
    ----------
    out_dir : a folder written by ``mftraj preprocess`` (or ``mftraj make-missing``).
    feature_stats : the standardisation (``mean``, ``std`` per feature); default: the folder's
        training statistics.
    heading_steps : Argoverse: the local frame's heading from step t - N to t; default: the folder's.

    A pickled ``Folder`` (what a spawned ``DataLoader`` worker receives) holds these arguments
    only; the worker memory-maps the folder's arrays itself on first use, so no array is copied.
    """

    def __init__(self, out_dir: Path | str, feature_stats: dict | None = None, heading_steps: int | None = None):
        self.out_dir = Path(out_dir)
        self._args = (feature_stats, heading_steps)
        self._reader: ShardReader | None = None
        self._n_agents: np.ndarray | None = None
        r = self.reader
        self.dataset, self.rate_hz = r.dataset, r.rate_hz
        self.history_steps, self.future_steps = r.protocol.history, r.protocol.future
        self.splits = {s: len(r.indices(s)) for s in SPLIT_CODES}  # samples per split

    @property
    def reader(self) -> ShardReader:
        """The folder's reader, opened (memory-mapped) in this process on first use."""
        if self._reader is None:
            self._reader = ShardReader(self.out_dir, *self._args)
        return self._reader

    def n_agents(self) -> np.ndarray:
        """Agents per sample (the target and its neighbours with rows), by sample index."""
        if self._n_agents is None:
            self._n_agents = self.reader.n_agents()
        return self._n_agents

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_reader": None, "_n_agents": None}

    def batches(self, split: str, batch_size: int = 32, *, shuffle: bool = False, seed: int = 0, epoch: int = 0,
                bucket: bool = False, rank: int = 0, world: int = 1) -> Batches:
        """The batches of ``split`` as an ``IterableDataset`` of tensor dicts (see :class:`Batches`)."""
        return Batches(self, split, batch_size, shuffle=shuffle, seed=seed, epoch=epoch, bucket=bucket,
                       rank=rank, world=world)

    def features(self) -> pl.LazyFrame:
        """:func:`feature_table` of this folder."""
        return feature_table(self.out_dir)

    @property
    def protocol(self):
        """The sample protocol (history and future steps, rate, the scored target; :class:`mftraj.pipeline.samples.Protocol`)."""
        return self.reader.protocol

    def score(self, predictors: dict[str, TorchPredictor], split: str | None = None, *,
              baselines: tuple[str, ...] = BASELINES, knn_modes: int | None = None, probabilities: str = "given",
              progress: bool = True) -> Scores:
        """Score your predictors beside the baselines, as ``mftraj evaluate`` scores a run: the same
        metrics, baselines (fit on the training split) and paired bootstrap, on ``split`` (default:
        test, or val where test has no futures). Nothing is written.

        A predictor takes a :class:`Batch` without ``fut``/``fut_mask`` (tensors, as :meth:`batches`
        yields them, run under ``torch.no_grad()``) and returns ``[B, K, F, 2]`` in the local frame,
        or ``(pred, prob [B, K])``; tensors or arrays. ``knn_modes``: score K nearest futures beside a
        K > 1 model (``mftraj evaluate --run`` does this for the run's K)."""

        wrapped = {name: _from_tensors(fn) for name, fn in predictors.items()}
        split, scores = compare(self.reader, wrapped, split, baselines, knn_modes, progress, probabilities)
        protocol = describe_protocol(self.reader.manifest.preprocess_config.samples, self.dataset, self.rate_hz)
        return Scores(self.dataset, split, self.rate_hz, scores, probabilities, protocol=protocol)


def _numpy(x):
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _from_tensors(fn: TorchPredictor):
    """A torch predictor as :func:`mftraj.model.evaluate.score` calls one: numpy batch in, arrays out."""

    @torch.no_grad()
    def predict(batch: dict):
        got = fn({k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v
                  for k, v in batch.items()})
        return tuple(_numpy(g) for g in got) if isinstance(got, tuple) else _numpy(got)

    return predict


class Batches(IterableDataset[Batch]):
    """Whole batches of one split (dicts of CPU tensors, the module's batch contract), for
    ``DataLoader(dataset, batch_size=None, ...)`` or a plain ``for`` loop.

    ``shuffle`` (training): the epoch's order is :func:`epoch_order` of (``seed``, ``epoch``), with
    ``bucket`` if asked, and rank ``rank`` of ``world`` takes every world-th sample; every batch is
    full (samples repeat at the end). Else: the split in the index's order, the rank's every
    world-th sample, every sample once, the last batch kept (as evaluation reads it).
    :meth:`set_epoch` before iterating gives the next epoch's order (not seen by a DataLoader's
    ``persistent_workers``, which keep the copy they started with).

    Under ``DataLoader(num_workers=N)`` worker w yields the batches w, w + N, ..., which the loader
    returns in their order: the same batches in the same order as ``num_workers=0``. A worker
    gathers on its own thread and sets torch to one thread, so N workers use N cores; a forked
    worker shares the parent's memory maps, a spawned one maps the files itself (never a copy).
    """

    def __init__(self, folder: Folder | Path | str, split: str, batch_size: int = 32, *, shuffle: bool = False,
                 seed: int = 0, epoch: int = 0, bucket: bool = False, rank: int = 0, world: int = 1):
        if split not in SPLIT_CODES:
            raise ConfigError(f"unknown split {split!r}; choose {', '.join(SPLIT_CODES)}")
        if batch_size < 1 or world < 1 or not 0 <= rank < world:
            raise ConfigError(f"batches: need batch_size >= 1 and 0 <= rank < world, got {batch_size}, {rank}, {world}")
        if bucket and not shuffle:
            raise ConfigError("batches: bucket orders a shuffled epoch; pass shuffle=True with it")
        self.folder = folder if isinstance(folder, Folder) else Folder(folder)
        self.split, self.batch_size, self.shuffle, self.seed = split, batch_size, shuffle, seed
        self.epoch, self.bucket, self.rank, self.world = epoch, bucket, rank, world

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def order(self) -> np.ndarray:
        """This rank's samples of the epoch, in step order (batch s: ``order()[s * batch_size :][:batch_size]``)."""
        idx = self.folder.reader.indices(self.split)
        if self.shuffle:
            idx = epoch_order(idx, self.folder.n_agents()[idx], self.batch_size, self.seed, self.epoch, self.world,
                              self.bucket)
        return idx[self.rank :: self.world]

    def __len__(self) -> int:
        n = self.folder.splits[self.split]
        if self.shuffle:  # padded to whole steps of every rank
            return -(-n // (self.batch_size * self.world))
        return -(-len(range(self.rank, n, self.world)) // self.batch_size)

    def __iter__(self):
        info = get_worker_info()
        first, every = (info.id, info.num_workers) if info is not None else (0, 1)
        reader = self.folder.reader
        if info is not None:
            # the workers are the parallelism: numba's pool would put N x its threads on the cores
            # (and, forked after the parent used it, abort), torch's intra-op threads likewise
            reader.serial = True
            torch.set_num_threads(1)
        order = self.order()
        for s in range(first, -(-len(order) // self.batch_size), every):
            yield to_tensors(reader.batch(order[s * self.batch_size : (s + 1) * self.batch_size]))


def to_tensors(batch: dict[str, np.ndarray]) -> Batch:
    """The reader's numpy batch as CPU tensors sharing its memory (dtypes as the batch contract)."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


TRACK_COLUMNS = ("scene", "agent", "frame", "x", "y", "observed", "available")


def feature_table(out_dir: Path | str) -> pl.LazyFrame:
    """The cached behaviour features of every chunk joined to their track rows, for analysis with
    polars (or DuckDB over its ``collect()``), without the reader.

    Columns: ``scene``, ``agent``, ``frame``, ``x``, ``y`` (scene frame, m), ``observed`` (False:
    an imputed row), ``available`` (the first frame at which the row is known) and the 18
    ``FEATURE_COLUMNS``, unstandardised. One row per track row that has features, chunk by chunk.
    A missing-frame set (``mftraj make-missing``) gives its windows' rows (scene ``<scene>@<t>``).
    """
    out_dir = Path(out_dir)
    m = read_manifest(out_dir)
    if not m.chunks:
        raise InputError(f"{out_dir}: the manifest lists no chunks")
    tracks = [c.path(out_dir, "tracks") for c in m.chunks]
    feats = [c.path(out_dir, "features") for c in m.chunks]
    for p in tracks + feats:
        if not p.exists():
            raise InputError(f"{p}: listed in {out_dir / 'manifest.json'} but missing; rerun mftraj preprocess")
    if all(p.suffix == ".parquet" for p in feats):
        keys = ["scene", "agent", "frame"]
        return pl.scan_parquet(tracks).select(TRACK_COLUMNS).join(
            pl.scan_parquet(feats).select(*keys, *FEATURE_COLUMNS), on=keys, how="inner", maintain_order="left")
    # a missing-frame set's features: one float32 array per chunk, row i that of the chunk's tracks row i
    return pl.concat([pl.concat([pl.scan_parquet(t).select(TRACK_COLUMNS), _npy_frame(f)], how="horizontal")
                      for t, f in zip(tracks, feats)])


def _npy_frame(path: Path) -> pl.LazyFrame:
    schema = {c: pl.Float32 for c in FEATURE_COLUMNS}
    return pl.defer(lambda: pl.from_numpy(np.load(path, mmap_mode="r"), schema=schema), schema=schema)

