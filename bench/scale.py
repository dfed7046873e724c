"""One machine at size: ``mftraj preprocess`` on growing Argoverse 1 folders and full-scale NGSIM, then the reader and the trainer.

    python bench/scale.py                 # the sizes below (tens of minutes on 2 cores)
    python bench/scale.py --quick         # small sizes, under two minutes
    python bench/scale.py --sizes 2000,20000,60000 --ngsim 2 --base 0
    python bench/scale.py --real ../shared/data/argoverse1 --sizes 2400,12000,36000 --ngsim 0


Argoverse 1 folders come from ``mftraj.pipeline.synth.highway`` (``run_synth("argoverse1", ...)``). Generating
a scenario costs about as much CPU as preprocessing it, so by default ``--base`` scenarios are
generated once and each larger folder holds hard links to them under new names
(``r01-<id>.csv``, ...): every file is parsed, hashed and processed like a distinct scenario,
with the traffic statistics of the base set. ``--base 0`` generates every size from scratch
(distinct traffic, much longer). ``--real DIR`` links the real Argoverse 1 CSVs of ``DIR``
instead (each file holds only its own scenario, so a renamed link is a distinct scenario with
real traffic and real tracking noise). NGSIM recordings are the ``full`` preset (15 min, ~2,000
vehicles each).

Each ``mftraj preprocess`` runs as a child process with the default workers (one per core); its
wall time, the CPU seconds of its process tree (user + system, from psutil) and the peak of
the tree's summed RSS (sampled every 0.1 s) are printed with the bytes on disk per stage.
Then, on the largest Argoverse folder: the first build of the reader arrays, training steps at
batch 32 (reader + forward + backward + Adam, the trainer's step) with the RSS before and after,
and inference (``model_predictor`` at ``evaluate``'s batch of 256) on the samples those timed
steps trained on, so the inference / training ratio compares like with like (a sample costs what
its agents cost, and the bucketed steps hold samples of one size).
The machine may be shared: CPU seconds beside wall seconds tell waiting from working.
The last two lines project the full datasets from the largest size's time per unit.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import psutil

FULL_ARGOVERSE = 205_942 + 39_472 + 78_143  # Argoverse 1.1's train + val + test: 323,557
FULL_NGSIM = 6
STAGE_FOLDERS = ("parsed", "tracks", "features", "samples")


def tree_rss(proc: psutil.Process) -> int:
    """Summed RSS (bytes) of ``proc`` and its live descendants."""
    rss = 0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            rss += p.memory_info().rss
        except psutil.Error:
            pass
    return rss


def run_measured(cmd: list[str], log: Path) -> dict:
    """Run ``cmd``: its wall time, the peak summed RSS of its process tree, and the tree's CPU seconds.

    The CPU seconds are the child's rusage from ``wait4``, which includes every descendant it
    waited for (the preprocess workers), so workers that exit between two samples still count.
    """
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
        ps = psutil.Process(proc.pid)
        peak = 0
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            peak = max(peak, tree_rss(ps))
            time.sleep(0.1)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        sys.exit(f"{' '.join(cmd)} failed ({proc.returncode}); see {log}")
    return {"wall_s": wall, "peak_rss": peak, "cpu_s": ru.ru_utime + ru.ru_stime}


def stage_bytes(out: Path) -> dict[str, int]:
    return {st: sum(p.stat().st_size for p in (out / st).glob("*.parquet")) for st in STAGE_FOLDERS}


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def make_argoverse(work: Path, sizes: list[int], base: int, seed: int, real: Path | None = None) -> dict[int, Path]:
    from mftraj.pipeline.synth import PRESETS, run_synth

    folders = {}
    if base or real:
        src = real if real else work / f"argoverse-base-{base}"
        if not real and not (src / ".done").exists():
            shutil.rmtree(src, ignore_errors=True)
            t0 = time.perf_counter()
            run_synth("argoverse1", src, _replace(PRESETS["small"], n_scenarios=base, seed=seed))
            (src / ".done").write_text(f"{time.perf_counter() - t0:.1f}\n")
            print(f"generated {base} Argoverse 1 scenarios in {time.perf_counter() - t0:.1f} s", flush=True)
        files = sorted(p for p in src.glob("*.csv"))
        for n in sizes:
            dst = work / (f"argoverse-real-{n}" if real else f"argoverse-{n}")
            if not (dst / ".done").exists():
                shutil.rmtree(dst, ignore_errors=True)
                dst.mkdir(parents=True)
                for i in range(n):
                    rep, f = divmod(i, len(files))
                    os.link(files[f], dst / (files[f].name if rep == 0 else f"r{rep:02d}-{files[f].name}"))
                (dst / ".done").write_text("")
            folders[n] = dst
    else:
        for n in sizes:
            dst = work / f"argoverse-{n}"
            if not (dst / ".done").exists():
                shutil.rmtree(dst, ignore_errors=True)
                t0 = time.perf_counter()
                run_synth("argoverse1", dst, _replace(PRESETS["small"], n_scenarios=n, seed=seed))
                (dst / ".done").write_text("")
                print(f"generated {n} Argoverse 1 scenarios in {time.perf_counter() - t0:.1f} s", flush=True)
            folders[n] = dst
    return folders


def make_ngsim(work: Path, n: int, preset: str, seed: int) -> Path:
    from mftraj.pipeline.synth import PRESETS, run_synth

    dst = work / f"ngsim-{preset}-{n}"
    if not (dst / ".done").exists():
        shutil.rmtree(dst, ignore_errors=True)
        t0 = time.perf_counter()
        run_synth("ngsim", dst, _replace(PRESETS[preset], n_recordings=n, seed=seed))
        (dst / ".done").write_text("")
        print(f"generated {n} NGSIM recording(s) ({preset}) in {time.perf_counter() - t0:.1f} s", flush=True)
    return dst


def _replace(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)


def preprocess(dataset: str, raw: Path, out: Path, extra: list[str]) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "mftraj.cli", "preprocess", dataset, str(raw), str(out), *extra]
    r = run_measured(cmd, out.with_suffix(".log"))
    r["bytes"] = stage_bytes(out)
    return r


TRAIN_SCRIPT = r"""
import json, sys, time, resource
import numpy as np, psutil, torch
from pathlib import Path
from mftraj.model.model import MFTraj
from mftraj.model.reader import ShardReader
from mftraj.model.data import epoch_order
from mftraj.model.train import adam, fitted_model_config, model_predictor, to_torch

out, steps, n_inf = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
me = psutil.Process()
t0 = time.perf_counter(); c0 = time.process_time()
reader = ShardReader(out)
build = time.perf_counter() - t0; build_cpu = time.process_time() - c0
idx = reader.indices("train")
n_agents = reader.n_agents()
torch.manual_seed(0)
model = MFTraj(fitted_model_config(None, reader))
opt = adam(model, 1e-3)
bs = 32
order = epoch_order(idx, n_agents[idx], bs, seed=0, epoch=0)
steps = min(steps, len(order) // bs - 1)
rss, n, total = [], 0, 0.0
for s in range(steps + 1):  # step 0 warms up
    t = time.perf_counter()
    batch = to_torch(reader.batch(order[s * bs:(s + 1) * bs]), torch.device("cpu"))
    loss, _ = model.loss(batch, model(batch))
    opt.zero_grad(set_to_none=True); loss.backward(); opt.step()
    if s:
        total += time.perf_counter() - t; n += len(batch["index"])
    mi = me.memory_info()
    rss.append((mi.rss, mi.rss - mi.shared))  # all resident pages; those not backed by a file (heap)
marks = sorted({1, len(rss) // 4, len(rss) // 2, 3 * len(rss) // 4, len(rss)} - {0})
pred = model_predictor(model, torch.device("cpu"))
seen = order[bs:(steps + 1) * bs][:n_inf]  # the samples of the timed training steps
pred({k: v for k, v in reader.batch(order[:32]).items() if k not in ("fut", "fut_mask")})  # warm-up
t = time.perf_counter(); c = time.process_time(); m = 0
for b in reader.batches(seen, 256):
    pred({k: v for k, v in b.items() if k not in ("fut", "fut_mask")}); m += len(b["index"])
inf = time.perf_counter() - t; inf_cpu = time.process_time() - c
print(json.dumps({"samples": reader.n_samples, "train_samples": len(idx), "build_s": build, "build_cpu_s": build_cpu,
                  "train_sps": n / total, "steps": steps, "rss_first_mb": rss[0][0] / 2**20, "rss_last_mb": rss[-1][0] / 2**20,
                  "rss_max_mb": max(r for r, _ in rss) / 2**20, "anon_first_mb": rss[0][1] / 2**20,
                  "anon_last_mb": rss[-1][1] / 2**20,
                  "anon_at_mb": {m - 1: rss[m - 1][1] / 2**20 for m in marks}, "infer_sps": m / inf, "infer_n": m,
                  "agents_per_sample": float(n_agents[seen].mean()), "infer_cpu_per_wall": inf_cpu / inf,
                  "torch_threads": torch.get_num_threads(),
                  "reader_bytes": sum(p.stat().st_size for p in (out / "reader").rglob("*") if p.is_file())}))
"""


def train_and_infer(out: Path, steps: int, n_inf: int) -> dict:
    shutil.rmtree(out / "reader", ignore_errors=True)
    r = subprocess.run([sys.executable, "-c", TRAIN_SCRIPT, str(out), str(steps), str(n_inf)],
                       capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"reader/trainer failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def mb(b: float) -> str:
    return f"{b / 1e6:,.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, under two minutes")
    ap.add_argument("--sizes", default=None, help="Argoverse 1 scenarios per folder (default 2000,20000,60000)")
    ap.add_argument("--real", type=Path, default=None,
                    help="a folder of real Argoverse 1 CSVs, linked instead of generated scenarios")
    ap.add_argument("--base", type=int, default=None,
                    help="scenarios generated once and linked into every size (0: generate each size)")
    ap.add_argument("--ngsim", type=int, default=None, help="full-scale NGSIM recordings (default 1; quick 1 small)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mftraj-scale"), help="raw and output folders")
    ap.add_argument("--steps", type=int, default=None, help="training steps timed (default 40; quick 8)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t_start = time.perf_counter()
    sizes = [int(s) for s in (args.sizes or ("200,400,800" if args.quick else "2000,20000,60000")).split(",")]
    base = args.base if args.base is not None else (200 if args.quick else 1000)
    n_ngsim = args.ngsim if args.ngsim is not None else 1
    steps = args.steps or (8 if args.quick else 40)
    args.work.mkdir(parents=True, exist_ok=True)

    folders = make_argoverse(args.work, sizes, base, args.seed, args.real)
    rows = []
    for n in sizes:
        # 80 / 10 / 10 by name order: the synthetic folders have no train/val/test sub-folders
        split = ["--split", "ordered", "--split-counts", f"{n * 8 // 10},{n // 10}"]
        r = preprocess("argoverse1", folders[n], args.work / f"out-argoverse-{'real-' if args.real else ''}{n}", split)
        r.update(n=n, raw=folder_bytes(folders[n]))
        rows.append(r)
        print(f"argoverse1 {n}: {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s cpu, peak RSS {mb(r['peak_rss'])} MB",
              flush=True)
    ngsim = None
    if n_ngsim:
        raw = make_ngsim(args.work, n_ngsim, "small" if args.quick else "full", args.seed)
        ngsim = preprocess("ngsim", raw, args.work / f"out-ngsim-{n_ngsim}", [])
        ngsim.update(n=n_ngsim, raw=folder_bytes(raw))
    tag = "real-" if args.real else ""
    largest = args.work / f"out-argoverse-{tag}{sizes[-1]}"
    tr = train_and_infer(largest, steps, 512 if args.quick else 2048)
    # the same steps on the smallest folder: the trainer's memory must not grow with the folder
    tr0 = train_and_infer(args.work / f"out-argoverse-{tag}{sizes[0]}", steps, 512 if args.quick else 2048)

    ncpu = os.cpu_count()
    print()
    print(f"machine: {ncpu} cores, {psutil.virtual_memory().total / 2**30:.0f} GiB; load average now "
          f"{os.getloadavg()[0]:.1f}; base "
          + (f"{len(list(args.real.glob('*.csv')))} real scenarios of {args.real}" if args.real
             else f"{base or 'none (each size generated)'}"))
    head = (f"{'dataset':<11}{'size':>8}{'wall s':>9}{'cpu s':>9}{'s/1k wall':>11}{'s/1k cpu':>10}{'peak RSS MB':>13}"
            f"{'raw MB':>9}" + "".join(f"{st + ' MB':>13}" for st in STAGE_FOLDERS))
    print(head)
    for r in rows + ([ngsim] if ngsim else []):
        per = 1000 / r["n"] if r is not ngsim else 1.0
        print(f"{'argoverse1' if r is not ngsim else 'ngsim':<11}{r['n']:>8}{r['wall_s']:9.1f}{r['cpu_s']:9.1f}"
              f"{r['wall_s'] * per:11.2f}{r['cpu_s'] * per:10.2f}{mb(r['peak_rss']):>13}{mb(r['raw']):>9}"
              + "".join(f"{mb(r['bytes'][st]):>13}" for st in STAGE_FOLDERS))
    if ngsim:
        print("(ngsim: size = recordings, s/1k = per recording)")
    per_k = [r["wall_s"] / r["n"] * 1000 for r in rows]
    cpu_k = [r["cpu_s"] / r["n"] * 1000 for r in rows]
    rss = [r["peak_rss"] for r in rows]
    print(f"time per 1,000 scenarios, largest vs smallest: wall {100 * (per_k[-1] / per_k[0] - 1):+.1f} %, "
          f"cpu {100 * (cpu_k[-1] / cpu_k[0] - 1):+.1f} % (target within 15 %)")
    print(f"peak RSS, largest vs smallest: {100 * (rss[-1] / rss[0] - 1):+.1f} % (target within 20 %)")
    print(f"reader on {sizes[-1]} scenarios ({tr['samples']} samples): first build {tr['build_s']:.1f} s "
          f"({tr['build_cpu_s']:.1f} s cpu), arrays {mb(tr['reader_bytes'])} MB")
    print(f"training (batch 32, {tr['steps']} steps, torch threads {tr['torch_threads']}): {tr['train_sps']:.1f} samples/s; "
          f"RSS {tr['rss_first_mb']:.0f} MB after the first step, {tr['rss_last_mb']:.0f} MB after the last "
          f"(max {tr['rss_max_mb']:.0f} MB); of which not file-backed (heap; the rest is pages of the "
          f"memory-mapped reader arrays, which the kernel drops under pressure): {tr['anon_first_mb']:.0f} MB "
          f"-> {tr['anon_last_mb']:.0f} MB")
    print("  heap by step: " + ", ".join(f"{s}: {v:.0f} MB" for s, v in tr["anon_at_mb"].items()))
    print(f"the same on {sizes[0]} scenarios: RSS {tr0['rss_first_mb']:.0f} -> {tr0['rss_last_mb']:.0f} MB, "
          f"not file-backed {tr0['anon_first_mb']:.0f} -> {tr0['anon_last_mb']:.0f} MB; heap after the last step, "
          f"largest vs smallest folder: {100 * (tr['anon_last_mb'] / tr0['anon_last_mb'] - 1):+.1f} %")
    print(f"inference (batch 256, the {tr['infer_n']} samples of the timed training steps, "
          f"{tr['agents_per_sample']:.1f} agents each): {tr['infer_sps']:.1f} samples/s = "
          f"{tr['infer_sps'] / tr['train_sps']:.1f}x training (target >= 3x)")
    # Projection from the largest size: wall time per scenario on this machine as it was loaded,
    # and the CPU-bound bound (CPU seconds spread over every core) for an idle machine.
    big = rows[-1]
    proj_wall = big["wall_s"] / big["n"] * FULL_ARGOVERSE / 3600
    proj_cpu = big["cpu_s"] / big["n"] * FULL_ARGOVERSE / ncpu / 3600
    print(f"(Argoverse 1 from the wall time as measured: {proj_wall:.2f} h; from CPU time over {ncpu} cores: "
          f"{proj_cpu:.2f} h)")
    print(f"projected full Argoverse 1 ({FULL_ARGOVERSE:,} scenarios): {proj_wall:.2f} h")
    if ngsim:
        scale = FULL_NGSIM / ngsim["n"] * (1.0 if not args.quick else float("nan"))
        label = f"{ngsim['wall_s'] * scale / 60:.1f} min" if not args.quick else "n/a in --quick (small preset)"
        print(f"projected full NGSIM ({FULL_NGSIM} recordings): {label}")
    print(f"(this run: {time.perf_counter() - t_start:.0f} s in all)", file=sys.stderr)


if __name__ == "__main__":
    main()
