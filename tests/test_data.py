"""mftraj.model.data: the batch contract, the trainer's order, DataLoader workers (fork and spawn), the feature table."""

import dataclasses

import numpy as np
import polars as pl
import pytest
import torch
from mftraj.config import ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig
from mftraj.model import train as train_module
from mftraj.model.data import Batches, Folder, feature_table
from mftraj.model.reader import ShardReader, describe
from mftraj.pipeline.features import FEATURE_COLUMNS
from mftraj.pipeline.stages.preprocess import run_preprocess
from mftraj.pipeline.synth import PRESETS, run_synth
from torch.utils.data import DataLoader, IterableDataset

SMALL = ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                    gn_groups=4)


def make_folder(root, recordings: int, duration_s: float):
    raw, out = root / "raw", root / "out"
    run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], n_recordings=recordings, duration_s=duration_s, seed=4))
    run_preprocess("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=15)), workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    return make_folder(tmp_path_factory.mktemp("data"), 1, 30.0)


def old_epoch_order(idx, n_agents, batch_size, seed, bucket, epoch, world):
    """The trainer's order before this module took it over (model/train.py at 47de1ae), kept as the oracle."""
    rng = np.random.default_rng([seed, epoch])
    perm = rng.permutation(len(idx))
    step = batch_size * world
    n = -(-len(perm) // step) * step
    perm = np.resize(perm, n)
    if bucket:
        group = 32 * step
        for g in range(0, n, group):
            part = perm[g : g + group]
            perm[g : g + group] = part[np.argsort(n_agents[part], kind="stable")]
        batches = perm.reshape(-1, step)
        perm = batches[rng.permutation(len(batches))].reshape(-1)
    return idx[perm]


def test_batches_follow_the_contract(out):
    folder = Folder(out)
    assert folder.splits == describe(out) and folder.history_steps == 16
    ds = folder.batches("val", 8)
    got = list(ds)
    assert len(got) == len(ds) == -(-folder.splits["val"] // 8)  # the last batch kept
    assert torch.equal(torch.cat([b["index"] for b in got]), torch.from_numpy(folder.reader.indices("val")))
    b = got[0]
    B, A, H, F = b["hist"].shape[0], b["hist"].shape[1], folder.history_steps, folder.future_steps
    shapes = {"hist": (B, A, H, 2), "disp": (B, A, H, 2), "rel": (B, A, H, 2), "feat": (B, A, H, len(FEATURE_COLUMNS)),
              "mask": (B, A, H), "agent_mask": (B, A), "fut": (B, F, 2), "fut_mask": (B, F), "origin": (B, 2),
              "rotation": (B, 2, 2), "index": (B,)}
    assert {k: tuple(v.shape) for k, v in b.items()} == shapes
    assert {k: v.dtype for k, v in b.items()} == {
        **{k: torch.float32 for k in ("hist", "disp", "rel", "feat", "fut")},
        **{k: torch.bool for k in ("mask", "agent_mask", "fut_mask")},
        "origin": torch.float64, "rotation": torch.float64, "index": torch.int64}
    # scene = origin + local @ rotation.T: the target at t is the origin, its future the tracks' rows
    samples = folder.reader.chunk_tables("samples")[b["index"].numpy()]
    tracks = pl.read_parquet(next((out / "tracks").glob("*.parquet")))
    fut_scene = b["origin"][:, None] + b["fut"].double() @ b["rotation"].transpose(1, 2)
    for i, s in enumerate(samples.iter_rows(named=True)):
        rows = tracks.filter(scene=s["scene"], agent=s["agent"]).sort("frame")
        at_t = rows.filter(frame=s["frame"])
        assert np.allclose(b["origin"][i].numpy(), at_t.select("x", "y").to_numpy()[0])
        f = torch.nonzero(b["fut_mask"][i])[:, 0]
        truth = rows.filter(pl.col("frame").is_in([s["frame"] + 1 + k for k in f.tolist()]))
        assert np.allclose(fut_scene[i, f].numpy(), truth.select("x", "y").to_numpy(), atol=1e-4)
    assert not b["hist"][~b["mask"]].any() and torch.all(b["hist"][:, 0, -1] == 0)


def test_trainer_reads_the_batches_of_the_old_order(out, monkeypatch):
    """run_train's batches are this module's, and the same as before it (seed, epoch, bucketing, ranks)."""
    folder = Folder(out)
    idx, n_agents = folder.reader.indices("train"), folder.n_agents()
    for bucket, world, seed in ((True, 1, 0), (False, 2, 5), (True, 2, 3)):
        for rank in range(world):
            for epoch in (0, 1):
                ds = folder.batches("train", 16, shuffle=True, seed=seed, epoch=epoch, bucket=bucket, rank=rank,
                                    world=world)
                want = old_epoch_order(idx, n_agents[idx], 16, seed, bucket, epoch, world)[rank::world]
                got = [b["index"].numpy() for b in ds]
                assert len(got) == len(ds) and all(len(g) == 16 for g in got)
                assert np.array_equal(np.concatenate(got), want)
    seen = []
    real = train_module.to_torch
    monkeypatch.setattr(train_module, "to_torch", lambda b, dev: seen.append(np.asarray(b["index"])) or real(b, dev))
    train_module.run_train(out, SMALL, TrainConfig(epochs=2, batch_size=16), run="order", progress=False)
    train = np.concatenate([s for s in seen if len(s) == 16])  # validation predicts in other chunks
    want = np.concatenate([old_epoch_order(idx, n_agents[idx], 16, 0, True, e, 1) for e in (0, 1)])
    assert np.array_equal(train, want)


def test_feature_table_is_every_feature_row_with_its_track(out):
    lf = feature_table(out)
    assert isinstance(lf, pl.LazyFrame)
    assert lf.collect_schema().names() == ["scene", "agent", "frame", "x", "y", "observed", "available", *FEATURE_COLUMNS]
    table = lf.collect()
    tracks = pl.read_parquet(next((out / "tracks").glob("*.parquet")))
    feats = pl.read_parquet(next((out / "features").glob("*.parquet")))
    assert table.height == tracks.height == feats.height
    assert table.select("x", "y").equals(tracks.select("x", "y"))
    assert table.select(FEATURE_COLUMNS).equals(feats.select(FEATURE_COLUMNS))
    assert lf.filter(pl.col("observed").not_()).select(pl.len()).collect().item() == (~tracks["observed"]).sum()


def every_key_equal(a: list[dict], b: list[dict]) -> bool:
    return len(a) == len(b) and all(x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x) for x, y in zip(a, b))


@pytest.mark.slow
@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_workers_give_the_batches_of_one_process(out, context):
    ds = Folder(out).batches("train", 16, shuffle=True, seed=7, epoch=2, bucket=True)
    ref = list(ds)  # in this process: numba's parallel kernel runs here before the workers fork
    loader = DataLoader(ds, batch_size=None, num_workers=2, multiprocessing_context=context, prefetch_factor=3,
                        pin_memory=torch.cuda.is_available())
    assert every_key_equal(ref, list(loader))
    ds.set_epoch(3)  # a new epoch: the loader's next workers get the dataset as it is now
    assert every_key_equal(list(ds), list(loader))


def memory_mb() -> dict[str, float]:
    """This process's resident memory (VmRSS) and its private part (RssAnon), MB."""
    d = dict(line.split(":", 1) for line in open("/proc/self/status"))
    return {k: int(d[k].split()[0]) / 1024 for k in ("VmRSS", "RssAnon")}


class MemoryProbe(IterableDataset):
    """The worker's memory after it has gathered ``steps`` of its batches."""

    def __init__(self, batches: Batches, steps: int):
        self.batches, self.steps = batches, steps

    def __iter__(self):
        for s, _ in enumerate(self.batches):
            if s + 1 == self.steps:
                break
        yield memory_mb()


def worker_memory(out, context: str, steps: int = 5) -> list[dict]:
    """Each worker's memory after ``steps`` batches: VmRSS also counts the pages of the maps it has read
    (shared page cache, up to ~15 MB for 5 batches of 32), RssAnon only what is its own."""
    ds = MemoryProbe(Folder(out).batches("train", 32, shuffle=True, bucket=True), steps=steps)
    return list(DataLoader(ds, batch_size=None, num_workers=2, multiprocessing_context=context))


@pytest.fixture(scope="module")
def sizes(tmp_path_factory):
    """A folder of one 300 s recording and one of ten."""
    root = tmp_path_factory.mktemp("sizes")
    return make_folder(root / "small", 1, 300.0), make_folder(root / "big", 10, 300.0)


@pytest.mark.slow
def test_a_workers_memory_does_not_grow_with_the_folder(sizes):
    small, big = sizes
    arrays = {}
    for name, out in (("small", small), ("big", big)):
        Folder(out)  # builds the reader's arrays
        arrays[name] = sum(p.stat().st_size for p in (out / "reader").rglob("*.npy")) / 2**20
    for context in ("fork", "spawn"):
        a, b = worker_memory(small, context), worker_memory(big, context)
        for key in ("VmRSS", "RssAnon"):
            lo, hi = max(m[key] for m in a), max(m[key] for m in b)
            assert hi <= 1.2 * lo, f"{context} {key}: {hi:.0f} MB on the big folder, {lo:.0f} MB on the small one"
    # the test can tell: a copy of the big folder's arrays into a spawned worker (what pickling them
    # would do; a forked one shares its parent's pages) would have broken the 20 %
    assert arrays["big"] - arrays["small"] > 0.2 * max(m["RssAnon"] for m in a), (arrays, a)


def mapped_mb(folder) -> float:
    """Resident MB of this process's mappings of the files under ``folder`` (``/proc/self/smaps``)."""
    total, inside, prefix = 0.0, False, str(folder)
    for line in open("/proc/self/smaps"):
        head = line.split()
        if len(head) >= 5 and "-" in head[0] and not head[0].endswith(":"):  # a mapping's first line
            inside = len(head) >= 6 and head[5].startswith(prefix)
        elif inside and head[0] == "Rss:":
            total += int(head[1]) / 1024
    return total


@pytest.mark.slow
def test_a_pass_over_a_split_holds_a_bounded_share_of_the_folders_pages(sizes):
    """``ShardReader.batches`` (every evaluation pass: the linear fit, the nearest futures, scoring)
    drops the mapped pages it has read whenever they pass ``release_bytes``, and at its end: a pass
    over the training split of either folder holds about that much of its arrays' pages at once, the
    larger folder no more than the smaller, none after, and its batches are those of ``batch``."""
    small, big = sizes
    peak, budget = {}, 4 << 20  # the bound of a full Argoverse 2 folder (256 MB), scaled to these folders
    for name, out in (("small", small), ("big", big)):
        reader = ShardReader(out)
        reader.release_bytes = budget
        train = reader.indices("train")
        peak[name] = 0.0
        for i, b in enumerate(reader.batches(train, 256)):
            peak[name] = max(peak[name], mapped_mb(out / "reader"))
            if i % 7 == 0:
                want = reader.batch(train[256 * i : 256 * (i + 1)])
                assert all(np.array_equal(b[k], want[k]) for k in want)
        assert mapped_mb(out / "reader") < 1.0  # released after the last batch
    # the budget, the batch that passed it and the pages around the rows read (the estimate counts rows)
    assert max(peak.values()) <= 2 * budget / 2**20 + 2.0, peak
    # the test can tell: the same batches without a release hold most of the big folder's arrays
    reader = ShardReader(big)
    train = reader.indices("train")
    for i in range(0, len(train), 256):
        reader.batch(train[i : i + 256])
    held = mapped_mb(big / "reader")
    assert held > 3 * peak["big"], (held, peak)
