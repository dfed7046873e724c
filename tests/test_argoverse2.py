"""Argoverse 2: the real scenario (../shared/data/argoverse2-scenario) row for row against pyarrow,
every kind of bad input, graph nodes against networkx, the focal-track protocol, and generated
folders (``synth argoverse2``) through preprocess and evaluate. Raw folders are laid out in tmp_path."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from conftest import ARGO_REAL, SHARED_DATA
from mftraj.config import FeaturesConfig, ImputeConfig, ParseConfig, SamplesConfig, config_hash, key_form
from mftraj.pipeline.adapters import argoverse2 as av2
from mftraj.pipeline.adapters import canonical_name
from mftraj.pipeline.features import compute_centralities, compute_features
from mftraj.pipeline.impute import compute_imputed
from mftraj.pipeline.rawio import load_manifest
from mftraj.pipeline.samples import compute_samples, resolve, scene_splits
from mftraj.pipeline.schema import STATIC_TYPES, TRACK_COLUMNS, InputError, validate_tracks
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth.argoverse2 import write_argoverse2
from nx_reference import assert_matches_oracle, oracle_centralities

REAL = SHARED_DATA / "argoverse2-scenario"
SID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
REAL_PARQUET = REAL / f"scenario_{SID}.parquet"
CFG = ParseConfig(dataset="argoverse2")


def lay_out(root: Path, split: str = "val", sid: str = SID, table: pa.Table | None = None, map_file: bool = True) -> Path:
    """``root/<split>/<sid>/`` with the real scenario (symlinked) or ``table`` written there."""
    folder = root / split / sid
    folder.mkdir(parents=True, exist_ok=True)
    if table is None:
        os.symlink(REAL_PARQUET, folder / f"scenario_{sid}.parquet")
    else:
        pq.write_table(table, folder / f"scenario_{sid}.parquet")
    if map_file:
        os.symlink(REAL / f"log_map_archive_{SID}.json", folder / f"log_map_archive_{sid}.json")
    return root


def read_one(root: Path) -> tuple[pl.DataFrame, dict]:
    (ref,) = av2.list_scenes(root, CFG)
    return av2.read_scene(root, ref, CFG)


@pytest.fixture(scope="module")
def real_table() -> pa.Table:
    return pq.read_table(REAL_PARQUET)


# ------------------------------------------------------------------------------ the real file


def test_real_scenario_parses_row_for_row(tmp_path, real_table) -> None:
    df, stats = read_one(lay_out(tmp_path))
    src = real_table
    tid = np.asarray(src.column("track_id").to_pylist(), dtype=object).astype(str)
    step = src.column("timestep").to_numpy()
    _, agent = np.unique(tid, return_inverse=True)
    order = np.lexsort((step, agent))
    assert df.height == src.num_rows  # no duplicates in the real file: every row kept
    assert list(df.columns) == [*TRACK_COLUMNS, "heading", "vx", "vy"]
    np.testing.assert_array_equal(df["agent"].to_numpy(), agent[order])
    np.testing.assert_array_equal(df["source_id"].to_numpy().astype(str), tid[order])
    np.testing.assert_array_equal(df["frame"].to_numpy(), step[order])
    np.testing.assert_array_equal(df["t"].to_numpy(), step[order] / 10)
    for ours, theirs in (("x", "position_x"), ("y", "position_y"), ("heading", "heading"),
                         ("vx", "velocity_x"), ("vy", "velocity_y")):
        np.testing.assert_array_equal(df[ours].to_numpy(), src.column(theirs).to_numpy()[order])  # exact
    cat = src.column("object_category").to_numpy()[order]
    want_role = np.where(tid[order] == "AV", "av", np.array(["fragment", "unscored", "scored", "focal"])[cat])
    np.testing.assert_array_equal(df["role"].to_numpy().astype(str), want_role)
    kind = np.asarray(src.column("object_type").to_pylist(), dtype=object).astype(str)[order]
    np.testing.assert_array_equal(df["agent_type"].to_numpy().astype(str), kind)
    focal = df.filter(pl.col("role") == "focal")
    focal_id = src.column("focal_track_id")[0].as_py()
    assert focal.height == int(np.sum(tid == focal_id)) and focal["source_id"].unique().to_list() == [focal_id]
    assert focal["frame"].to_list() == list(range(110))
    assert stats == {"city": "austin", "scenario_id": SID, "focal_track_id": "138951", "steps": 110,
                     "num_timestamps": 110, "start_timestamp_ns": src.column("start_timestamp")[0].as_py(),
                     "map": True, "duplicates_dropped": 0}
    validate_tracks(df)


def test_map_is_optional_and_listing_names_the_scenario(tmp_path) -> None:
    root = lay_out(tmp_path, map_file=False)
    (ref,) = av2.list_scenes(root, CFG)
    assert ref.name == SID and ref.files == (f"val/{SID}/scenario_{SID}.parquet",)
    _, stats = av2.read_scene(root, ref, CFG)
    assert stats["map"] is False
    assert canonical_name("av2") == "argoverse2"


def test_data_manifest_lists_the_adapters_columns() -> None:
    man = load_manifest("argoverse2")
    (layout,) = man["layouts"]
    scen = next(f for f in layout["files"] if f["role"] == "scenario")
    assert [c["name"] for c in scen["columns"]] == [*av2.COLUMNS, *av2.OPTIONAL_COLUMNS]
    assert [c["name"] for c in scen["columns"] if c.get("optional")] == list(av2.OPTIONAL_COLUMNS)
    assert man["protocol"]["observed_steps"] == av2.OBSERVED_STEPS
    assert man["protocol"]["observed_steps"] + man["protocol"]["predicted_steps"] == av2.TOTAL_STEPS


# ------------------------------------------------------------------------------ bad input


def _set(table: pa.Table, name: str, values) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, values)


def _focal_mask(table: pa.Table) -> np.ndarray:
    return table.column("object_category").to_numpy() == 3


def _bad_tables(t: pa.Table) -> dict[str, tuple[pa.Table, str]]:
    x = t.column("position_x").to_numpy().copy()
    x[7] = np.nan
    y = t.column("position_y").to_numpy().copy()
    y[11] = np.inf
    step = t.column("timestep").to_numpy().copy()
    step[3] = 110
    before_zero = t.column("timestep").to_numpy().copy()
    before_zero[4] = -1
    cat = t.column("object_category").to_numpy().copy()
    cat[_focal_mask(t)] = 2
    focal_obs = _focal_mask(t) & (t.column("timestep").to_numpy() == 49)
    return {
        "renamed column": (t.rename_columns(["x" if c == "position_x" else c for c in t.column_names]),
                           r"not an Argoverse 2 scenario file: missing columns \['position_x'\]; extra columns \['x'\]"),
        "missing column": (t.drop(["heading"]), r"not an Argoverse 2 scenario file: missing columns \['heading'\] "
                           r"\(an Argoverse 2 scenario file has the columns observed, track_id, "),
        "wrong type": (_set(t, "timestep", pa.array(step.astype(str))), "column timestep has type string, expected an integer"),
        "non-finite": (_set(t, "position_x", pa.array(x)), "row 7, column position_x: nan is not a finite coordinate"),
        "infinite y": (_set(t, "position_y", pa.array(y)), "row 11, column position_y: inf is not a finite coordinate"),
        "timestep": (_set(t, "timestep", pa.array(step)), "row 3, column timestep: timestep 110 is outside 0..109"),
        "negative timestep": (_set(t, "timestep", pa.array(before_zero)),
                              "row 4, column timestep: timestep -1 is outside 0..109"),
        "no focal": (_set(t, "object_category", pa.array(cat)), "0 focal tracks"),
        # a focal track may lack history steps (they are imputed), but not t: its position there is the origin
        "short focal": (t.filter(pa.array(~focal_obs)), "focal track '138951' has no row at timestep 49, the "
                        r"prediction time \(49 of the 50 observed steps\)"),
        "empty value": (_set(t, "track_id", pa.array([None] + t.column("track_id").to_pylist()[1:], pa.string())),
                        "row 0, column track_id: empty value"),
    }


@pytest.mark.parametrize("case", ["renamed column", "missing column", "wrong type", "non-finite", "infinite y",
                                  "timestep", "negative timestep", "no focal", "short focal", "empty value"])
def test_bad_scenarios_are_one_line_errors(tmp_path, real_table, case) -> None:
    table, msg = _bad_tables(real_table)[case]
    root = lay_out(tmp_path, table=table)
    with pytest.raises(InputError, match=msg) as e:
        read_one(root)
    assert str(e.value).startswith(str(root / "val" / SID / f"scenario_{SID}.parquet"))
    assert "\n" not in str(e.value)


def test_foreign_and_broken_files(tmp_path, real_table) -> None:
    path = tmp_path / "val" / SID / f"scenario_{SID}.parquet"
    path.parent.mkdir(parents=True)
    # an Argoverse 1 CSV renamed
    path.write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n315969904.2,00000000-0000-0000-0000-000000000000,AV,1.0,2.0,PIT\n")
    with pytest.raises(InputError, match=f"{path}: not a Parquet file: it starts with the header of an Argoverse 1 scenario file") as e:
        read_one(tmp_path)
    assert "\n" not in str(e.value)
    # another parquet (a canonical track table)
    pq.write_table(pa.table({"scene": ["a"], "agent": [1], "x": [0.0], "y": [0.0]}), path)
    with pytest.raises(InputError, match=f"{path}: not an Argoverse 2 scenario file: missing columns") as e:
        read_one(tmp_path)
    assert "\n" not in str(e.value) and "line 1" not in str(e.value)  # a Parquet file has no lines
    # a truncated download
    data = REAL_PARQUET.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=f"{path}: truncated or corrupt Parquet file") as e:
        read_one(tmp_path)
    assert "\n" not in str(e.value)
    # another scenario's file under this scenario's name
    ids = pa.array(["0" * 8 + SID[8:]] * real_table.num_rows)
    pq.write_table(_set(real_table, "scenario_id", ids), path)
    with pytest.raises(InputError, match="is not the file's scenario"):
        read_one(tmp_path)


def test_folders_without_their_parquet(tmp_path) -> None:
    folder = tmp_path / "a" / "train" / SID
    folder.mkdir(parents=True)
    os.symlink(REAL / f"log_map_archive_{SID}.json", folder / f"log_map_archive_{SID}.json")
    with pytest.raises(InputError, match=f"log_map_archive_{SID}.json: map without its scenario file") as e:
        av2.list_scenes(tmp_path / "a", CFG)
    assert "\n" not in str(e.value)
    empty = tmp_path / "b" / "train" / "some-scenario"
    empty.mkdir(parents=True)
    lay_out(tmp_path / "b", split="train", sid=SID)
    with pytest.raises(InputError, match=f"{empty}: scenario folder without its scenario_some-scenario.parquet") as e:
        av2.list_scenes(tmp_path / "b", CFG)
    assert "\n" not in str(e.value)
    lay_out(tmp_path / "c", split="train")
    lay_out(tmp_path / "c", split="val")
    with pytest.raises(InputError, match=f"scenario '{SID}' is in two folders"):
        av2.list_scenes(tmp_path / "c", CFG)


def test_hidden_entries_are_skipped(tmp_path) -> None:
    """Hidden folders and files (rawio.walk_tree's rule) are not scenarios: an empty folder under a
    hidden one is not an empty scenario folder, a macOS ``._`` twin is not a second scenario file."""
    root = lay_out(tmp_path)
    (root / ".Trash" / "some-scenario").mkdir(parents=True)
    (root / "val" / SID / f"._scenario_{SID}.parquet").write_bytes(b"\0" * 64)
    (ref,) = av2.list_scenes(root, CFG)
    assert ref.files == (f"val/{SID}/scenario_{SID}.parquet",)


def test_duplicated_rows_keep_the_first(tmp_path, real_table) -> None:
    dup = real_table.slice(5, 1)
    dup = _set(dup, "position_x", pa.array([123.0]))
    df, stats = read_one(lay_out(tmp_path, table=pa.concat_tables([real_table, dup])))
    assert stats["duplicates_dropped"] == 1 and df.height == real_table.num_rows
    row = real_table.slice(5, 1).to_pylist()[0]
    kept = df.filter((pl.col("source_id") == row["track_id"]) & (pl.col("frame") == row["timestep"]))
    assert kept["x"].to_list() == [row["position_x"]]


def _generated(root: Path, n: int) -> list[av2.SceneRef]:
    write_argoverse2(root, n, seed=11, split_shares=(1.0, 0.0, 0.0))
    return av2.list_scenes(root, CFG)


def test_read_scenes_equals_read_scene_one_by_one(tmp_path, real_table) -> None:
    """The preprocess reads a chunk as one table (read_scenes): the same rows, memory chunks and stats
    as one file at a time, for clean files, for the ones it hands to read_argoverse2 (duplicated
    rows), for a chunk whose files differ in dtypes (the one scan fails and every file is read on
    its own) and for the real file without its map."""
    lay_out(tmp_path, split="train", map_file=False)
    refs = _generated(tmp_path, 12)
    folder = tmp_path / Path(refs[4].files[0]).parent
    t = pq.read_table(tmp_path / refs[4].files[0])
    pq.write_table(pa.concat_tables([t, t.slice(9, 2)]), tmp_path / refs[4].files[0])  # two duplicated rows
    assert folder.is_dir() and len(refs) == 13
    one = [av2.read_scene(tmp_path, ref, CFG) for ref in refs]
    many, stats = av2.read_scenes(tmp_path, refs, CFG)
    concat = pl.concat([df for df, _ in one], rechunk=False)
    assert many.equals(concat) and many.n_chunks("all") == concat.n_chunks("all")
    assert stats == {ref.name: st for ref, (_, st) in zip(refs, one)}
    assert stats[refs[4].name]["duplicates_dropped"] == 2 and stats[SID]["map"] is False
    t = pq.read_table(tmp_path / refs[7].files[0])
    pq.write_table(_set(t, "timestep", t.column("timestep").cast(pa.int32())), tmp_path / refs[7].files[0])
    again, stats2 = av2.read_scenes(tmp_path, refs, CFG)
    assert again.equals(concat) and stats2 == stats


@pytest.mark.parametrize("case", ["renamed column", "wrong type", "non-finite", "timestep", "no focal",
                                  "short focal", "empty value", "scenario id", "truncated"])
def test_read_scenes_raises_the_one_file_error(tmp_path, real_table, case) -> None:
    """A bad file among good ones: read_scenes raises read_scene's one-line error for it."""
    _generated(tmp_path, 6)
    if case == "scenario id":
        table = _set(real_table, "scenario_id", pa.array(["0" * 8 + SID[8:]] * real_table.num_rows))
    elif case != "truncated":
        table = _bad_tables(real_table)[case][0]
    if case == "truncated":
        lay_out(tmp_path, split="train", map_file=False)
        path = tmp_path / "train" / SID / f"scenario_{SID}.parquet"
        path.unlink()
        path.write_bytes(REAL_PARQUET.read_bytes()[:-100])
    else:
        lay_out(tmp_path, split="train", table=table)
    refs = av2.list_scenes(tmp_path, CFG)
    bad = next(r for r in refs if r.name == SID)
    with pytest.raises(InputError) as single:
        av2.read_scene(tmp_path, bad, CFG)
    with pytest.raises(InputError) as chunk:
        av2.read_scenes(tmp_path, refs, CFG)
    assert str(chunk.value) == str(single.value) and "\n" not in str(chunk.value)


def _hashes(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (its cache included), by relative path, as its sha256."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _break(raw: Path, real_table: pa.Table, case: str) -> str:
    """Add one bad scenario to a good raw folder; return the start of the error it must raise."""
    folder = raw / "train" / SID
    if case == "non-finite":  # found while reading the scenario
        lay_out(raw, split="train", table=_bad_tables(real_table)["non-finite"][0])
        return f"{folder / f'scenario_{SID}.parquet'}: row 7, column position_x"
    if case == "truncated parquet":  # found while reading, by pyarrow
        folder.mkdir(parents=True)
        data = REAL_PARQUET.read_bytes()
        (folder / f"scenario_{SID}.parquet").write_bytes(data[: len(data) // 2])
        return f"{folder / f'scenario_{SID}.parquet'}: truncated or corrupt Parquet file"
    if case == "map without parquet":  # found while listing, before any scenario is read
        folder.mkdir(parents=True)
        os.symlink(REAL / f"log_map_archive_{SID}.json", folder / f"log_map_archive_{SID}.json")
        return f"{folder / f'log_map_archive_{SID}.json'}: map without its scenario file"
    folder.mkdir(parents=True)  # "empty scenario folder": found while listing
    return f"{folder}: scenario folder without its scenario_{SID}.parquet"


@pytest.mark.parametrize("case", ["non-finite", "truncated parquet", "map without parquet", "empty scenario folder"])
def test_bad_scenario_leaves_earlier_outputs_intact(tmp_path, real_table, case) -> None:
    """A run that fails on bad input, whether it fails while listing the raw folder or while reading
    a scenario, leaves every file of an earlier, complete output folder byte for byte as it was.
    Only ``.cache`` (raw-file fingerprints, scene listings: a memo, not output) may gain entries."""
    raw, out = tmp_path / "raw", tmp_path / "out"
    write_argoverse2(raw, 6, seed=3)
    run_preprocess("av2", raw, out, workers=1, progress=False)
    before = _hashes(out)
    assert "manifest.json" in before  # the earlier run finished
    fingerprints = json.loads((out / ".cache" / "fingerprints.json").read_text())
    msg = _break(raw, real_table, case)
    with pytest.raises(InputError, match=re.escape(msg)):
        run_preprocess("av2", raw, out, workers=1, progress=False)
    after = _hashes(out)
    grown = {".cache/fingerprints.json"}  # rewritten with the new file's hash added
    assert {k: after.get(k) for k in before.keys() - grown} == {k: before[k] for k in before.keys() - grown}
    assert all(k.startswith(".cache/") for k in after.keys() - before.keys())
    now = json.loads((out / ".cache" / "fingerprints.json").read_text())
    assert {k: now.get(k) for k in fingerprints} == fingerprints


# ------------------------------------------------------------------------------ features


def _tracks(root: Path) -> pl.DataFrame:
    parts = [av2.read_scene(root, ref, CFG)[0] for ref in av2.list_scenes(root, CFG)]
    return validate_tracks(compute_imputed(pl.concat(parts), ImputeConfig(), av2.RATE_HZ))


def test_graph_nodes_are_the_dynamic_agents_and_match_networkx(tmp_path) -> None:
    tracks = _tracks(lay_out(tmp_path))
    cfg = FeaturesConfig()
    obs = tracks.filter(pl.col("observed") & ~pl.col("agent_type").is_in(list(STATIC_TYPES)))
    obs = obs.sort("scene", "frame", "agent")
    ours = compute_centralities(obs, cfg)
    for frame in (0, 25, 49, 80, 109):
        rows = (obs["frame"] == frame).to_numpy()
        pos = obs.filter(pl.Series(rows)).select("x", "y").to_numpy()
        ref, _, eig_atol = oracle_centralities(pos, cfg.radius_m, 0, cfg.d_min_m, cfg.katz_alpha_rel, lattice=False)
        assert 15 <= len(pos) <= 30
        assert_matches_oracle(ours[rows], ref, eig_atol)
    feats = compute_features(tracks, cfg)
    static = tracks["agent_type"].is_in(list(STATIC_TYPES)).to_numpy()
    kinds = np.asarray(pq.read_table(REAL_PARQUET).column("object_type").to_pylist(), dtype=object).astype(str)
    assert static.sum() == np.isin(kinds, list(STATIC_TYPES)).sum() > 0  # the real file's static and background rows
    assert np.all(feats.select(pl.exclude("scene", "agent", "frame", "available")).to_numpy()[static] == 0.0)
    # with every object a node, the static ones change their neighbours' centralities
    every = compute_features(tracks, FeaturesConfig(node_types="all"))
    assert not every.equals(feats)
    assert np.any(every.select("bci_degree").to_numpy()[static] != 0)


def test_node_types_leave_other_datasets_and_their_keys_unchanged() -> None:
    from mftraj.pipeline.adapters import argoverse1

    refs = argoverse1.list_scenes(ARGO_REAL, ParseConfig())[:15]  # real Argoverse 1 scenes, no node types
    parsed = pl.concat([argoverse1.read_scene(ARGO_REAL, r, ParseConfig())[0] for r in refs])
    tracks = compute_imputed(parsed, ImputeConfig(), argoverse1.RATE_HZ)
    assert compute_features(tracks, FeaturesConfig()).equals(compute_features(tracks, FeaturesConfig(node_types="all")))
    # the default is left out of the cache key: outputs cached before the option existed stay valid
    assert "node_types" not in json.dumps(key_form(FeaturesConfig()))
    assert "node_types" in json.dumps(key_form(FeaturesConfig(node_types="all")))
    assert config_hash(FeaturesConfig()) != config_hash(FeaturesConfig(node_types="all"))


# ------------------------------------------------------------------------------ samples


def test_focal_track_at_step_49_and_scored_training_targets(tmp_path, real_table) -> None:
    lay_out(tmp_path, split="val")
    other = _set(real_table, "scenario_id", pa.array(["11111111" + SID[8:]] * real_table.num_rows))
    lay_out(tmp_path, split="train", sid="11111111" + SID[8:], table=other)
    tracks = _tracks(tmp_path)
    refs = av2.list_scenes(tmp_path, CFG)
    for targets, want in (("agent", {"focal"}), ("scored", {"focal", "scored"})):
        scfg = SamplesConfig(train_targets=targets)
        proto = resolve(scfg, "argoverse2", 10.0)
        assert (proto.history, proto.future, proto.target_role) == (50, 60, "focal")
        splits = scene_splits({r.name: list(r.files) for r in refs}, proto, scfg)
        s = compute_samples(tracks, proto, scfg, splits)
        roles = s.join(tracks.select("scene", "agent", "frame", "role"), on=["scene", "agent", "frame"])
        assert set(roles["frame"]) == {49} and set(roles["n_future"]) == {60}
        assert set(roles.filter(pl.col("split") == "train")["role"]) == want
        assert set(roles.filter(pl.col("split") == "val")["role"]) == {"focal"}  # never scored outside train
        # neighbours: actors seen at some step <= 49 within 50 m of the focal track at 49
        seen = tracks.filter((pl.col("scene") == SID) & (pl.col("available") <= 49))
        last = seen.group_by("agent").agg(pl.col("x").last(), pl.col("y").last())
        tgt = s.filter(pl.col("scene") == SID)
        fx, fy = last.filter(pl.col("agent") == tgt["agent"][0]).select("x", "y").row(0)
        near = last.filter(((pl.col("x") - fx) ** 2 + (pl.col("y") - fy) ** 2 <= 50.0**2) & (pl.col("agent") != tgt["agent"][0]))
        assert set(tgt["neighbours"][0].to_list()) == set(near["agent"].to_list())
    with pytest.raises(ValueError, match="scored is for Argoverse 2"):
        resolve(SamplesConfig(train_targets="scored"), "argoverse1", 10.0)


# ------------------------------------------------------------------------------ end to end


def test_real_scenario_preprocesses_and_evaluates(tmp_path) -> None:
    from mftraj.cli import app
    from typer.testing import CliRunner

    raw = tmp_path / "raw"
    lay_out(raw, split="val")
    write_argoverse2(raw / "gen", 40, seed=1, split_shares=(1.0, 0.0, 0.0))  # training scenes for the linear fit
    out = tmp_path / "out"
    runner = CliRunner()
    res = runner.invoke(app, ["preprocess", "av2", str(raw), str(out), "--workers", "1", "--no-progress"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["evaluate", str(out), "--split", "val", "--no-progress"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "eval" / "baselines-val" / "metrics.json").read_text())
    for b in ("baseline_cv", "baseline_linear", "baseline_linear_features"):  # all three, scored on the one focal track
        assert metrics[b]["n_samples"] == 1 and np.isfinite(metrics[b]["minFDE"]), b
    res = runner.invoke(app, ["check", "argoverse2", str(raw)])
    assert res.exit_code == 0 and res.output.strip().endswith("OK"), res.output


@pytest.mark.slow
def test_generated_folder_has_the_layout_and_preprocesses(tmp_path, real_table) -> None:
    from mftraj.cli import app
    from typer.testing import CliRunner

    raw = tmp_path / "raw"
    res = CliRunner().invoke(app, ["synth", "argoverse2", str(raw), "--scenarios", "150", "--seed", "5"])
    assert res.exit_code == 0, res.output
    files = sorted(raw.glob("*/*/scenario_*.parquet"))
    assert len(files) == 150 and {f.parent.parent.name for f in files} == {"train", "val", "test"}
    for f in files[:20]:
        sid = f.parent.name
        assert f.name == f"scenario_{sid}.parquet" and (f.parent / f"log_map_archive_{sid}.json").is_file()
        t = pq.read_table(f)
        assert [(x.name, x.type) for x in t.schema] == [(x.name, x.type) for x in real_table.schema]
        assert pc.all(pc.equal(t.column("scenario_id"), sid)).as_py()
    t = pl.read_parquet([f for f in files if f.parent.parent.name != "test"][:50])
    per_scene = t.group_by("scenario_id").agg(tracks=pl.col("track_id").n_unique(), rows=pl.len())
    assert 45 <= per_scene["tracks"].mean() <= 70 and 18 <= per_scene["rows"].mean() / 110 <= 26
    out = tmp_path / "out"
    done = run_preprocess("argoverse2", raw, out, workers=2, progress=False)
    counts = {k: sum(c.samples.get(k, 0) for c in done.chunks) for k in ("train", "val", "test")}
    assert sum(counts.values()) == 150 and min(counts.values()) > 0
    assert json.loads((out / "manifest.json").read_text())["dataset"] == "argoverse2"
    shutil.rmtree(out)


@pytest.mark.slow
def test_generated_folder_trains_six_modes_and_reports_every_key(tmp_path) -> None:
    """The issue's acceptance run: `synth argoverse2` (a few hundred scenarios), preprocess, train
    `--modes 6` for a few epochs and evaluate on val, the split with futures (test files hold the
    50 observed steps only). Every leaderboard key is reported; the six modes differ (their
    endpoints spread over metres) and, so, the best of six beats the single guess by a margin (at
    least 10 %: best-of-6 <= top-1 holds by construction, collapsed modes would make them equal);
    the three single-trajectory baselines carry K = 1 keys only."""
    import dataclasses

    import torch
    from mftraj.config import TrainConfig
    from mftraj.flows.run import evaluate_run
    from mftraj.model.train import run_train
    from test_train import SMALL  # the narrow model that keeps the training tests cheap

    raw, out = tmp_path / "raw", tmp_path / "out"
    # 200 scenarios: ~160 focal tracks to train on and ~25 to score; two epochs of the narrow
    # model already spread the six modes (minFDE K = 6 is ~20 % below K = 1 at this seed)
    write_argoverse2(raw, 200, seed=7)
    run_preprocess("argoverse2", raw, out, workers=1, progress=False)
    torch.set_num_threads(1)
    run_train(out, dataclasses.replace(SMALL, n_modes=6), TrainConfig(epochs=2, batch_size=32), run="six",
              progress=False, device="cpu")
    m = evaluate_run(out, "six", split="val", progress=False, device="cpu").metrics
    keys = ("minADE_k1", "minFDE_k1", "MR_k1", "minADE_k6", "minFDE_k6", "MR_k6", "brier_minFDE_k6")
    assert all(k in m for k in keys), sorted(set(keys) - set(m))
    from mftraj.model.reader import ShardReader
    from mftraj.model.train import load_run, model_predictor

    model, _ = load_run(out, "six", device="cpu")
    reader = ShardReader(out)
    ends = model_predictor(model, torch.device("cpu"))(reader.batch(reader.indices("val")))[:, :, -1]  # [B, 6, 2]
    spread = np.linalg.norm(ends[:, :, None] - ends[:, None], axis=-1).max(axis=(1, 2))  # widest pair per sample
    assert np.median(spread) > 1.0, f"the six modes have collapsed (median endpoint spread {np.median(spread):.2f} m)"
    assert m["minFDE_k6"] < 0.9 * m["minFDE_k1"], (m["minFDE_k6"], m["minFDE_k1"])
    for b in ("baseline_cv", "baseline_linear", "baseline_linear_features"):
        assert {"minADE_k1", "minFDE_k1", "MR_k1"} <= set(m[b]) and not any(k.endswith("_k6") for k in m[b]), b
