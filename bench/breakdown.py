"""Where a training step and an inference forward of MFTraj spend their time, by module.

(Not named profile.py: a script of that name shadows the standard library module torch imports.)

    python bench/breakdown.py                # the real Argoverse scenarios in ../shared/data
    python bench/breakdown.py --out OUT_DIR  # any preprocessed folder
    python bench/breakdown.py --quick        # fewer steps

For each batch size: the wall time of each top-level module's forward (behavior VRNN + GRU,
position LSTM, the GCN layers, Linformer, decoder, the linear residual, the score head), the rest
of the forward, the loss, the backward and the optimizer; the process's user and system CPU time
over the measured steps and its peak RSS; the FLOPs per sample (``torch.utils.flop_counter``)
and the achieved FLOP/s against this machine's dense float32 matmul FLOP/s, measured here, so the
gap to the machine's limit is a printed number. Every batch size, training and inference, runs over
the same training samples (``bench/train.py``'s ``measurement_set``). Inference is the eval-mode
forward without the training terms (``losses=False``), as ``mftraj evaluate`` and ``predict`` run it.
"""

from __future__ import annotations

import argparse
import resource
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

MODULES = ("behavior", "position", "interaction", "linformer", "decoder", "residual", "score")


def matmul_flops(dev: torch.device, n: int = 1024, reps: int = 20) -> float:
    """Dense float32 matmul FLOP/s of this machine at the current thread count."""
    a, b = torch.randn(n, n, device=dev), torch.randn(n, n, device=dev)
    for _ in range(3):
        a @ b
    sync(dev)
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    sync(dev)
    return 2 * n**3 * reps / (time.perf_counter() - t)


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


class ModuleTimer:
    """Wall time of each top-level module's forward (the GCN's layers summed), via forward hooks."""

    def __init__(self, model: torch.nn.Module, dev: torch.device):
        self.times: dict[str, float] = defaultdict(float)
        self.dev, self.start, self.handles = dev, {}, []
        for name in MODULES:
            mod = getattr(model, name, None)
            if mod is None:
                continue
            for sub in (mod if isinstance(mod, torch.nn.ModuleList) else [mod]):
                self.handles.append(sub.register_forward_pre_hook(self._pre(name)))
                self.handles.append(sub.register_forward_hook(self._post(name)))

    def _pre(self, name):
        def hook(mod, args):
            sync(self.dev)
            self.start[name] = time.perf_counter()
        return hook

    def _post(self, name):
        def hook(mod, args, out):
            sync(self.dev)
            self.times[name] += time.perf_counter() - self.start[name]
        return hook


def cpu_times() -> tuple[float, float]:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime, r.ru_stime


def _lstm_flops(inp, w_ih, w_hh, *args, out_shape=None, **kwargs) -> int:
    """aten.mkldnn_rnn_layer (the CPU LSTM; torch's counter has no formula for it): two matmuls per step."""
    steps, rows = inp[0], inp[1]
    return 2 * steps * rows * w_ih[0] * (w_ih[1] + w_hh[1])


def _lstm_backward_flops(*args, out_shape=None, **kwargs) -> int:
    return 2 * _lstm_flops(*args[:3])


def flops_per_sample(model, batch, train: bool) -> tuple[float, dict[str, float]]:
    """FLOPs per sample of one step (train: forward + loss + backward) or one inference forward, and each
    module's forward FLOPs per sample (the counter's attribution of backward ops to modules is not reliable)."""
    from torch.utils.flop_counter import FlopCounterMode

    aten = torch.ops.aten
    mapping = {aten.mkldnn_rnn_layer: _lstm_flops}
    if hasattr(aten, "mkldnn_rnn_layer_backward"):
        mapping[aten.mkldnn_rnn_layer_backward] = _lstm_backward_flops
    n = len(batch["index"])

    def count(fn):
        fc = FlopCounterMode(display=False, custom_mapping=mapping)
        with fc:
            fn()
        return fc

    if train:
        def step():
            loss, _ = model.loss(batch, model(batch))
            loss.backward()
        total = count(step).get_total_flops()
        with torch.no_grad():
            counts = count(lambda: model(batch)).get_flop_counts()
    else:
        with torch.no_grad():
            fc = count(lambda: model(batch, losses=False))
        total, counts = fc.get_total_flops(), fc.get_flop_counts()

    def module(m):  # a ModuleList (the GCN) is never called itself: sum its layers
        keys = [k for k in counts if k == f"MFTraj.{m}" or k.count(".") == 2 and k.startswith(f"MFTraj.{m}.")]
        if f"MFTraj.{m}" in keys:
            keys = [f"MFTraj.{m}"]
        return sum(sum(counts[k].values()) for k in keys) / n

    return total / n, {m: module(m) for m in MODULES}


def profile(model, reader, order, bs: int, dev, train: bool, flop_batch) -> dict:
    """Time ``order``'s batches of ``bs`` (the first one warms up and is not counted); FLOPs per
    sample counted on ``flop_batch`` (the same samples for every batch size)."""
    from mftraj.model.train import adam, to_torch

    opt = adam(model, 1e-3) if train else None  # the trainer's optimizer
    model.train(train)
    timer = ModuleTimer(model, dev)
    phases: dict[str, float] = defaultdict(float)
    n = 0
    for s in range(len(order) // bs):  # step 0 warms up and is not counted
        batch = to_torch(reader.batch(order[s * bs:(s + 1) * bs]), dev)
        if s == 1:
            timer.times.clear()
            u0, s0 = cpu_times()
        sync(dev)
        t0 = time.perf_counter()
        if train:
            out = model(batch)
            sync(dev); t1 = time.perf_counter()
            loss, _ = model.loss(batch, out)
            sync(dev); t2 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            sync(dev); t3 = time.perf_counter()
            opt.step()
            sync(dev); t4 = time.perf_counter()
            if s:
                phases["forward"] += t1 - t0
                phases["loss"] += t2 - t1
                phases["backward"] += t3 - t2
                phases["optimizer"] += t4 - t3
        else:
            with torch.no_grad():
                model(batch, losses=False)
            sync(dev)
            if s:
                phases["forward"] += time.perf_counter() - t0
        if s:
            n += len(batch["index"])
    u1, s1 = cpu_times()
    for h in timer.handles:
        h.remove()
    total = sum(phases.values())
    flops, by_module = flops_per_sample(model, to_torch(flop_batch, dev), train)
    if train:
        model.zero_grad(set_to_none=True)
    return {"n": n, "total": total, "phases": dict(phases), "modules": dict(timer.times),
            "user": u1 - u0, "sys": s1 - s0, "flops": flops, "flops_by_module": by_module}


def report(kind: str, bs: int, r: dict, peak: float) -> None:
    t = r["total"]
    print(f"\n{kind}, batch {bs}: {r['n'] / t:.1f} samples/s ({1e3 * t / r['n']:.2f} ms/sample); "
          f"CPU user {r['user']:.1f} s, system {r['sys']:.1f} s ({100 * r['sys'] / max(r['user'] + r['sys'], 1e-9):.0f} %); "
          f"peak RSS so far {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GB")
    print(f"  {'part':<22}{'ms/sample':>10}{'share':>8}{'fwd MFLOP/sample':>18}")
    fwd_mod = 0.0
    for m in MODULES:
        if m in r["modules"]:
            ms = 1e3 * r["modules"][m] / r["n"]
            fwd_mod += r["modules"][m]
            print(f"  {'forward: ' + m:<22}{ms:>10.3f}{100 * r['modules'][m] / t:>7.1f}%"
                  f"{r['flops_by_module'][m] / 1e6:>18.2f}")
    rest = r["phases"]["forward"] - fwd_mod
    print(f"  {'forward: the rest':<22}{1e3 * rest / r['n']:>10.3f}{100 * rest / t:>7.1f}%")
    for ph in ("loss", "backward", "optimizer"):
        if ph in r["phases"]:
            print(f"  {ph:<22}{1e3 * r['phases'][ph] / r['n']:>10.3f}{100 * r['phases'][ph] / t:>7.1f}%")
    achieved = r["flops"] * r["n"] / t
    print(f"  FLOPs/sample {r['flops'] / 1e6:.1f} M{' (forward + backward)' if 'backward' in r['phases'] else ''}; achieved {achieved / 1e9:.2f} GFLOP/s = "
          f"{100 * achieved / peak:.1f} % of this machine's dense matmul ({peak / 1e9:.1f} GFLOP/s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--glibc-malloc", action="store_true",
                    help="leave glibc's allocator at its defaults (mftraj train keeps freed memory, "
                         "mftraj.model.memory)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--train-batches", default="32,128")
    ap.add_argument("--infer-batches", default="8,32,128,256")
    args = ap.parse_args()
    from mftraj.model.data import epoch_order
    from mftraj.model.model import MFTraj
    from mftraj.model.reader import ShardReader
    from mftraj.model.train import fitted_model_config
    # bench/train.py's choices
    from train import allocator_policy, bench_device, bench_folder, describe, measurement_set

    print(f"allocator: {allocator_policy(args.glibc_malloc)}")
    out, dev = bench_folder(args.out), bench_device(args.device)
    reader = ShardReader(out)
    peak = matmul_flops(dev)
    print(f"{out}: {reader.dataset}, {len(reader.indices('train'))} training samples; device {dev}; torch threads "
          f"{torch.get_num_threads()}; dense float32 matmul {peak / 1e9:.1f} GFLOP/s")
    sizes = {kind: [int(b) for b in v.split(",")] for kind, v in (("train", args.train_batches),
                                                                  ("inference", args.infer_batches))}
    sample, warm = measurement_set(reader, 512 if args.quick else 1536, max(max(v) for v in sizes.values()))
    print(f"every batch size timed on the same {describe(reader, sample)}")
    n_agents = reader.n_agents()
    flop_batch = reader.batch(sample[:128])  # in sample-index order, not bucketed: a typical mix of sizes
    rates = {}
    for kind in sizes:
        for bs in sizes[kind]:
            torch.manual_seed(0)
            model = MFTraj(fitted_model_config(None, reader)).to(dev)
            # bucketed as in training, within the set (a multiple of every batch size: no repeats)
            order = np.concatenate([warm[:bs], epoch_order(sample, n_agents[sample], bs, seed=0, epoch=0)])
            r = profile(model, reader, order, bs, dev, train=kind == "train", flop_batch=flop_batch)
            report(kind, bs, r, peak)
            rates[kind, bs] = r["n"] / r["total"]
    tr = {b: v for (k, b), v in rates.items() if k == "train"}
    inf = {b: v for (k, b), v in rates.items() if k == "inference"}
    b32 = tr.get(32, next(iter(tr.values())))
    print("\nsummary: train samples/s " + ", ".join(f"b{b} {v:.1f}" for b, v in tr.items())
          + "; inference " + ", ".join(f"b{b} {v:.1f}" for b, v in inf.items()))
    print(f"per-sample cost, train b{max(tr)} / b{min(tr)}: {tr[min(tr)] / tr[max(tr)]:.2f}; "
          f"inference b{max(inf)} / b{min(inf)}: {inf[min(inf)] / inf[max(inf)]:.2f}; "
          f"best inference / best train: {max(inf.values()) / max(tr.values()):.2f} (b32 train {b32:.1f})")


if __name__ == "__main__":
    main()
