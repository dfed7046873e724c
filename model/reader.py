"""The batch reader: sample index + track and feature shards -> padded tensors, by index arithmetic only.

On first use the reader flattens a preprocessed folder's ``tracks``, ``features`` and ``samples``
shards, chunk by chunk, into a few ``.npy`` arrays under ``OUT_DIR/reader/<key>/`` (written
atomically, keyed on the manifest's cache keys, so a changed feature option builds a new one).
It then memory-maps them: a batch is gathered with vectorised lookups through a (track, frame)
-> row table (arithmetic for a track with one row per frame of its span, a dense table only for
tracks with holes), never with graph code or a Python loop over samples or agents. A pass over
a split (:meth:`ShardReader.batches`: the baselines' fits, scoring) drops the mapped pages it has
read whenever the process holds ``release_bytes`` (256 MB) more file pages than as it began, and
at its end, so that it holds at most that much of the arrays (and one batch), not the folder's.

A sample sees a row only if ``available <= t`` (the causality rule of the pipeline), and its
future only where the target was really observed. A derived missing-frame set (manifest
``missing.layout == "history"``) holds only its windows' history rows, all available at the
window's t; its targets' futures are indexed from the base set's tracks (``Manifest.base``,
observed rows of the targets only), so the batches equal those of a set that stored them inline.
Its features (version 3) are the set's own per-chunk ``.npy`` arrays, read in place rather than
copied (they are most of its bytes).

Batch (numpy; ``B`` samples, ``A`` agent slots, slot 0 the target; ``H`` history, ``F`` future):
``hist [B, A, H, 2]`` positions relative to the target at t (Argoverse: rotated so the target's
heading points along +x, the heading being the direction from step t - heading_steps to t, by
default t - 1 as HiVT; highway data: not rotated), ``disp [B, A, H, 2]`` per-step
displacements, ``rel [B, A, H, 2]`` position relative to the target at the same step,
``feat [B, A, H, 18]`` standardised behavior features, ``mask [B, A, H]``, ``agent_mask [B, A]``,
``fut [B, F, 2]``, ``fut_mask [B, F]``, ``origin [B, 2]`` and ``rotation [B, 2, 2]`` (scene frame
= ``origin + local @ rotation.T``), ``index [B]``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import mmap
import os
import shutil
from pathlib import Path

import numpy as np
import polars as pl
from numba import njit, prange

from ..config import ConfigError, config_hash
from ..pipeline.schema import InputError
from ..pipeline.features import FEATURE_COLUMNS
from ..pipeline.jit import torch_threads_kept
from ..pipeline.samples import resolve
from ..pipeline.stages import store
from ..pipeline.stages.manifest import ChunkRecord, Manifest, read_manifest

# the arrays' layout; bump when it changes (not when only the way they are written does).
# 4: a track whose rows are contiguous (one per frame of its span) has no cells in ``dense``;
#    neighbour lists in CSR form (``s_nb_ptr``, ``s_nb``); rows, uids and frames as int32 where they fit
READER_VERSION = 4
ARRAYS = ("frame", "xy", "available", "observed", "feat", "t_base", "t_f0", "t_span", "t_dense", "dense",
          "s_uid", "s_t", "s_split", "s_nb_ptr", "s_nb")
# a derived missing-frame set (layout "history") stores only its windows' history rows; the
# targets' futures come from the base set's tracks, indexed the same way under these names
FUTURE_ARRAYS = ("f_xy", "f_observed", "f_base", "f_f0", "f_span", "f_dense_base", "f_dense", "s_fuid")
SPLIT_CODES = {"train": 0, "val": 1, "test": 2}

# numba's OpenMP threading layer (the one it picks where TBB is not installed) kills a forked child
# that runs a parallel kernel after its parent has run one ("fork() called from a process already
# using GNU OpenMP, this is unsafe"): a process forked from this one gathers on its own thread. It
# is told by its pid: a forked child inherits this constant and has another pid (no fork hook, no
# state of the process to change); a spawned one imports the module afresh, and may run threads.
_IMPORTED_IN = os.getpid()


def _file_pages() -> int | None:
    """The file-backed pages this process holds (Linux ``/proc/self/statm``, its third field), or None."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[2])
    except (OSError, IndexError, ValueError):
        return None


def _map(path: Path) -> tuple[np.ndarray, mmap.mmap | None]:
    """A ``.npy`` file as a read-only array over a mapping of it, and the mapping (None for an empty
    array): ``np.load(mmap_mode="r")`` as a plain ndarray (indexing a ``np.memmap`` costs ~8 us a
    call, most of a small batch), with the mapping kept so that :meth:`ShardReader.release` can
    drop its pages from the process."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(f)
        offset = f.tell()
        count = int(np.prod(shape))
        if count == 0 or dtype.itemsize == 0:
            return np.empty(shape, dtype), None
        m = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    a = np.frombuffer(m, dtype, count, offset).reshape(shape, order="F" if fortran else "C")
    return a, m


def _forked() -> bool:
    """Whether this process was forked from the one that imported this module."""
    return os.getpid() != _IMPORTED_IN


def reader_key(manifest: Manifest) -> str:
    """The name of a variant's flattened arrays under ``OUT_DIR/reader/``: its chunks' keys of the stages read."""
    return config_hash("reader", READER_VERSION,
                       [[c.keys[s] for s in ("tracks", "features", "samples")] for c in manifest.chunks])


def history_only(manifest: Manifest) -> bool:
    """True for a derived set whose tracks hold only the windows' history (futures in the base set)."""
    return (manifest.missing or {}).get("layout") == "history"


def features_in_set(manifest: Manifest) -> bool:
    """True for a derived set that stores its features as memory-mappable arrays (version 3), read in place."""
    return history_only(manifest) and all(c.outputs["features"].endswith(".npy") for c in manifest.chunks)


def _index(tr: pl.DataFrame, row0: int, uid0: int, dense0: int):
    """Tracks (scene, agent; rows sorted by frame) of ``tr`` with their uid, and the (track, frame) -> row table.

    A track's row at ``frame`` is ``base + frame - f0`` when its rows are contiguous (one per frame
    of its span: most tracks, and ``dense_base`` is -1), else ``dense[dense_base + frame - f0]``
    (-1 where it has no row): the table holds cells only for tracks with holes.
    """
    tracks = tr.group_by("scene", "agent", maintain_order=True).agg(
        f0=pl.col("frame").min(), f1=pl.col("frame").max(), n=pl.len()
    ).with_row_index("uid", offset=uid0)
    frame = tr["frame"].to_numpy()
    n = tracks["n"].to_numpy()
    base = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
    f0 = tracks["f0"].to_numpy()
    span = tracks["f1"].to_numpy() - f0 + 1
    holes = n != span
    cells = np.where(holes, span, 0)
    dense_base = np.concatenate([[0], np.cumsum(cells)[:-1]]).astype(np.int64)
    dense = np.full(int(cells.sum()), -1, dtype=np.int64)
    owner = np.repeat(np.arange(len(n)), n)
    r = np.flatnonzero(holes[owner])
    dense[dense_base[owner[r]] + frame[r] - f0[owner[r]]] = r + row0
    dense_base = np.where(holes, dense_base + dense0, -1)
    return tracks, base + row0, f0.astype(np.int32), span.astype(np.int32), dense_base, dense


def _futures(base_dir: Path, c: ChunkRecord, sa: pl.DataFrame, row0: int, uid0: int, dense0: int):
    """The observed base rows of the targets of derived samples ``sa``: index arrays and each sample's track uid."""
    path = base_dir / c.base["tracks"]
    if store.output_key(path) != c.base["key"]:
        raise InputError(f"{path}: missing or not the base tracks this missing-frame set was derived from; "
                         "rerun mftraj make-missing")
    base_scene = pl.col("scene").str.replace(r"@\d+$", "")
    targets = sa.select(base_scene, "agent").unique()
    tr = (pl.read_parquet(path, columns=["scene", "agent", "frame", "x", "y", "observed"])
          .filter(pl.col("observed")).join(targets, on=["scene", "agent"], how="semi", maintain_order="left"))
    tracks, base, f0, span, dense_base, dense = _index(tr, row0, uid0, dense0)
    fuid = sa.select(base_scene, "agent").join(tracks.select("scene", "agent", "uid"), on=["scene", "agent"],
                                               how="left", maintain_order="left")
    return tr.height, {"f_xy": tr.select("x", "y").to_numpy().astype(np.float64),
                       "f_observed": np.ones(tr.height, np.bool_), "f_base": base, "f_f0": f0, "f_span": span,
                       "f_dense_base": dense_base, "f_dense": dense,
                       "s_fuid": fuid["uid"].fill_null(-1).to_numpy().astype(np.int64)}


def _build(out_dir: Path, manifest: Manifest, folder: Path) -> None:
    """Flatten the shards into arrays, one chunk at a time (memory: one chunk and the sample arrays)."""
    # a private temporary folder per process: DDP ranks (or two jobs) may build at the same moment
    tmp = folder.with_name(f"{folder.name}{store.TMP_MARK}{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    derived, in_set = history_only(manifest), features_in_set(manifest)
    names = ARRAYS + (FUTURE_ARRAYS if derived else ())
    skip = {"frame", "available", "observed"} if derived else set()  # a derived window's rows are all available at its t
    if in_set:
        skip.add("feat")  # the set's own feature arrays are read in place
    # rows and track uids (< rows) as int32 unless the folder holds 2^31 rows or more
    index = np.int32 if sum(c.rows for c in manifest.chunks) < 2**31 else np.int64
    with contextlib.ExitStack() as files:
        out = {k: files.enter_context(store.NpyStream(tmp / f"{k}.npy")) for k in names if k not in skip}
        out["s_nb_ptr"].write(np.zeros(1, np.int64))
        _fill(out_dir, manifest, out, derived, in_set, index)
    for k in skip:
        np.save(tmp / f"{k}.npy", np.zeros(0))
    try:
        tmp.rename(folder)  # atomic; fails if another process has put its (identical) build there
    except OSError:
        if not (folder / "s_nb.npy").exists():
            raise
        shutil.rmtree(tmp, ignore_errors=True)


def _fill(out_dir: Path, manifest: Manifest, out: dict, derived: bool, in_set: bool, index: type) -> None:
    """Append every chunk's arrays to the writers ``out`` (``index``: the dtype of rows and uids)."""
    row0 = uid0 = dense0 = frow0 = fuid0 = fdense0 = nb0 = 0
    for c in manifest.chunks:
        cols = ["scene", "agent", "frame", "x", "y"] + ([] if derived else ["available", "observed"])
        tr = pl.read_parquet(c.path(out_dir, "tracks"), columns=cols)
        sa = pl.read_parquet(c.path(out_dir, "samples"))
        tracks, base, f0, span, dense_base, dense = _index(tr, row0, uid0, dense0)
        uid_of = tracks.select("scene", "agent", "uid")
        s = sa.join(uid_of, on=["scene", "agent"], how="left", maintain_order="left")
        nb = (sa.select("scene", pl.col("neighbours").alias("agent")).with_row_index("i").explode("agent")
              .drop_nulls("agent").join(uid_of, on=["scene", "agent"], how="left", maintain_order="left")
              # a neighbour may have no rows (every step of a missing-frame window dropped): no slot
              .drop_nulls("uid"))
        # each sample's neighbours with rows, in slot order (CSR: s_nb[s_nb_ptr[i] : s_nb_ptr[i + 1]])
        counts = np.bincount(nb["i"].to_numpy(), minlength=sa.height) if nb.height else np.zeros(sa.height, np.int64)
        part = {"xy": tr.select("x", "y").to_numpy().astype(np.float64), "t_base": base.astype(index), "t_f0": f0,
                "t_span": span, "t_dense": dense_base, "dense": dense.astype(index),
                "s_uid": s["uid"].to_numpy().astype(index), "s_t": sa["frame"].to_numpy().astype(np.int32),
                "s_split": sa["split"].replace_strict(SPLIT_CODES, return_dtype=pl.Int8).to_numpy(),
                "s_nb_ptr": nb0 + np.cumsum(counts), "s_nb": nb["uid"].to_numpy().astype(index)}
        if in_set:
            rows = np.load(c.path(out_dir, "features"), mmap_mode="r").shape[0]
            if rows != tr.height:
                raise InputError(f"{c.path(out_dir, 'features')}: {rows} rows for the {tr.height} of its tracks; "
                                 "rerun mftraj make-missing")
        else:
            part["feat"] = pl.read_parquet(c.path(out_dir, "features"), columns=FEATURE_COLUMNS).to_numpy().astype(np.float32)
        if not derived:
            part |= {"frame": tr["frame"].to_numpy().astype(np.int64),
                     "available": tr["available"].to_numpy().astype(np.int64), "observed": tr["observed"].to_numpy()}
        else:
            n_rows, fut = _futures(out_dir / manifest.base["folder"], c, sa, frow0, fuid0, fdense0)
            part |= fut
            frow0, fuid0, fdense0 = frow0 + n_rows, fuid0 + len(fut["f_f0"]), fdense0 + fut["f_dense"].size
        for k, v in part.items():
            out[k].write(v)
        row0 += tr.height
        uid0 += tracks.height
        dense0 += dense.size
        nb0 += nb.height


@njit(cache=True)
def _row(uid, frame, t_base, t_f0, t_span, t_dense, dense):
    if uid < 0:
        return -1
    off = frame - t_f0[uid]
    if off < 0 or off >= t_span[uid]:
        return -1
    d = t_dense[uid]
    return t_base[uid] + off if d < 0 else dense[d + off]


@njit(cache=True)
def _gather_one(b, agents, fuid, t, arrays, future, causal, rotate, heading, H, F, feats, lo, hi, mean, std,
                hist, disp, rel, feat, rows, mask, fut, fut_mask, origin, rotation):
    """Fill sample ``b`` of one batch in place, writing only its own slices (see :func:`_gather`)."""
    xy, available, t_base, t_f0, t_span, t_dense, dense = arrays
    f_xy, f_observed, f_base, f_f0, f_span, f_dense_base, f_dense = future
    A = agents.shape[1]
    tb = t[b]
    r0 = _row(agents[b, 0], tb, t_base, t_f0, t_span, t_dense, dense)  # the target at t: always a row
    ox, oy = xy[r0, 0], xy[r0, 1]
    c, s = 1.0, 0.0
    if rotate:
        # heading from `heading` steps back (the nearest visible step when that one is not)
        r1 = -1
        for k in range(heading, 0, -1):
            r1 = _row(agents[b, 0], tb - k, t_base, t_f0, t_span, t_dense, dense)
            if r1 >= 0 and (not causal or available[r1] <= tb):
                break
        if r1 >= 0 and (not causal or available[r1] <= tb):
            dx, dy = ox - xy[r1, 0], oy - xy[r1, 1]
            n = np.sqrt(dx * dx + dy * dy)
            if n > 1e-3:
                c, s = dx / n, dy / n
    origin[b, 0], origin[b, 1] = ox, oy
    rotation[b, 0, 0], rotation[b, 0, 1], rotation[b, 1, 0], rotation[b, 1, 1] = c, -s, s, c
    for ai in range(A):
        for h in range(H):
            r = _row(agents[b, ai], tb - H + 1 + h, t_base, t_f0, t_span, t_dense, dense)
            if r < 0 or (causal and available[r] > tb):
                continue
            mask[b, ai, h] = True
            px, py = xy[r, 0] - ox, xy[r, 1] - oy
            hist[b, ai, h, 0] = px * c + py * s  # (p - o) @ [[c, -s], [s, c]]
            hist[b, ai, h, 1] = -px * s + py * c
            rows[b, ai, h] = r
            if r >= lo and r < hi:
                for k in range(feats.shape[1]):
                    feat[b, ai, h, k] = (feats[r - lo, k] - mean[k]) / std[k]
            if h > 0 and mask[b, ai, h - 1]:
                disp[b, ai, h, 0] = hist[b, ai, h, 0] - hist[b, ai, h - 1, 0]
                disp[b, ai, h, 1] = hist[b, ai, h, 1] - hist[b, ai, h - 1, 1]
    for ai in range(A):
        for h in range(H):
            if mask[b, ai, h] and mask[b, 0, h]:
                rel[b, ai, h, 0] = hist[b, ai, h, 0] - hist[b, 0, h, 0]
                rel[b, ai, h, 1] = hist[b, ai, h, 1] - hist[b, 0, h, 1]
    for f in range(F):
        r = _row(fuid[b], tb + 1 + f, f_base, f_f0, f_span, f_dense_base, f_dense)
        if r >= 0 and f_observed[r]:
            fut_mask[b, f] = True
            px, py = f_xy[r, 0] - ox, f_xy[r, 1] - oy
            fut[b, f, 0] = px * c + py * s
            fut[b, f, 1] = -px * s + py * c


@njit(cache=True, parallel=True)
def _gather(serial, agents, fuid, t, arrays, future, causal, rotate, heading, H, F, feats, lo, hi, mean, std,
            hist, disp, rel, feat, rows, mask, fut, fut_mask, origin, rotation):
    """Fill one batch in place, the samples on numba's threads unless ``serial`` (any thread count gives the
    same batch; ``serial`` starts no thread: see :attr:`ShardReader.serial`).

    ``rows`` gets the row each history step reads (-1: none); its standardised features are
    filled here where the row lies in ``feats`` (the rows ``lo .. hi - 1``: all of them, unless a
    derived set keeps its features in per-chunk arrays, see :func:`_standardise`).

    ``future`` indexes the rows the targets' futures are read from (track ``fuid[b]``): the same
    arrays as the history for a preprocessed folder, the base set's for a derived one, where
    ``causal`` is False because every window row is available at the window's t.
    """
    if serial:
        for b in range(agents.shape[0]):
            _gather_one(b, agents, fuid, t, arrays, future, causal, rotate, heading, H, F, feats, lo, hi, mean, std,
                        hist, disp, rel, feat, rows, mask, fut, fut_mask, origin, rotation)
    else:
        for b in prange(agents.shape[0]):
            _gather_one(b, agents, fuid, t, arrays, future, causal, rotate, heading, H, F, feats, lo, hi, mean, std,
                        hist, disp, rel, feat, rows, mask, fut, fut_mask, origin, rotation)


@njit(cache=True)
def _agents(idx, s_uid, nb_ptr, nb):
    """[B, A] track uids of samples ``idx``: the target, then its neighbours in slot order (-1: empty slot)."""
    width = 1
    for b in range(len(idx)):
        width = max(width, 1 + nb_ptr[idx[b] + 1] - nb_ptr[idx[b]])
    agents = np.full((len(idx), width), -1, np.int64)
    for b in range(len(idx)):
        i = idx[b]
        agents[b, 0] = s_uid[i]
        for k in range(nb_ptr[i + 1] - nb_ptr[i]):
            agents[b, 1 + k] = nb[nb_ptr[i] + k]
    return agents


@njit(cache=True)
def _standardise_row(i, rows, lo, hi, feats, mean, std, out):
    r = rows[i]
    if r >= lo and r < hi:
        for k in range(feats.shape[1]):
            out[i, k] = (feats[r - lo, k] - mean[k]) / std[k]


@njit(cache=True, parallel=True)
def _standardise(serial, rows, lo, hi, feats, mean, std, out):
    """``out[i] = (feats[rows[i] - lo] - mean) / std`` where ``lo <= rows[i] < hi``: a batch's standardised features
    from one array of them (holding the rows from ``lo`` on); on numba's threads unless ``serial``."""
    if serial:
        for i in range(len(rows)):
            _standardise_row(i, rows, lo, hi, feats, mean, std, out)
    else:
        for i in prange(len(rows)):
            _standardise_row(i, rows, lo, hi, feats, mean, std, out)


class ShardReader:
    """Memory-mapped access to one preprocessed folder's samples, with vectorised batch gathering.

    Parameters
    ----------
    out_dir : a folder written by ``mftraj preprocess`` (its ``manifest.json`` must be complete).
    feature_stats : the standardisation (``mean``, ``std`` per feature column); default: the
        folder's own training statistics (``mftraj predict`` passes the checkpoint's).
    heading_steps : Argoverse: the target frame's heading from step t - N to t; default: the
        folder's samples option.
    manifest : which of the folder's data variants to read (``pipeline/stages/manifest.py``,
        ``read_variant``); default: the current one, ``manifest.json``. A run's variant is read
        through :func:`mftraj.model.pairing.open_run`.

    A batch is gathered on numba's threads unless ``serial`` is set (a ``DataLoader`` worker of
    :mod:`mftraj.model.data` sets it: its parallelism is the workers) or the process was forked
    from the one that opened the module; either way the batch is the same.
    """

    serial = False
    # the pages of the mapped arrays a pass over a split may hold before it drops them (batches):
    # dropped pages are read again at a minor fault each, so a pass over a small folder drops them
    # only at its end
    release_bytes = 256 << 20

    def __init__(self, out_dir: Path, feature_stats: dict | None = None, heading_steps: int | None = None,
                 manifest: Manifest | None = None):
        self.out_dir = Path(out_dir)
        m = manifest or read_manifest(self.out_dir)
        if not m.chunks:
            raise InputError(f"{self.out_dir}: the manifest lists no chunks")
        self.manifest = m
        self.dataset = m.dataset
        self.rate_hz = m.rate_hz
        samples = m.preprocess_config.samples
        if heading_steps is not None:
            samples = dataclasses.replace(samples, heading_steps=heading_steps)
        self.protocol = resolve(samples, self.dataset, self.rate_hz)
        self.rotate = self.protocol.per_scenario  # Argoverse is rotated into the target's heading
        for c in m.chunks:
            for st in ("tracks", "features", "samples"):
                if store.output_key(c.path(self.out_dir, st)) != c.keys[st]:
                    raise InputError(f"{c.path(self.out_dir, st)}: missing or not the one the manifest "
                                     f"lists; rerun mftraj preprocess (mftraj verify {self.out_dir} tells more)")
        folder = self.out_dir / "reader" / reader_key(m)
        if not (folder / "s_nb.npy").exists():
            _build(self.out_dir, m, folder)
        self.derived = history_only(m)
        maps = {k: _map(folder / f"{k}.npy") for k in ARRAYS + (FUTURE_ARRAYS if self.derived else ())}
        a = {k: arr for k, (arr, _) in maps.items()}
        self.a = a
        self._arrays = tuple(a[k] for k in ("xy", "available", "t_base", "t_f0", "t_span", "t_dense", "dense"))
        # the features: one array in the reader's folder, or (a version-3 derived set) the set's own
        # per-chunk arrays, chunk i holding the rows from row0[i] on
        if features_in_set(m):
            feats = [_map(c.path(self.out_dir, "features")) for c in m.chunks]
            self._feats = [f for f, _ in feats]
        else:
            feats, self._feats = [], [a["feat"]]
        self._maps = [mm for _, mm in list(maps.values()) + feats if mm is not None]
        self._row0 = np.cumsum([0] + [len(f) for f in self._feats[:-1]])
        if sum(len(f) for f in self._feats) != len(a["xy"]):
            raise InputError(f"{self.out_dir}: the feature arrays do not match the tracks; rerun mftraj make-missing")
        fut = FUTURE_ARRAYS[:-1] if self.derived else ("xy", "observed", "t_base", "t_f0", "t_span", "t_dense", "dense")
        self._future = tuple(a[k] for k in fut)
        self._fuid = a["s_fuid"] if self.derived else a["s_uid"]
        stats = feature_stats or m.feature_stats
        self.mean = np.asarray(stats["mean"], dtype=np.float32)
        self.std = np.asarray(stats["std"], dtype=np.float32)
        self.n_samples = len(a["s_uid"])

    def n_agents(self) -> np.ndarray:
        """Agents per sample (the target and its neighbours with rows): the width of its batch row."""
        return 1 + np.diff(np.asarray(self.a["s_nb_ptr"]))

    def indices(self, split: str) -> np.ndarray:
        """Sample indices of a split, in the index's deterministic order (scene, target, t)."""
        if split not in SPLIT_CODES:
            raise ConfigError(f"unknown split {split!r}; choose train, val or test")
        return np.flatnonzero(np.asarray(self.a["s_split"]) == SPLIT_CODES[split])

    def origins(self, idx: np.ndarray) -> np.ndarray:
        """[len(idx), 2] each sample's target position at t in the scene frame (its batch's ``origin``),
        by index arithmetic alone: no batch is gathered."""
        a = self.a
        idx = np.asarray(idx, dtype=np.int64)
        uid = np.asarray(a["s_uid"])[idx].astype(np.int64)
        off = np.asarray(a["s_t"])[idx].astype(np.int64) - np.asarray(a["t_f0"])[uid]
        d = np.asarray(a["t_dense"])[uid]
        row = np.asarray(a["t_base"])[uid] + off
        holes = d >= 0
        row[holes] = np.asarray(a["dense"])[d[holes] + off[holes]]
        xy = np.asarray(a["xy"])[row].astype(np.float64)
        self.release()  # a page per sample, otherwise held: a full split's worth
        return xy

    def batch(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """The padded arrays of samples ``idx`` (see the module docstring for the layout)."""
        a, H, F = self.a, self.protocol.history, self.protocol.future
        idx = np.asarray(idx, dtype=np.int64)
        agents = _agents(idx, a["s_uid"], a["s_nb_ptr"], a["s_nb"])  # [B, A]
        B, A = agents.shape
        out = {
            "hist": np.zeros((B, A, H, 2), np.float32), "disp": np.zeros((B, A, H, 2), np.float32),
            "rel": np.zeros((B, A, H, 2), np.float32), "feat": np.zeros((B, A, H, len(self.mean)), np.float32),
            "mask": np.zeros((B, A, H), np.bool_), "fut": np.zeros((B, F, 2), np.float32),
            "fut_mask": np.zeros((B, F), np.bool_), "origin": np.zeros((B, 2)), "rotation": np.zeros((B, 2, 2)),
        }
        rows = np.full((B, A, H), -1, np.int64)
        f0 = self._feats[0]
        with torch_threads_kept():  # the first call launches numba's threads
            _gather(self.serial or _forked(), agents, np.ascontiguousarray(self._fuid[idx]), a["s_t"][idx], self._arrays,
                    self._future, not self.derived, self.rotate, self.protocol.heading_steps, H, F, f0, 0, len(f0),
                    self.mean, self.std, out["hist"], out["disp"], out["rel"], out["feat"], rows, out["mask"], out["fut"],
                    out["fut_mask"], out["origin"], out["rotation"])
        if len(self._feats) > 1:  # a derived set's other chunks
            self._features(rows.reshape(-1), out["feat"].reshape(-1, len(self.mean)))
        out["agent_mask"] = agents >= 0
        out["index"] = idx
        return out

    def _features(self, rows: np.ndarray, out: np.ndarray) -> None:
        """Standardised features of the steps whose rows (``rows``, -1: none) lie in chunks 1.. of a derived set."""
        touched = np.unique(np.searchsorted(self._row0, rows[rows >= 0], side="right") - 1)
        for i in touched[touched > 0]:  # chunk 0's were filled by _gather
            lo = int(self._row0[i])
            with torch_threads_kept():
                _standardise(self.serial or _forked(), rows, lo, lo + len(self._feats[i]), self._feats[i], self.mean,
                             self.std, out)

    def batches(self, idx: np.ndarray, batch_size: int, shuffle: bool = False, seed: int = 0):
        """Yield batches over ``idx``; in order unless ``shuffle`` (seeded); the last batch is kept.
        The mapped pages read are dropped from the process (:meth:`release`) whenever the process holds
        more than :attr:`release_bytes` of file pages beyond what it held as the pass began (after each
        batch where that cannot be read), and at the end: a pass over a split holds at most that much of
        the arrays' pages and one batch's, not the folder's."""
        idx = np.asarray(idx)
        if shuffle:
            idx = idx[np.random.default_rng(seed).permutation(len(idx))]
        base = _file_pages()
        for i in range(0, len(idx), batch_size):
            yield self.batch(idx[i : i + batch_size])
            now = _file_pages()
            if now is None or base is None or (now - base) * mmap.PAGESIZE > self.release_bytes:
                self.release()
        self.release()

    def release(self) -> None:
        """Drop the pages of the mapped arrays from this process (``MADV_DONTNEED``; a no-op where the
        platform has no such advice). Every page a batch reads stays mapped, and counts in the process's
        resident memory, until then: a pass over the training split of a full Argoverse 2 folder would
        otherwise hold most of its gigabytes. The file's pages stay in the page cache, so reading them
        again costs a minor fault, not a disk read."""
        if hasattr(mmap, "MADV_DONTNEED"):
            for m in self._maps:
                m.madvise(mmap.MADV_DONTNEED)


    def target_tracks(self, idx: np.ndarray | None = None) -> pl.DataFrame:
        """The one (scene, agent) -> source id lookup: per sample of ``idx`` (default every sample), in
        index order, ``i`` (its index), ``scene``, ``agent`` (the target), ``frame`` (t), the target's
        ``source_id`` (the dataset's own id) and the first and last frame of its track, ``f0`` / ``f1``.

        Read one chunk at a time, and of each chunk's tracks only these four columns of its samples'
        targets: memory is one chunk's share plus one row per sample, never a folder's tracks (a full
        Argoverse 2 folder holds hundreds of millions of track rows)."""
        want = None if idx is None else np.unique(np.asarray(idx, dtype=np.int64))
        parts, row0 = [], 0
        for c in self.manifest.chunks:
            s = pl.read_parquet(c.path(self.out_dir, "samples"), columns=["scene", "agent", "frame"])
            s = s.with_row_index("i", offset=row0).with_columns(pl.col("i").cast(pl.Int64))
            row0 += s.height
            if want is not None:
                s = s.filter(pl.col("i").is_in(want[(want >= row0 - s.height) & (want < row0)].tolist()))
            if s.height == 0:
                continue
            keys = s.select("scene", "agent").unique()
            tracks = (pl.scan_parquet(c.path(self.out_dir, "tracks")).select("scene", "agent", "source_id", "frame")
                      .join(keys.lazy(), on=["scene", "agent"], how="semi")
                      .group_by("scene", "agent").agg(pl.col("source_id").first(), f0=pl.col("frame").min(),
                                                      f1=pl.col("frame").max()).collect())
            parts.append(s.join(tracks, on=["scene", "agent"], how="left", maintain_order="left"))
        if not parts:
            return pl.DataFrame(schema={"i": pl.Int64, "scene": pl.String, "agent": pl.Int64, "frame": pl.Int64,
                                        "source_id": pl.String, "f0": pl.Int64, "f1": pl.Int64})
        return pl.concat(parts)

    def chunk_tables(self, stage: str, columns: list[str] | None = None) -> pl.DataFrame:
        """One stage's files of every chunk as one table, in the index's order (``samples``: row i = sample i)."""
        return pl.concat([pl.read_parquet(c.path(self.out_dir, stage), columns=columns) for c in self.manifest.chunks])


def describe(out_dir: Path) -> dict:
    """Counts of samples per split (for messages and ``mftraj info``)."""
    return read_manifest(Path(out_dir)).split_counts()
