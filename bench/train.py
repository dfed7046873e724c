"""Training throughput of MFTraj and the share of step time spent waiting for data.

    python bench/train.py                # the real Argoverse scenarios in ../shared/data
    python bench/train.py --out OUT_DIR  # any preprocessed folder
    python bench/train.py --quick        # fewer steps

For batch 32 and 128: samples/s of full training steps (reader + forward + backward + Adam) and
the share of each step spent in the batch reader, both batch sizes over the same training samples
(:func:`measurement_set`), so their per-sample costs compare like with like. On a GPU the forward runs under bfloat16
autocast, as in ``mftraj train``. The naive alternative for the data side is a per-sample gather
with table filters (bench/loader.py); here the comparison is the model's step time against the
reader's, the last line ``data wait share: N`` (target under 0.05).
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


def bench_device(name: str) -> torch.device:
    """``auto``: CUDA where there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default="auto")
    args = ap.parse_args()
    from mftraj.config import ModelConfig
    from mftraj.model.model import MFTraj
    from mftraj.model.reader import ShardReader
    from mftraj.model.data import epoch_order
    from mftraj.model.train import to_torch

    out, dev = bench_folder(args.out), bench_device(args.device)
    amp = dev.type == "cuda"
    reader = ShardReader(out)
    sizes = (32, 128)
    sample, warm = measurement_set(reader, 512 if args.quick else 1536, max(sizes))
    n_agents = reader.n_agents()
    print(f"{out}: {reader.dataset}, {len(reader.indices('train'))} training samples; device {dev}"
          f"{' (bf16 autocast)' if amp else ''}; torch threads {torch.get_num_threads()}")
    print(f"every batch size timed on the same {describe(reader, sample)}")
    shares, rates = [], {}
    for bs in sizes:
        torch.manual_seed(0)
        model = MFTraj(ModelConfig(future_steps=reader.protocol.future)).to(dev)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        # bucketed as in training, within the measurement set (a multiple of bs: no repeats)
        order = np.concatenate([warm[:bs], epoch_order(sample, n_agents[sample], bs, seed=0, epoch=0)])
        steps = len(sample) // bs
        wait = total = 0.0
        n = 0
        for s in range(steps + 1):  # step 0 warms up and is not counted
            t0 = time.perf_counter()
            batch = to_torch(reader.batch(order[s * bs:(s + 1) * bs]), dev)
            t1 = time.perf_counter()
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
                out_ = model(batch)
            loss, _ = model.loss(batch, out_)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            if s:
                wait += t1 - t0
                total += t2 - t0
                n += len(batch["index"])
        shares.append(wait / total)
        rates[bs] = n / total
        print(f"batch {bs:>3}: {n / total:8.1f} samples/s, {1e3 * total / steps:7.1f} ms/step, "
              f"{1e3 * total / n:6.2f} ms/sample, data wait {100 * wait / total:.2f}% of step time")
    print(f"per-sample cost, batch {sizes[-1]} / batch {sizes[0]}: {rates[sizes[0]] / rates[sizes[-1]]:.2f}")
    print(f"data wait share: {max(shares):.4f}")


if __name__ == "__main__":
    main()
