"""Stage versions guard the caches: changed output bytes without a version bump fail here.

A cache key holds a stage's options, its inputs' keys and a hand-bumped version, nothing else about
the code (a release must not throw away a user's cache for nothing). So the version has to be
bumped whenever a stage's output changes, and this test checks that it was: it computes every
stage's output on tiny generated inputs (``mftraj synth``, fixed seeds) of every dataset and
compares the SHA-256 of each output's content with ``tests/data/stage_hashes.json``, keyed by the
versions of the stage and of every stage upstream of it.

What is hashed is the content: each column's name, dtype, nulls and values, and the stage
statistics stored in the file's metadata (the cache key itself, which holds the versions, is left
out); not Parquet's page layout or writer version. A failure names the stage, what to bump and
how to record the new version's hash (``MFTRAJ_RECORD_STAGE_HASHES=1``, which only ever adds
entries for versions the table lacks: an entry once recorded is never overwritten, so the only way
past a changed output is a new version).

Merging shards is guarded too: the stage versions are part of the plan, and shards written with
other stage versions refuse to merge, with one line.
"""

import dataclasses
import hashlib
import json
import os
import platform
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mftraj import __version__
from mftraj.config import MissingConfig, PreprocessConfig, SamplesConfig
from mftraj.model import reader as reader_module
from mftraj.model.reader import ShardReader
from mftraj.pipeline.schema import InputError
from mftraj.pipeline.stages import make_missing, manifest, preprocess, store
from mftraj.pipeline.stages.make_missing import run_make_missing
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, SynthConfig, run_synth
from mftraj.pipeline.synth.argoverse2 import write_argoverse2

TABLE = Path(__file__).parent / "data" / "stage_hashes.json"
RECORD = "MFTRAJ_RECORD_STAGE_HASHES"
PLATFORM = f"{platform.system()}-{platform.machine()}"  # bytes are checked per platform (LAPACK, SIMD paths)

# where each version is bumped, for the failure message
WHERE = {"parse": "STAGE_VERSION['parse'] in pipeline/stages/preprocess.py",
         "tracks": "STAGE_VERSION['tracks'] in pipeline/stages/preprocess.py",
         "features": "FEATURES_VERSION in pipeline/features.py",
         "samples": "STAGE_VERSION['samples'] in pipeline/stages/preprocess.py",
         "missing": "MISSING_VERSION in pipeline/stages/make_missing.py",
         "reader": "READER_VERSION in model/reader.py"}
ORDER = ("parse", "tracks", "features", "samples")


def versions() -> dict[str, int]:
    """Every stage's version as the code has it now."""
    return {**{st: preprocess.STAGE_VERSION[st] for st in ORDER}, "missing": make_missing.MISSING_VERSION,
            "reader": reader_module.READER_VERSION}


def version_key(stage: str) -> str:
    """The versions an output of ``stage`` depends on: its own and every upstream stage's."""
    v = versions()
    upstream = {"missing": ORDER, "reader": ORDER}.get(stage, ORDER[: ORDER.index(stage) + 1] if stage in ORDER else ())
    return ",".join(f"{st}={v[st]}" for st in (*upstream, *((stage,) if stage not in ORDER else ())))


def table_digest(df: pl.DataFrame, meta: dict | None = None) -> str:
    """SHA-256 of a table's content: names, dtypes, null masks and values, column by column, and
    ``meta`` (the stage statistics a file carries) as sorted JSON. Independent of the file format's
    encoding (compression, page sizes, writer version)."""
    h = hashlib.sha256()
    for s in df.get_columns():
        h.update(f"{s.name}\0{s.dtype}\0".encode())
        h.update(np.packbits(s.is_null().to_numpy()).tobytes())
        if s.dtype.is_numeric() or s.dtype == pl.Boolean:
            h.update(np.ascontiguousarray(s.fill_null(0).to_numpy()).tobytes())
        else:  # strings, lists: exact through JSON (floats are written round-trip)
            h.update(json.dumps(s.to_list()).encode())
    h.update(json.dumps(meta or {}, sort_keys=True).encode())
    return h.hexdigest()


def array_digest(a: np.ndarray) -> str:
    return hashlib.sha256(f"{a.dtype.str}{a.shape}".encode() + np.ascontiguousarray(a).tobytes()).hexdigest()


def file_digest(path: Path) -> str:
    if path.suffix == ".npy":
        return array_digest(np.load(path))
    meta = store.parquet_meta(path)
    return table_digest(pl.read_parquet(path), meta)


def folder_digest(files: list[Path]) -> str:
    """One digest over several outputs of a stage (a folder's chunks, or the reader's arrays)."""
    return hashlib.sha256("".join(f"{p.name.split('-')[0]}:{file_digest(p)}\n" for p in files).encode()).hexdigest()


def _ngsim(raw: Path) -> None:
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], duration_s=12.0, warmup_s=20.0, seed=1))


def _highd(raw: Path) -> None:
    run_synth("highd", raw, SynthConfig(duration_s=8.0, warmup_s=20.0, seed=1))


def _argoverse1(raw: Path) -> None:
    run_synth("argoverse1", raw, dataclasses.replace(PRESETS["small"], n_scenarios=4, seed=1))


def _argoverse2(raw: Path) -> None:
    write_argoverse2(raw, 4, seed=1)


INPUTS = {"ngsim": (_ngsim, PreprocessConfig(samples=SamplesConfig(stride=5))),
          "highd": (_highd, PreprocessConfig(samples=SamplesConfig(stride=5))),
          "argoverse1": (_argoverse1, PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(2, 1)))),
          "argoverse2": (_argoverse2, PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(2, 1))))}


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> dict[str, dict[str, str]]:
    """dataset -> stage -> digest of its outputs on the dataset's tiny input."""
    got: dict[str, dict[str, str]] = {}
    for dataset, (write, cfg) in INPUTS.items():
        raw, out = tmp_path_factory.mktemp(f"{dataset}-raw"), tmp_path_factory.mktemp(f"{dataset}-out")
        write(raw)
        res = run_preprocess(dataset, raw, out, cfg, workers=1, progress=False)
        assert all(sum(c.samples.values()) > 0 for c in res.chunks), f"{dataset}: the tiny input has no samples"
        got[dataset] = {st: folder_digest([c.path(out, st) for c in res.chunks]) for st in ORDER}
        if dataset == "ngsim":  # the derived stages, on one dataset: they read only the stages above
            miss = run_make_missing(out, MissingConfig(drop=3, splits=("train", "val", "test")), progress=False)
            got[dataset]["missing"] = folder_digest([c.path(miss.folder, st) for c in miss.manifest.chunks
                                                     for st in make_missing.STAGES])
            ShardReader(out)
            (folder,) = (out / "reader").iterdir()
            got[dataset]["reader"] = folder_digest(sorted(folder.glob("*.npy")))
    return got


def test_stage_outputs_match_their_versions(outputs):
    table = json.loads(TABLE.read_text()) if TABLE.exists() else {}
    mine = table.setdefault(PLATFORM, {})
    problems, added = [], []
    for dataset, stages in outputs.items():
        for stage, digest in stages.items():
            key = version_key(stage)
            recorded = mine.setdefault(dataset, {}).setdefault(stage, {})
            if key not in recorded:
                if os.environ.get(RECORD) == "1":
                    recorded[key] = digest
                    added.append(f"{dataset} {stage} {key}")
                else:
                    problems.append(f"{stage} of {dataset}: no hash recorded for versions {key} on {PLATFORM}; "
                                    f"record it with {RECORD}=1 python -m pytest tests/test_stage_versions.py -n 0")
            elif recorded[key] != digest:
                problems.append(
                    f"{stage} of {dataset}: the output changed (sha256 {digest[:16]}..., recorded for {key}: "
                    f"{recorded[key][:16]}...) but its version did not. If the change is intended, bump "
                    f"{WHERE[stage]} (users' caches then recompute this stage and the ones after it) and record "
                    f"the new version's hash with {RECORD}=1 python -m pytest tests/test_stage_versions.py -n 0; "
                    "if it is not, this is a regression")
    if added:
        TABLE.parent.mkdir(exist_ok=True)
        store.atomic_write_json(TABLE, table)
    assert not problems, ("stage outputs differ from tests/data/stage_hashes.json; for each dataset the first stage "
                          "listed is where the change starts (the stages after it read its output):\n"
                          + "\n".join(problems))


def test_the_digest_sees_values_not_encoding(tmp_path):
    """Equal content in another encoding hashes the same; one changed value, dtype or null does not."""
    df = pl.DataFrame({"a": [1.5, None, 3.0], "b": ["x", "y", None], "c": [[1.0, 2.0], [], [3.0]]})
    d = table_digest(df)
    df.write_parquet(tmp_path / "a.parquet", compression="zstd")
    df.write_parquet(tmp_path / "b.parquet", compression="uncompressed", row_group_size=1)
    assert table_digest(pl.read_parquet(tmp_path / "a.parquet")) == table_digest(pl.read_parquet(tmp_path / "b.parquet")) == d
    assert table_digest(df.with_columns(pl.col("a").fill_null(0.0))) != d  # a null is not a zero
    assert table_digest(df.with_columns(pl.col("a").cast(pl.Float32))) != d
    assert table_digest(df.with_columns(pl.col("b").str.replace("y", "z"))) != d
    assert table_digest(df, {"n": 1}) != d


def test_the_guard_fails_on_changed_bytes_without_a_bump(outputs, monkeypatch):
    """The check itself: a digest that differs from the table's at an unchanged version is named."""
    table = json.loads(TABLE.read_text())[PLATFORM]
    stage, dataset = "features", "ngsim"
    assert table[dataset][stage][version_key(stage)] == outputs[dataset][stage]
    monkeypatch.setitem(outputs[dataset], stage, "0" * 64)
    with pytest.raises(AssertionError, match=r"features of ngsim: the output changed .* bump FEATURES_VERSION"):
        test_stage_outputs_match_their_versions(outputs)


# ---- shards of a plan share its stage versions ---------------------------------------------------


@pytest.fixture(scope="module")
def av1_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("av1-shards-raw")
    _argoverse1(raw)
    return raw


def test_the_manifest_records_the_package_and_stage_versions(av1_raw, tmp_path):
    cfg = INPUTS["argoverse1"][1]
    run_preprocess("argoverse1", av1_raw, tmp_path, cfg, workers=1, chunk_scenes=2, progress=False)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["mftraj_version"] == __version__
    assert {st: s["version"] for st, s in m["stages"].items()} == {st: preprocess.STAGE_VERSION[st] for st in ORDER}


def test_shards_of_other_stage_versions_refuse_to_merge(av1_raw, tmp_path, monkeypatch):
    """Shard 0 written by a version whose samples stage differs: the last shard stops with one line
    naming the shard's record and both versions, and no manifest.json appears."""
    cfg = INPUTS["argoverse1"][1]
    old = dict(preprocess.STAGE_VERSION)
    monkeypatch.setitem(preprocess.STAGE_VERSION, "samples", old["samples"] + 1)
    assert run_preprocess("argoverse1", av1_raw, tmp_path, cfg, workers=1, shard=(0, 2), chunk_scenes=2,
                          progress=False).manifest is None
    monkeypatch.setattr(preprocess, "STAGE_VERSION", old)
    with pytest.raises(InputError, match=r"shard-0-of-2\.json: written with stage versions .*samples.* this shard's"):
        run_preprocess("argoverse1", av1_raw, tmp_path, cfg, workers=1, shard=(1, 2), chunk_scenes=2, progress=False)
    assert not (tmp_path / manifest.MANIFEST).exists()
    # rerunning the stale shard with this version completes the folder
    res = run_preprocess("argoverse1", av1_raw, tmp_path, cfg, workers=1, shard=(0, 2), chunk_scenes=2, progress=False)
    assert res.manifest is not None and (tmp_path / manifest.MANIFEST).exists()
