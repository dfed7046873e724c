"""What a K > 1 run's score head costs: minFDE of each mode index alone, of the most probable mode and of the best of K.

The single-guess metrics score the most probable mode; with ``--anchor-weight`` > 0, mode 0 (the
anchor) is regressed on every sample as a K = 1 model's one mode is. This prints, on a split of
the run's folder, the FDE (at each sample's last observed future step) of every mode index
answered alone, of the most probable mode and of the best of K, and the top-1 hit rate: how far
the score head's pick is from always answering with one fixed mode.

Usage::

    python bench/modes.py OUT_DIR RUN [--split val] [--checkpoint last]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from mftraj.model.reader import ShardReader
from mftraj.model.train import load_run, model_predictor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("run")
    ap.add_argument("--split", default="val")
    ap.add_argument("--checkpoint", default="last")
    args = ap.parse_args()
    model, ck = load_run(args.out_dir, args.run, args.checkpoint)
    reader = ShardReader(args.out_dir, feature_stats=ck["feature_stats"])  # the checkpoint's standardisation
    idx = reader.indices(args.split)
    predict = model_predictor(model, torch.device("cpu"), probabilities=True)
    dists, tops = [], []
    for i in range(0, len(idx), 64):
        b = reader.batch(idx[i:i + 64])
        pred, prob = predict(b)
        fm = b["fut_mask"]
        seen = fm.any(1)
        last = fm.shape[1] - 1 - np.argmax(fm[:, ::-1], axis=1)
        rows = np.arange(len(last))
        d = np.linalg.norm(pred[rows, :, last] - b["fut"][rows, last][:, None], axis=-1)  # [B, K]
        dists.append(d[seen])
        tops.append(prob.argmax(1)[seen])
    d, top = np.concatenate(dists), np.concatenate(tops)
    rows = np.arange(len(d))
    print(f"{args.run} ({args.checkpoint}), {args.split} split, {len(d)} samples with an observed future, K = {d.shape[1]}")
    for k in range(d.shape[1]):
        print(f"  mode {k} alone          minFDE {d[:, k].mean():6.3f} m   most probable on {np.mean(top == k):6.1%}")
    print(f"  most probable mode    minFDE {d[rows, top].mean():.3f} m")
    print(f"  best of K             minFDE {d.min(1).mean():.3f} m")
    print(f"  top-1 hit rate        {np.mean(top == d.argmin(1)):.1%}")


if __name__ == "__main__":
    main()
