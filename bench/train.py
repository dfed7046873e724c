"""Training and inference throughput of MFTraj, and the share of step time spent waiting for data.

    python bench/train.py                # the real Argoverse scenarios in ../shared/data
    python bench/train.py --out OUT_DIR  # any preprocessed folder
    python bench/train.py --quick        # fewer samples
    python bench/train.py --old TREE     # and an older checkout's model, step by step in turn

Training steps (reader + forward + backward + Adam) at batch 32 and 128 and inference forwards
(eval mode, no training terms, as ``mftraj evaluate`` runs them) at batch 8 to 256, every batch
size over the same training samples (:func:`measurement_set`), so per-sample costs compare like
with like. On a GPU the forward runs under bfloat16 autocast, as in ``mftraj train``.

``--old TREE``: the model of another checkout (a ``git worktree``; its package imported under
another name) runs the same batches from the same initial weights, the two sides taking turns at
every step, so a machine whose speed drifts (this project's VMs vary by 30 % from one minute to
the next) slows both alike; each line then prints both and the ratio. Before timing, it checks that
the two compute the same function where their parameters are the same (:func:`same_model`: eval
mode, so no sampling; the same weights and batches) and prints the largest differences of loss,
gradients and predictions: a speed-up may reorder arithmetic, never change the model. The naive
alternative for the data side is a per-sample gather with table filters (bench/loader.py); here
the comparison is the model's step time against the reader's, the last line ``data wait share:
N`` (target under 0.05).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def bench_folder(out: Path | None) -> Path:
    """``out``, or the real Argoverse 1 scenarios preprocessed once into a temporary folder (1,000 train, 200 val)."""
    from mftraj.config import PreprocessConfig, SamplesConfig
    from mftraj.pipeline.stages.preprocess import run_preprocess

    if out is None:
        out = Path(tempfile.gettempdir()) / "mftraj-bench-loader"
        cfg = PreprocessConfig(samples=SamplesConfig(split="ordered", split_counts=(1000, 200)))
        run_preprocess("argoverse1", ROOT.parent / "shared" / "data" / "argoverse1", out, cfg, progress=False)
    return out


def measurement_set(reader, n: int, largest: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The training samples every batch size is timed on: ``n`` of them (a seeded draw, cut to a
    multiple of ``largest``, the largest batch), and ``largest`` others for the warm-up step.

    A sample costs what its agents and edges cost, and the first steps of an epoch's bucketed
    order hold samples of similar size, different for each batch size: timed that way, batch 32
    once read 7.1 agents per sample against 15.5 at batch 128, and so looked 2-3x cheaper per
    sample, where on the same samples the two cost the same.
    """
    idx = np.random.default_rng(seed).permutation(reader.indices("train"))
    n = min(n, (len(idx) - largest) // largest * largest)
    if n < largest:
        raise SystemExit(f"{reader.out_dir}: {len(idx)} training samples, too few for batch {largest}")
    return np.sort(idx[:n]), idx[n:n + largest]


def describe(reader, sample: np.ndarray) -> str:
    """Agents and edges (ordered pairs of agents) per sample of a measurement set."""
    a = reader.n_agents()[sample].astype(np.int64)
    return f"{len(sample)} samples, {a.mean():.1f} agents and {(a * (a - 1)).mean():.0f} edges per sample"


def allocator_policy(glibc_defaults: bool) -> str:
    """As ``mftraj train`` runs (freed memory kept, :mod:`mftraj.model.memory`) unless ``glibc_defaults``.

    Process-wide: with ``--old`` both sides run under it. A checkout from before the policy has no
    such module and runs at glibc's defaults.
    """
    if glibc_defaults:
        return "glibc defaults (--glibc-malloc)"
    try:
        from mftraj.model.memory import keep_freed_memory
    except ImportError:
        return "glibc defaults (this package has no mftraj.model.memory)"
    kept = keep_freed_memory()
    return "freed memory kept, as mftraj train runs" if kept else "unchanged (not glibc, or MALLOC_* set)"


def bench_device(name: str) -> torch.device:
    """``auto``: CUDA where there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def import_old(tree: Path):
    """The ``mftraj`` package of checkout ``tree``, imported as ``mftraj_old`` (its imports are relative)."""
    import importlib
    import sys

    link = Path(tempfile.mkdtemp()) / "mftraj_old"
    link.symlink_to(Path(tree).resolve())
    sys.path.insert(0, str(link.parent))
    return importlib.import_module("mftraj_old.model.model"), importlib.import_module("mftraj_old.model.train")


def same_model(sides: dict, reader, idx: np.ndarray, batch_size: int = 64, batches: int = 4) -> str:
    """Largest relative difference of loss and gradient norm, and largest absolute difference of the
    predictions (m), between the two sides' models on the same batches, in eval mode (the VRNN's
    posterior mean: no sampling), from the same initial weights; or why they cannot be compared."""
    from mftraj.model.train import to_torch

    models = {}
    for name, (mod, train) in sides.items():
        torch.manual_seed(0)
        models[name] = mod.MFTraj(train.fitted_model_config(None, reader)).eval()
    a, b = (models[k] for k in sides)
    if [k for k, _ in a.named_parameters()] != [k for k, _ in b.named_parameters()]:
        return "the two models have other parameters: not compared"
    worst = [0.0, 0.0, 0.0]
    for s in range(batches):
        batch = to_torch(reader.batch(np.sort(idx[s * batch_size:(s + 1) * batch_size])), torch.device("cpu"))
        res = []
        for m in (a, b):
            m.zero_grad()
            loss, _ = m.loss(batch, m(batch))
            loss.backward()
            with torch.inference_mode():
                pred = m(batch, losses=False)["pred"]
            res.append((loss.item(), torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None]), pred))
        (la, ga, pa), (lb, gb, pb) = res
        worst = [max(worst[0], abs(la - lb) / abs(lb)), max(worst[1], ((ga - gb).norm() / gb.norm()).item()),
                 max(worst[2], (pa - pb).abs().max().item())]
    return (f"same model: eval-mode loss within {worst[0]:.1e} (relative), gradients {worst[1]:.1e} (relative norm), "
            f"predictions {worst[2]:.1e} m ({batches} batches of {batch_size})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--glibc-malloc", action="store_true",
                    help="leave glibc's allocator at its defaults (mftraj train keeps freed memory, "
                         "mftraj.model.memory)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--old", type=Path, help="an older checkout whose model runs beside this one")
    ap.add_argument("--train-batches", default="32,128")
    ap.add_argument("--infer-batches", default="8,32,128,256")
    args = ap.parse_args()
    print(f"allocator: {allocator_policy(args.glibc_malloc)}")
    from mftraj.model import model as model_mod
    from mftraj.model import train as train_mod
    from mftraj.model.reader import ShardReader
    from mftraj.model.data import epoch_order
    from mftraj.model.train import to_torch

    out, dev = bench_folder(args.out), bench_device(args.device)
    amp = dev.type == "cuda"
    reader = ShardReader(out)
    sides = {"this": (model_mod, train_mod)}
    if args.old:
        sides["old"] = import_old(args.old)
    train_sizes = [int(b) for b in args.train_batches.split(",")]
    infer_sizes = [int(b) for b in args.infer_batches.split(",")]
    sample, warm = measurement_set(reader, 512 if args.quick else 1536, max(train_sizes + infer_sizes))
    n_agents = reader.n_agents()
    print(f"{out}: {reader.dataset}, {len(reader.indices('train'))} training samples; device {dev}"
          f"{' (bf16 autocast)' if amp else ''}; torch threads {torch.get_num_threads()}"
          + (f"; old: {args.old}" if args.old else ""))
    print(f"every batch size timed on the same {describe(reader, sample)}")
    if args.old:
        print(same_model(sides, reader, sample), flush=True)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    rates, shares = {}, []
    for kind, sizes in (("train", train_sizes), ("inference", infer_sizes)):
        for bs in sizes:
            models, opts = {}, {}
            for name, (mod, train) in sides.items():
                torch.manual_seed(0)  # the same initial weights on both sides
                models[name] = mod.MFTraj(train.fitted_model_config(None, reader)).to(dev).train(kind == "train")
                if kind == "train":
                    # each side's trainer's optimizer (plain Adam before model.train.adam)
                    make = getattr(train, "adam", lambda m, lr: torch.optim.Adam(m.parameters(), lr=lr))
                    opts[name] = make(models[name], 1e-3)
            # bucketed as in training, within the measurement set (a multiple of bs: no repeats)
            order = np.concatenate([warm[:bs], epoch_order(sample, n_agents[sample], bs, seed=0, epoch=0)])
            total = dict.fromkeys(sides, 0.0)
            wait = 0.0
            for s in range(len(order) // bs):  # step 0 warms up and is not counted
                t0 = time.perf_counter()
                batch = to_torch(reader.batch(order[s * bs:(s + 1) * bs]), dev)
                if s:
                    wait += time.perf_counter() - t0
                for name in (list(sides) if s % 2 else list(sides)[::-1]):  # who goes first alternates
                    model = models[name]
                    sync()
                    t1 = time.perf_counter()
                    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
                        if kind == "train":
                            out_ = model(batch)
                        else:
                            with torch.inference_mode():
                                model(batch, losses=False)
                    if kind == "train":
                        loss, _ = model.loss(batch, out_)
                        opts[name].zero_grad(set_to_none=True)
                        loss.backward()
                        opts[name].step()
                    sync()
                    if s:
                        total[name] += time.perf_counter() - t1
            n = len(sample)
            rates[kind, bs] = {name: n / t for name, t in total.items()}
            line = f"{kind:>9} batch {bs:>3}: {n / total['this']:8.1f} samples/s, {1e3 * total['this'] / n:6.2f} ms/sample"
            if kind == "train":
                shares.append(wait / (wait + total["this"]))
                line += f", data wait {100 * shares[-1]:.2f}% of step time"
            if args.old:
                line += f"; old {n / total['old']:8.1f} samples/s: this / old {total['old'] / total['this']:.2f}"
            print(line, flush=True)
    for name in sides:
        tr = {b: rates["train", b][name] for b in train_sizes}
        inf = {b: rates["inference", b][name] for b in infer_sizes}
        print(f"{name}: per-sample cost, training batch {max(tr)} / {min(tr)}: {tr[min(tr)] / tr[max(tr)]:.2f}; "
              f"inference batch {max(inf)} / {min(inf)}: {inf[min(inf)] / inf[max(inf)]:.2f}; "
              f"best inference / best training: {max(inf.values()) / max(tr.values()):.2f}")
    print(f"data wait share: {max(shares):.4f}")


if __name__ == "__main__":
    main()
