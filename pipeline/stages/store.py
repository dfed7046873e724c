"""The output folder on disk: atomic writes, cache keys in Parquet metadata, raw-file fingerprints.

Every file a stage writes appears atomically (written to a temporary name in the same folder,
then ``os.replace``d), so a killed job never leaves a file that a later run would trust. Stage
outputs are content-addressed: their name carries the cache key of everything they depend on
(``tracks/part-00003-<key>.parquet``), and the key is repeated in the file's metadata. A run
reuses a file only when its key matches; files that no manifest references any more are removed
once a complete run has written its manifest. Arrays read by memory-mapping (the features of a
derived missing-frame set) are ``.npy`` files whose name ends with their whole key
(``part-00003-<key>.npy``): the format has no room for metadata, and the atomic rename makes the
name as trustworthy as a key inside the file.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import polars as pl

KEY_FIELD = "mftraj.key"
META_FIELD = "mftraj.meta"
TMP_MARK = ".tmp-"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj: dict) -> None:
    """Write ``obj`` as indented, key-sorted JSON, atomically."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def write_parquet(df: pl.DataFrame, path: Path, key: str, meta: dict | None = None) -> None:
    """Write ``df`` to ``path`` atomically with the cache ``key`` (and ``meta``) in its metadata."""
    kv = {KEY_FIELD: key}
    if meta:
        kv[META_FIELD] = json.dumps(meta, sort_keys=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}")
    # zstd level 1 (Arrow's default, as ParquetStream writes): polars' default level 3 took a third
    # more CPU for files 0.4-0.9 % smaller (features) and 1-3 % smaller (tracks), measured on
    # Argoverse 1 and 2 chunks; writing was an eighth of an Argoverse 2 preprocess.
    df.write_parquet(tmp, compression="zstd", compression_level=1, metadata=kv)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def parquet_chunks(path: Path, columns: list[str], rows: int):
    """The ``columns`` of a Parquet file as polars frames of at most ``rows`` rows, in the file's order:
    the reading side of :class:`ParquetStream`, for files larger than memory should hold at once."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    # one iterator per row group: a single iterator over the whole file keeps memory it no longer
    # needs, ~1.3 MB a row group (0.19 GB over the 79 groups of a 7.2M-row predictions file)
    with pq.ParquetFile(path) as f:
        for group in range(f.metadata.num_row_groups):
            for batch in f.iter_batches(batch_size=rows, row_groups=[group], columns=columns):
                yield pl.from_arrow(pa.Table.from_batches([batch]))


class ParquetStream:
    """A Parquet file written block by block that appears under its name only when closed.

    For outputs larger than memory should hold at once (the derived missing-frame sets of
    highway recordings). Every block is cast to the first block's schema. Use as a context
    manager: an exception leaves only a temporary file, which :func:`remove_temporaries` deletes.
    """

    def __init__(self, path: Path, key: str, meta: dict | None = None):
        self.path = Path(path)
        self.kv = {KEY_FIELD: key, **({META_FIELD: json.dumps(meta, sort_keys=True)} if meta else {})}
        self.tmp = self.path.with_name(f"{self.path.name}{TMP_MARK}{os.getpid()}")
        self.writer = None
        self.rows = 0

    def write(self, df: pl.DataFrame) -> None:
        import pyarrow.parquet as pq

        table = df.to_arrow()
        if self.writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.tmp, table.schema.with_metadata(self.kv), compression="zstd")
        self.writer.write_table(table.cast(self.writer.schema))
        self.rows += df.height

    def __enter__(self) -> ParquetStream:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.writer is not None:
            self.writer.close()
        if exc_type is None:
            if self.writer is None:
                raise ValueError(f"{self.path}: nothing was written")
            with open(self.tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(self.tmp, self.path)


class NpyStream:
    """One ``.npy`` file written block by block (rows appended), which appears under its name only when closed.

    The header is given a fixed 128 bytes (the format pads it with spaces to a multiple of 64), so
    the final shape is written over the placeholder without moving the data: the writer never holds
    more than one block of an array that may be several GB. Use as a context manager, as
    :class:`ParquetStream`; an empty stream writes an empty ``float64`` array.
    """

    HEADER = 128

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(f"{self.path.name}{TMP_MARK}{os.getpid()}")
        self.f = open(self.tmp, "wb")  # noqa: SIM115 (a file written across calls; __exit__ closes it)
        self.dtype, self.tail, self.rows = None, (), 0
        self.f.write(b"\0" * self.HEADER)

    def write(self, a: np.ndarray) -> None:
        if self.dtype is None:
            self.dtype, self.tail = a.dtype, a.shape[1:]
        self.f.write(np.ascontiguousarray(a, dtype=self.dtype).tobytes())
        self.rows += len(a)

    def __enter__(self) -> NpyStream:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            dtype = self.dtype if self.dtype is not None else np.dtype(np.float64)
            d = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": (self.rows, *self.tail)}
            header = repr(d).encode("latin1")
            self.f.seek(0)
            self.f.write(b"\x93NUMPY\x01\x00" + (self.HEADER - 10).to_bytes(2, "little")
                         + header.ljust(self.HEADER - 11) + b"\n")
            self.f.flush()
            os.fsync(self.f.fileno())
        self.f.close()
        if exc_type is None:
            os.replace(self.tmp, self.path)


def npy_path(folder: Path, name: str, key: str) -> Path:
    """Where a memory-mappable stage output of chunk ``name`` with cache ``key`` lives."""
    return Path(folder) / f"{name}-{key}.npy"


def atomic_savefig(fig, path: Path) -> Path:
    """Save a matplotlib figure to ``path`` (PNG) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}.png")
    fig.savefig(tmp)
    os.replace(tmp, path)
    return path


def parquet_metadata(path: Path) -> dict[str, str]:
    """A Parquet file's key-value metadata; empty if the file is absent or unreadable."""
    try:
        return pl.read_parquet_metadata(path)
    except (OSError, pl.exceptions.PolarsError):
        return {}


def output_key(path: Path) -> str | None:
    """The cache key of a stage output, or None if absent or unreadable.

    Parquet: the key stored in its metadata. ``.npy``: the key its name ends with (see
    :func:`npy_path`), if the file holds a readable array header.
    """
    path = Path(path)
    if path.suffix == ".npy":
        try:
            with open(path, "rb") as f:
                np.lib.format.read_magic(f)
                np.lib.format.read_array_header_1_0(f)
        except (OSError, ValueError):
            return None
        return path.stem.rsplit("-", 1)[-1]
    return parquet_metadata(path).get(KEY_FIELD)


def parquet_meta(path: Path) -> dict:
    """The stage statistics a file was written with (see :func:`write_parquet`)."""
    return json.loads(parquet_metadata(path).get(META_FIELD, "{}"))


def is_current(path: Path, key: str) -> bool:
    """True if ``path`` exists and was written with ``key`` (a file a run may reuse)."""
    return path.exists() and output_key(path) == key


def remove_temporaries(folder: Path, prefix: str = "") -> None:
    """Delete temporary files left by killed writers (of the files whose names start with ``prefix``)."""
    if folder.exists():
        for p in folder.rglob(f"{prefix}*{TMP_MARK}*"):
            p.unlink(missing_ok=True)


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def fingerprint_files(raw_dir: Path, rel_paths: list[str], cache_path: Path | None) -> dict[str, dict]:
    """Size and SHA-256 of each raw file, reusing earlier hashes when size and mtime are unchanged.

    The stat cache (``cache_path``) only avoids re-reading unchanged files; a changed size or
    modification time always re-hashes, so an edited raw file is never mistaken for the old one.
    """
    cache: dict = {}
    if cache_path is not None and cache_path.exists():
        try:
            cache = json.loads(cache_path.read_text())
        except ValueError:
            cache = {}
    out, fresh = {}, {}
    for rel in rel_paths:
        st = (raw_dir / rel).stat()
        stamp = [st.st_size, st.st_mtime_ns]
        hit = cache.get(rel)
        digest = hit["sha256"] if hit and hit.get("stamp") == stamp else sha256_file(raw_dir / rel)
        out[rel] = {"size": st.st_size, "sha256": digest}
        fresh[rel] = {"stamp": stamp, "sha256": digest}
    if cache_path is not None and fresh != {k: cache.get(k) for k in fresh}:
        atomic_write_json(cache_path, {**cache, **fresh})
    return out
