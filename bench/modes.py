"""What a K > 1 run's score head costs: minFDE of each mode index alone, of the most probable mode and of the best of K.

The single-guess metrics score the most probable mode; with ``--anchor-weight`` > 0, mode 0 (the
anchor) is regressed on every sample as a K = 1 model's one mode is. This prints, on a split of
the run's folder and by ``mftraj.model.metrics``' rules (the samples whose last future step is
observed, FDE at that step), the minFDE of every mode index answered alone, of the most probable
mode and of the best of K, and the top-1 hit rate: how far the score head's pick is from always
answering with one fixed mode. Last, brier-minFDE's probability term, (1 - p)^2 with p the FDE-best
mode's probability, beside the same term for constant probabilities (each mode's share of the
winners on the split): how much the head knows, sample by sample, about which mode wins; and the
probabilities' calibration: the mean probability of the most probable mode beside the top-1 hit
rate, and the expected calibration error over every (sample, mode) probability
(``mftraj.model.metrics.calibration_error``, ``ece_k6`` of ``mftraj evaluate``); and the term of the
same probabilities read for brier-minFDE (``mftraj.model.metrics.brier_optimal``, ``mftraj evaluate
--probabilities brier``).

Usage::

    python bench/modes.py OUT_DIR RUN [--split val] [--checkpoint last] [--probe]

``--probe`` asks whether the winner can be told from what the head could read: a multinomial
logistic regression (L2 weight 1e-3, fitted by LBFGS on the training split's scored samples) from
the score head's input (the target's context) and every mode's points at steps 10, 20 and 30 to the
FDE-best mode, scored on the split by the same probability term; the same with the target's own
observed history added (positions, its last five displacements, the step mask: what the context
might have lost); and constant probabilities fitted on the training split's winners (a head that
answers every sample alike without seeing the scored split, where the constant above has seen it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from mftraj.model.metrics import brier_optimal, calibration_bins, calibration_error, l2_errors, ranked_per_sample
from mftraj.model.reader import ShardReader
from mftraj.model.train import load_run, model_predictor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("run")
    ap.add_argument("--split", default="val")
    ap.add_argument("--checkpoint", default="last")
    ap.add_argument("--probe", action="store_true", help="also fit a logistic head on the training split (see above)")
    args = ap.parse_args()
    model, ck = load_run(args.out_dir, args.run, args.checkpoint)
    reader = ShardReader(args.out_dir, feature_stats=ck["feature_stats"])  # the checkpoint's standardisation
    idx = reader.indices(args.split)
    predict = model_predictor(model, torch.device("cpu"), probabilities=True)
    alone, top, best, hit, probs = [], [], [], [], []  # per scored sample: not [N, K, F] errors
    for i in range(0, len(idx), 256):
        b = reader.batch(idx[i:i + 256])
        pred, prob = predict(b)
        err, mask = l2_errors(pred, b["fut"]), b["fut_mask"]
        k = err.shape[1]
        alone.append(err[mask[:, -1], :, -1])
        top.append(ranked_per_sample(err, prob, mask, 1)["fde"])
        ranked = ranked_per_sample(err, prob, mask, k)
        best.append(ranked["fde"])
        hit.append(ranked["hit"])
        probs.append(prob[mask[:, -1]])
    alone, probs = np.concatenate(alone), np.concatenate(probs)
    picked, winner = probs.argmax(1), alone.argmin(1)  # winner: the FDE-best mode, read by brier-minFDE
    k = alone.shape[1]
    print(f"{args.run} ({args.checkpoint}), {args.split} split, {len(alone)} scored samples, K = {k}")
    for m in range(k):
        print(f"  mode {m} alone          minFDE {alone[:, m].mean():6.3f} m   "
              f"most probable on {np.mean(picked == m):6.1%}")
    print(f"  most probable mode    minFDE {np.concatenate(top).mean():6.3f} m")
    print(f"  best of K             minFDE {np.concatenate(best).mean():6.3f} m")
    print(f"  top-1 hit rate        {np.concatenate(hit).mean():.1%}")
    # brier-minFDE = minFDE_kK + this term; beside it the term of a head that answers every sample
    # with the same probabilities, each mode's share of the winners on this split (fitted on it)
    constant = brier_term(shares(winner, k), winner)
    print(f"  brier term (1 - p)^2  {brier_term(probs, winner):.3f}   "
          f"with each mode's share of the winners as constant probabilities {constant:.3f}")
    print(f"  calibration           mean top-1 probability {probs.max(1).mean():.3f} (hit rate above); "
          f"expected calibration error {calibration_error(calibration_bins(probs, winner)):.3f}")
    sharp = brier_optimal(probs)
    print(f"  read for brier-minFDE (1 - p)^2 {brier_term(sharp, winner):.3f}, expected calibration "
          f"error {calibration_error(calibration_bins(sharp, winner)):.3f}")

    if args.probe:
        train = probe_inputs(model, reader, reader.indices("train"))
        split = probe_inputs(model, reader, idx)
        print(f"  constant probabilities, each mode's share of the winners on the training split: "
              f"(1 - p)^2 {brier_term(shares(train[1], k), split[1]):.3f} on this split")
        for name, n in (("the context and the modes' points", 2), ("them and the target's own history", 3)):
            tx, sx = (np.concatenate(x[0][:n], 1) for x in (train, split))
            p_train, p_split = logistic_probe((tx, train[1]), (sx, split[1]), k)
            print(f"  probe: a logistic head on {name}, fitted on {len(train[1])} training samples: "
                  f"(1 - p)^2 {brier_term(p_split, split[1]):.3f} on this split, "
                  f"{brier_term(p_train, train[1]):.3f} on the training one")


def brier_term(probs: np.ndarray, winner: np.ndarray) -> float:
    """brier-minFDE's probability term, the mean of (1 - p)^2 with p the winner's probability; ``probs``
    [N, K] or one row [K] given to every sample."""
    p = np.broadcast_to(probs, (len(winner), probs.shape[-1]))
    return float(np.mean((1 - p[np.arange(len(winner)), winner]) ** 2))


def shares(winner: np.ndarray, k: int) -> np.ndarray:
    """Each mode's share of the winners [K]: the constant probabilities that know only that."""
    return np.bincount(winner, minlength=k) / len(winner)


def probe_inputs(model, reader, idx: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Per scored sample: [the score head's input, the modes' points at steps 10/20/30, the target's own
    history (positions, last five displacements, step mask)]; its FDE-best mode."""
    seen = {}
    hook = model.score.register_forward_pre_hook(lambda mod, a: seen.__setitem__("ctx", a[0].detach().float()))
    parts, ws = [], []
    with torch.inference_mode():
        for i in range(0, len(idx), 256):
            b = reader.batch(idx[i:i + 256])
            pred = model(b, losses=False)["pred"].float().numpy()
            m = b["fut_mask"][:, -1]
            steps = pred[m][:, :, [9, 19, 29]].reshape(int(m.sum()), -1)
            seen_at = b["mask"][:, 0][m]
            own = np.where(seen_at[..., None], b["hist"][:, 0][m], 0.0)  # [n, H, 2]
            hist = np.concatenate([own.reshape(len(own), -1), np.diff(own, axis=1)[:, -5:].reshape(len(own), -1),
                                   seen_at], 1)
            parts.append((seen["ctx"].numpy()[m], steps, hist))
            ws.append(l2_errors(pred, b["fut"])[m, :, -1].argmin(1))
    hook.remove()
    return [np.concatenate(x) for x in zip(*parts)], np.concatenate(ws)


def logistic_probe(train: tuple, split: tuple, k: int, l2: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Probabilities of a multinomial logistic regression fitted on ``train`` (standardised inputs)."""
    (xt, wt), (xs, _) = train, split
    mu, sd = xt.mean(0), xt.std(0) + 1e-6
    xt, xs = (torch.tensor((x - mu) / sd, dtype=torch.float64) for x in (xt, xs))
    lin = torch.nn.Linear(xt.shape[1], k).double()
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=300, line_search_fn="strong_wolfe")
    y = torch.as_tensor(wt)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(lin(xt), y) + l2 * lin.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return torch.softmax(lin(xt), -1).numpy(), torch.softmax(lin(xs), -1).numpy()


if __name__ == "__main__":
    main()
