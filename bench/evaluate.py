"""Peak memory and speed of ``mftraj evaluate --run`` on generated full-scale NGSIM recordings.

    python bench/evaluate.py                          # recordings of 60 s and 180 s (full-scale traffic)
    python bench/evaluate.py --quick                  # 30 s and 60 s: a few minutes
    python bench/evaluate.py --duration-s 900         # one whole 15-minute recording (~180,000 test samples)
    python bench/evaluate.py --old /tmp/old           # + an older checkout at the smallest size (its PYTHONPATH)
    python bench/evaluate.py --quick --predictions 6  # mftraj evaluate --predictions FILE instead (6 modes)
    python bench/evaluate.py --predictions 6 --argoverse2 5000,20000  # generated Argoverse 2 folders instead

Each size is one ``full``-preset recording (``mftraj synth ngsim RAW --preset full --recordings 1
--duration-s D``: the traffic density of a 15-minute NGSIM recording, cut to D seconds), preprocessed
with the defaults, with a short training run of a narrow model (``--width``; inference is most of
evaluate's time and grows with the width) so that evaluate has a checkpoint to score. Then
``python -m mftraj.cli evaluate OUT --run bench --split test`` runs as a child process: its wall
time, its CPU time and the system share of it (page faults of the allocator show there), its peak
RSS (``ru_maxrss`` of the child from ``wait4``, which is exact, not sampled), and
the test samples it scored per second (every predictor: the model and the three baselines; the
wall time includes start-up, the linear fits over the training split and the bootstraps).
Peak RSS should not grow with the recording: compare the sizes. With ``--old``, the older
checkout evaluates the smallest size in the same way (its bootstrap holds 10,000 x N indices).

``--predictions K`` scores a predictions file instead of the run: ``mftraj evaluate OUT
--predictions FILE --split test``, FILE holding every sample of the folder (all three splits, as
``mftraj predict`` of the recording writes it) with K modes, the run's trajectory and K - 1 copies
shifted by 0.5 m steps across the road, each at probability 1 / K (written once per size and
cached). Its reader keeps the scored rows only, a chunk of the file at a time; before, it held
the whole file.

``--argoverse2 N,M`` (with ``--predictions K``): generated Argoverse 2 folders of N and M scenarios
(``write_argoverse2``, seed 0, the generator's train/val/test shares; preprocessed with the
defaults) instead of NGSIM recordings, the val split scored (the test scenarios have no future),
and the file's K modes constant velocity and its copies shifted as above (no run is trained). Peak
RSS should stay flat with the folder: the (scene, agent) -> source id lookup holds one row per
sample, not the folder's tracks, and the reader's passes over the training split drop the mapped
pages they read past a budget (``ShardReader.release_bytes``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def prepare(work: Path, duration_s: float, width: int, train_minutes: float) -> Path:
    """Raw recording, preprocessed folder and a trained run ``bench`` for ``duration_s`` (cached in ``work``)."""
    from mftraj.config import ModelConfig, PreprocessConfig, TrainConfig
    from mftraj.model.reader import ShardReader
    from mftraj.model.train import run_train
    from mftraj.pipeline.stages.preprocess import run_preprocess
    from mftraj.pipeline.synth import PRESETS, run_synth

    tag = f"{duration_s:g}"
    raw, out = work / f"raw-{tag}", work / f"out-{tag}"
    if not (raw / ".done").exists():
        t0 = time.perf_counter()
        run_synth("ngsim", raw, dataclasses.replace(PRESETS["full"], n_recordings=1, duration_s=duration_s), layout="txt")
        (raw / ".done").write_text("")
        print(f"generated a {tag} s full-scale NGSIM recording in {time.perf_counter() - t0:.0f} s", flush=True)
    if not (out / "manifest.json").exists():
        t0 = time.perf_counter()
        run_preprocess("ngsim", raw, out, PreprocessConfig(), workers=1, progress=False)
        print(f"preprocessed it in {time.perf_counter() - t0:.0f} s", flush=True)
    if not (out / "runs" / "bench" / "best.pt").exists():
        model = ModelConfig(d_behavior=width, d_position=width, vrnn_hidden=width, vrnn_latent=4, n_heads=2, lin_k=4,
                            d_ff=2 * width, gn_groups=2, gcn_layers=1)
        run_train(out, model, TrainConfig(epochs=1, max_minutes=train_minutes), run="bench", device="cpu",
                  progress=False)
    counts = {s: len(ShardReader(out).indices(s)) for s in ("train", "val", "test")}
    print(f"{tag} s: samples {counts}", flush=True)
    return out


def prepare_argoverse2(work: Path, n: int) -> Path:
    """A generated Argoverse 2 folder of ``n`` scenarios, preprocessed (cached in ``work``)."""
    from mftraj.pipeline.stages.preprocess import run_preprocess
    from mftraj.pipeline.synth.argoverse2 import write_argoverse2

    raw, out = work / f"av2-raw-{n}", work / f"av2-out-{n}"
    if not (raw / ".done").exists():
        t0 = time.perf_counter()
        write_argoverse2(raw, n, seed=0)
        (raw / ".done").write_text("")
        print(f"generated {n} Argoverse 2 scenarios in {time.perf_counter() - t0:.0f} s", flush=True)
    if not (out / "manifest.json").exists():
        t0 = time.perf_counter()
        run_preprocess("argoverse2", raw, out, workers=1, progress=False)
        print(f"preprocessed them in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def cv_predictions_file(out: Path, k: int) -> Path:
    """Constant velocity and K - 1 copies shifted by 0.5 m steps, every sample of ``out``, streamed to a file."""
    import numpy as np

    from mftraj.flows.predict import write_predictions
    from mftraj.model.baselines import predict_cv
    from mftraj.model.reader import ShardReader

    path = out / f"bench-cv-predictions-k{k}.parquet"
    if not path.exists():
        reader = ShardReader(out)
        shift = np.zeros((1, k, 1, 2))
        shift[0, :, 0, 1] = 0.5 * np.arange(k)

        def predict(batch):
            pred = predict_cv({**batch, "future_steps": reader.protocol.future})
            return pred[:, :1] + shift, np.full((len(pred), k), 1.0 / k)

        res = write_predictions(reader, predict, path)
        print(f"wrote {res.rows:,} rows of {res.targets:,} samples to {path}", flush=True)
    return path


def predictions_file(out: Path, k: int) -> Path:
    """The run's predictions of every sample of ``out`` as K modes (see the module's text), streamed to a file."""
    import numpy as np
    import torch

    from mftraj.flows.predict import write_predictions
    from mftraj.model.reader import ShardReader
    from mftraj.model.train import load_run, model_predictor

    path = out / f"bench-predictions-k{k}.parquet"
    if not path.exists():
        model, ck = load_run(out, "bench", "best")
        one = model_predictor(model, torch.device("cpu"), probabilities=True)
        shift = np.zeros((1, k, 1, 2))
        shift[0, :, 0, 1] = 0.5 * np.arange(k)

        def predict(batch):
            pred, _ = one(batch)
            return pred[:, :1] + shift, np.full((len(pred), k), 1.0 / k)

        res = write_predictions(ShardReader(out, feature_stats=ck["feature_stats"]), predict, path)
        print(f"wrote {res.rows:,} rows of {res.targets:,} samples to {path}", flush=True)
    return path


# runs argv[2:], then writes its ru_maxrss (KB), user and system CPU seconds to argv[1]
SHIM = ("import os, sys; pid = os.posix_spawn(sys.argv[2], sys.argv[2:], os.environ); _, st, ru = os.wait4(pid, 0); "
        "open(sys.argv[1], 'w').write(f'{ru.ru_maxrss} {ru.ru_utime} {ru.ru_stime}'); "
        "sys.exit(os.waitstatus_to_exitcode(st))")


def evaluate(out: Path, pythonpath: str | None, name: str, predictions: Path | None = None, split: str = "test") -> dict:
    """``mftraj evaluate OUT --run bench --split test`` (or ``--predictions FILE``) in a child: wall s,
    peak RSS (bytes), samples scored."""
    env = {**os.environ, **({"PYTHONPATH": pythonpath} if pythonpath else {})}
    what = ["--predictions", str(predictions)] if predictions else ["--run", "bench"]
    cmd = [sys.executable, "-m", "mftraj.cli", "evaluate", str(out), *what, "--split", split,
           "--name", name, "--no-progress", *([] if predictions else ["--device", "cpu"])]
    t0 = time.perf_counter()
    rss = out / f"{name}.rusage"
    with open(out / f"{name}.log", "w") as log:
        # through a small shim: Linux carries the forking process's RSS high-water mark into a child
        # across exec, so forked from this (large) process the child's ru_maxrss read as this one's
        proc = subprocess.Popen([sys.executable, "-c", SHIM, str(rss), *cmd], env=env, stdout=log,
                                stderr=subprocess.STDOUT)
        proc.wait()
    wall = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"{' '.join(cmd)} failed; see {out / f'{name}.log'}")
    ru = dict(zip(("maxrss", "utime", "stime"), map(float, rss.read_text().split())))
    m = json.loads((out / "eval" / name / "metrics.json").read_text())
    return {"wall_s": wall, "peak_rss": ru["maxrss"] * 1024, "cpu_s": ru["utime"] + ru["stime"], "sys_s": ru["stime"],
            "n": m["n_samples"], "minFDE": m["minFDE"], "vs_linear": m["vs_linear_minFDE"]["ci95"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", default=None, help="recording lengths, comma-separated (default 60,180)")
    ap.add_argument("--quick", action="store_true", help="recordings of 30 s and 60 s")
    ap.add_argument("--width", type=int, default=16, help="the model's widths (d_behavior, d_position, vrnn_hidden)")
    ap.add_argument("--train-minutes", type=float, default=0.5, help="training budget of each size's run")
    ap.add_argument("--old", default=None, help="PYTHONPATH of an older checkout, run at the smallest size")
    ap.add_argument("--predictions", type=int, default=None, metavar="K",
                    help="score a predictions file of K modes instead of the run (see above)")
    ap.add_argument("--argoverse2", default=None, metavar="N,M",
                    help="with --predictions: generated Argoverse 2 folders of these many scenarios (see above)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "mftraj-bench-evaluate")
    args = ap.parse_args()
    if args.argoverse2:
        if not args.predictions:
            sys.exit("--argoverse2 needs --predictions K")
        args.work.mkdir(parents=True, exist_ok=True)
        rows = []
        for i, n in enumerate(int(v) for v in args.argoverse2.split(",")):
            out = prepare_argoverse2(args.work, n)
            pred = cv_predictions_file(out, args.predictions)
            rows.append((f"{n:,} scenarios, this checkout", evaluate(out, None, "bench-new", pred, split="val")))
            print(rows[-1], flush=True)
            if args.old and i == 0:
                rows.append((f"{n:,} scenarios, older checkout", evaluate(out, args.old, "bench-old", pred, split="val")))
                print(rows[-1], flush=True)
        print(f"\nmftraj evaluate --predictions (a file of {args.predictions} modes) on generated Argoverse 2, val split:")
        print(f"  {'folder':<34} {'val samples':>11} {'wall s':>8} {'CPU s':>8} {'peak RSS':>10}")
        for label, r in rows:
            print(f"  {label:<34} {r['n']:>11,} {r['wall_s']:>8.1f} {r['cpu_s']:>8.1f} {r['peak_rss'] / 2**30:>8.2f} GB")
        return
    sizes = [float(s) for s in (args.duration_s or ("30,60" if args.quick else "60,180")).split(",")]
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, d in enumerate(sizes):
        out = prepare(args.work, d, args.width, args.train_minutes)
        pred = predictions_file(out, args.predictions) if args.predictions else None
        rows.append((f"{d:g} s, this checkout", evaluate(out, None, "bench-new", pred)))
        print(rows[-1], flush=True)
        if args.old and i == 0:
            rows.append((f"{d:g} s, older checkout", evaluate(out, args.old, "bench-old", pred)))
            print(rows[-1], flush=True)
    what = f"--predictions (a file of {args.predictions} modes)" if args.predictions else f"--run (width {args.width})"
    print(f"\nmftraj evaluate {what} on one generated full-scale NGSIM recording, test split:")
    print(f"  {'recording':<26} {'test samples':>12} {'wall s':>8} {'CPU s':>8} {'system':>7} {'samples/s':>10} {'peak RSS':>10}  "
          "minFDE, linear edge 95 % interval")
    for label, r in rows:
        print(f"  {label:<26} {r['n']:>12,} {r['wall_s']:>8.1f} {r['cpu_s']:>8.1f} {100 * r['sys_s'] / r['cpu_s']:>6.1f}% "
              f"{r['n'] / r['wall_s']:>10.1f} "
              f"{r['peak_rss'] / 2**30:>8.2f} GB  {r['minFDE']:.3f} m, [{r['vs_linear'][0]:+.3f}, {r['vs_linear'][1]:+.3f}]")


if __name__ == "__main__":
    main()
