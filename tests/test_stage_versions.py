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

The inputs must reach the code a version changes, or the table records one hash for two versions
and would not catch the change (``SHORT``: Argoverse at a shorter history, where samples version 2
moved t). The hashes are float bits of numpy, scipy, polars, pyarrow and numba: the table names the
versions that recorded them (``_recorded_with``), constraints.txt pins the same ones for CI, and a
failure under other versions says so.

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
# the packages whose versions can change an output's bits; the table names the versions that recorded
# it ("_recorded_with", per platform), and constraints.txt pins the same ones for CI
BYTES_FROM = ("numpy", "scipy", "polars", "pyarrow", "numba", "llvmlite")
RECORDED_WITH = "_recorded_with"
CONSTRAINTS = Path(__file__).parents[1] / "constraints.txt"


def installed() -> dict[str, str]:
    from importlib.metadata import version

    return {p: version(p) for p in BYTES_FROM}


def pinned() -> dict[str, str]:
    """constraints.txt's ``name==version`` lines."""
    lines = (x.split("#")[0].strip() for x in CONSTRAINTS.read_text().splitlines())
    return dict(x.split("==", 1) for x in lines if "==" in x)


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
# Inputs that reach the code a samples version changed. Version 2 made Argoverse's t the dataset's
# step (19, 49) where version 1 derived it as the first frame + history - 1: at the default windows
# the two agree, so the inputs above record one hash for both versions and would not have caught the
# change. A shorter history (and moving training targets, whose windows end at that t) does.
SHORT = {"argoverse1": 1.0, "argoverse2": 2.0}  # s of history: 10 and 20 steps, t still at step 19 / 49
INPUTS |= {f"{ds} history_s={h:g} moving": (INPUTS[ds][0], PreprocessConfig(samples=SamplesConfig(
    split="ordered", split_counts=(2, 1), history_s=h, train_targets="moving"))) for ds, h in SHORT.items()}


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> dict[str, dict[str, str]]:
    """dataset -> stage -> digest of its outputs on the dataset's tiny input."""
    got: dict[str, dict[str, str]] = {}
    for label, (write, cfg) in INPUTS.items():
        dataset = label.split()[0]
        raw, out = tmp_path_factory.mktemp(f"{dataset}-raw"), tmp_path_factory.mktemp(f"{dataset}-out")
        write(raw)
        res = run_preprocess(dataset, raw, out, cfg, workers=1, progress=False)
        assert all(sum(c.samples.values()) > 0 for c in res.chunks), f"{dataset}: the tiny input has no samples"
        if label in (f"{ds} history_s={h:g} moving" for ds, h in SHORT.items()):  # why this input: see SHORT
            first = min(pl.read_parquet(c.path(out, "tracks"), columns=["frame"])["frame"].min() for c in res.chunks)
            history = int(round(cfg.samples.history_s * manifest.read_manifest(out).rate_hz))
            t = pl.concat([pl.read_parquet(c.path(out, "samples"), columns=["frame"]) for c in res.chunks])["frame"]
            assert first + history - 1 not in set(t.to_list()), f"{label}: version 1's t would equal version 2's"
        got[label] = {st: folder_digest([c.path(out, st) for c in res.chunks]) for st in ORDER}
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
    recorded_with = mine.setdefault(RECORDED_WITH, installed())
    now = installed()
    versions_note = ("" if now == recorded_with else
                     f" The table was recorded with {recorded_with}, this run has {now}: install the tested set "
                     "(pip install -c constraints.txt -e \".[test]\") before reading a difference as the code's.")
    problems, added = [], []
    for dataset, stages in outputs.items():
        for stage, digest in stages.items():
            key = version_key(stage)
            recorded = mine.setdefault(dataset, {}).setdefault(stage, {})
            if key not in recorded:
                if os.environ.get(RECORD) == "1" and now != recorded_with:
                    problems.append(f"{stage} of {dataset}: not recorded: this run's {now} are not the versions "
                                    f"the table was recorded with ({recorded_with})")
                elif os.environ.get(RECORD) == "1":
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
                    "if it is not, this is a regression." + versions_note)
    if added:
        TABLE.parent.mkdir(exist_ok=True)
        store.atomic_write_json(TABLE, table)
    assert not problems, ("stage outputs differ from tests/data/stage_hashes.json; for each dataset the first stage "
                          "listed is where the change starts (the stages after it read its output):\n"
                          + "\n".join(problems))


def test_the_table_names_the_versions_that_recorded_it():
    """The golden hashes are float bits of numpy, scipy, polars, pyarrow and numba (llvmlite): the
    table says which versions recorded them, and constraints.txt pins those same versions, so CI
    installs the set the hashes hold for (a new release cannot turn it red, or change a number in
    silence, without a change here)."""
    recorded = json.loads(TABLE.read_text())[PLATFORM][RECORDED_WITH]
    pins = pinned()
    assert set(recorded) == set(BYTES_FROM)
    assert {p: pins.get(p) for p in BYTES_FROM} == recorded, "constraints.txt and the table's versions differ"


def test_constraints_pin_every_direct_dependency():
    """Every dependency of pyproject.toml, its extras included, is pinned in constraints.txt."""
    import re
    import tomllib

    project = tomllib.loads((CONSTRAINTS.parent / "pyproject.toml").read_text())["project"]
    deps = project["dependencies"] + [d for extra in project["optional-dependencies"].values() for d in extra]
    names = {re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower() for d in deps}
    assert names - {n.lower() for n in pinned()} == set()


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
