"""Where the centrality kernels spend their time on Argoverse 2 frames: microseconds per frame by measure.

Preprocesses generated Argoverse 2 scenarios (``synth argoverse2``) in this process, keeps the
arrays the kernels were given (the dynamic agents observed at each frame, grouped by frame), then
times on one thread, CPU seconds (``time.process_time``), best of three:

- the whole kernel, ``compute_frame_centralities``;
- one numba driver per part, each building every frame's graph and components and then running
  only that part on every component: graph and components alone, the Perron pair (Lanczos and
  inverse iteration), power (the Chebyshev series), Katz (the envelope Cholesky), closeness and
  betweenness (Brandes, bucket queue). A part's own cost is its line minus the graph line;
- the exact dense alternative for the Perron pair, LAPACK ``eigh`` of each component's dense A
  (``eigvalsh`` beside it, the eigenvalues alone), printed as a ratio against the Lanczos part.

It also prints how many components of each size the frames hold (the kernels' cost sits in the
components of 10-40 agents), and, last, the power series over whole rows of T_j against the same
series over each row's band of reachable columns, on generated components of 16-200 agents
(a 60 m patch, and a road of 4 m per agent): why ``POWER_FULL_ROWS`` is 64.

Usage::

    python bench/kernels.py [--scenarios 200] [--frames history|all]

Side by side with an older checkout on the same frames (every frame, as before features version 3),
this script on both: ``PYTHONPATH=OLD_PP python bench/kernels.py --frames all`` and
``python bench/kernels.py --frames all``; per scenario, this checkout's default (``--frames
history``) is what a preprocess costs now.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from mftraj.config import WEIGHTINGS, FeaturesConfig  # noqa: E402
from mftraj.pipeline import features, kernels  # noqa: E402
from mftraj.pipeline.kernels.graph import _build_graph, _components, _local_graph  # noqa: E402
from mftraj.pipeline.kernels.paths import _paths  # noqa: E402
from mftraj.pipeline.kernels.spectral import (  # noqa: E402
    POWER_FULL_ROWS,
    _cheb_banded,
    _cheb_full_rows,
    _dense,
    _katz,
    _normalised,
    _perron_sparse,
    _power_cheb,
)
from mftraj.pipeline.stages.preprocess import run_preprocess  # noqa: E402
from mftraj.pipeline.synth.argoverse2 import write_argoverse2  # noqa: E402

PARTS = ["graph and components", "Perron pair (Lanczos)", "power (Chebyshev)", "Katz (Cholesky)",
         "closeness + betweenness", "Perron pair, dense eigh", "eigenvalues, dense eigvalsh"]


def kernel_inputs(n_scenarios: int, frames: str = "history") -> tuple[np.ndarray, np.ndarray]:
    """(positions, frame offsets) the kernels get in a preprocess of ``n_scenarios`` generated scenarios,
    of the frames up to t (``frames="history"``, the default since features version 3) or of all."""
    from mftraj.config import PreprocessConfig

    if "frames" in FeaturesConfig.__dataclass_fields__:
        cfg = PreprocessConfig(features=FeaturesConfig(frames=frames))
    elif frames == "all":  # a checkout before features version 3 (bench/compare.sh): every frame
        cfg = PreprocessConfig()
    else:
        raise SystemExit("this checkout computes the features of every frame: run it with --frames all")
    seen = []
    real = features._centralities

    def keep(positions, offsets, cfg):
        seen.append((positions.copy(), offsets.copy()))
        return real(positions, offsets, cfg)

    features._centralities = keep
    try:
        with tempfile.TemporaryDirectory() as tmp:
            write_argoverse2(Path(tmp) / "raw", n_scenarios, seed=0)
            run_preprocess("argoverse2", Path(tmp) / "raw", Path(tmp) / "out", cfg, workers=1, progress=False)
    finally:
        features._centralities = real
    pos = np.concatenate([p for p, _ in seen])
    starts, base = [], 0
    for p, o in seen:
        starts.append(o[:-1] + base)
        base += len(p)
    return pos, np.append(np.concatenate(starts), base).astype(np.int64)


@njit  # not cached: numba would keep the kernels it inlined when only their files changed
def _drive(pos, off, radius_m, weighting, d_min_m, part):
    """Every frame's graph (agents sorted by x, as ``_frame`` does), then ``part`` on each component."""
    acc = 0.0
    for k in range(off.shape[0] - 1):
        p = pos[off[k]:off[k + 1]]
        n = p.shape[0]
        if n == 0:
            continue
        sp = p[np.argsort(p[:, 0], kind="mergesort")].copy()
        indptr, nbr, weight, length = _build_graph(sp, radius_m, weighting, d_min_m)
        members, comp_ptr = _components(indptr, nbr)
        local = np.empty(n, np.int64)
        for c in range(comp_ptr.shape[0] - 1):
            for a in range(comp_ptr[c + 1] - comp_ptr[c]):
                local[members[comp_ptr[c] + a]] = a
        clo = np.zeros(n)
        bet = np.zeros(n)
        for c in range(comp_ptr.shape[0] - 1):
            mem = members[comp_ptr[c]:comp_ptr[c + 1]]
            nc = mem.shape[0]
            if nc == 1 or part == 0:
                continue
            lptr, lnbr, lw, first = _local_graph(mem, local, indptr, nbr, weight)
            if part == 1:
                acc += _perron_sparse(lptr, lnbr, lw, first, np.empty((nc, nc)))[1]
            elif part == 2:
                out = np.empty(nc)
                _power_cheb(lptr, lnbr, lw, out)
                acc += out[0]
            elif part == 3:
                out = np.empty(nc)
                _katz(lptr, lnbr, lw, first, 0.01, np.empty((nc, nc)), out)
                acc += out[0]
            elif part == 4:
                _paths(mem, indptr, nbr, length, clo, bet)
                acc += clo[0]
            elif part == 5:
                acc += np.linalg.eigh(_dense(lptr, lnbr, lw))[0][nc - 1]
            else:
                acc += np.linalg.eigvalsh(_dense(lptr, lnbr, lw))[nc - 1]
    return acc


@njit
def _sizes(pos, off, radius_m, weighting, d_min_m):
    """How many components of each size (index) the frames' graphs hold."""
    count = np.zeros(pos.shape[0] + 1, np.int64)
    for k in range(off.shape[0] - 1):
        indptr, nbr, _, _ = _build_graph(pos[off[k]:off[k + 1]], radius_m, weighting, d_min_m)
        _, comp_ptr = _components(indptr, nbr)
        for c in range(comp_ptr.shape[0] - 1):
            count[comp_ptr[c + 1] - comp_ptr[c]] += 1
    return count


def best_cpu(fn, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        fn()
        best = min(best, time.process_time() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=int, default=200)
    ap.add_argument("--frames", choices=("history", "all"), default="history",
                    help="the frames up to t (what a preprocess computes) or all of them (before features version 3)")
    args = ap.parse_args()
    cfg = FeaturesConfig()
    pos, off = kernel_inputs(args.scenarios, args.frames)
    frames = len(off) - 1
    kernels.set_threads(1)
    graph_args = (cfg.radius_m, WEIGHTINGS[cfg.weighting], cfg.d_min_m)
    sizes = _sizes(pos, off, *graph_args)
    multi = sizes[2:].sum()
    print(f"{args.scenarios} generated Argoverse 2 scenarios: {frames} frames, {len(pos) / frames:.1f} agents "
          f"and {sizes.sum() / frames:.2f} components per frame ({multi / frames:.2f} of 2 or more agents; "
          f"those hold {np.dot(np.arange(len(sizes))[2:], sizes[2:]) / multi:.1f} agents on average)")
    edges = [2, 3, 5, 10, 20, 30, 40]
    bins = [(f"{a}-{b - 1}" if b - 1 > a else f"{a}", sizes[a:b].sum()) for a, b in zip(edges[:-1], edges[1:])]
    bins.append((f"{edges[-1]}+", sizes[edges[-1]:].sum()))
    print("components by size: " + ", ".join(f"{label}: {count}" for label, count in bins if count))

    whole = best_cpu(lambda: features._centralities(pos, off, cfg))
    print(f"{'whole kernel (compute_frame_centralities)':42s} {whole / frames * 1e6:7.1f} us/frame, "
          f"{whole / args.scenarios * 1e3:.2f} ms per scenario")
    for part, name in enumerate(PARTS):
        _drive(pos[:off[20]], off[:21], *graph_args, part)  # compile outside the timing
        t = best_cpu(lambda: _drive(pos, off, *graph_args, part)) / frames * 1e6
        if part == 0:
            base = t
            print(f"  {name:40s} {t:7.1f} us/frame")
            continue
        line = f"  {name:40s} {t - base:7.1f} us/frame (+ graph {base:.1f})"
        if part == 1:
            lanczos = t - base
        if part >= 5:
            line += f"; / Lanczos {(t - base) / lanczos:.2f}"
        print(line)

    rows_vs_bands(cfg)


def _component(rng, n: int, length_m: float, cfg: FeaturesConfig):
    """A connected component of ``n`` agents spread uniformly over ``length_m`` x 15 m: (lptr, lnbr, ahat)."""
    while True:
        pos = np.c_[rng.uniform(0, length_m, n), rng.uniform(0, 15, n)]
        pos = pos[np.argsort(pos[:, 0], kind="mergesort")].copy()
        indptr, nbr, weight, _ = _build_graph(pos, cfg.radius_m, WEIGHTINGS[cfg.weighting], cfg.d_min_m)
        members, comp_ptr = _components(indptr, nbr)
        if len(comp_ptr) == 2:
            lptr, lnbr, lw, _ = _local_graph(members, np.arange(n), indptr, nbr, weight)
            return lptr, lnbr, _normalised(lptr, lnbr, lw)


def rows_vs_bands(cfg: FeaturesConfig) -> None:
    rng = np.random.default_rng(0)
    print(f"power series, us per component (whole rows up to {POWER_FULL_ROWS} agents, bands above):")
    for n in (16, 32, 64, 96, 128, 200):
        for length in (60.0, 4.0 * n):
            lptr, lnbr, ahat = _component(rng, n, length, cfg)
            outs, reps, times = [np.empty(n), np.empty(n)], max(20, 20000 // n), []
            for fn, out in zip((_cheb_full_rows, _cheb_banded), outs):
                fn(lptr, lnbr, ahat, out)
                times.append(best_cpu(lambda: [fn(lptr, lnbr, ahat, out) for _ in range(reps)]) / reps * 1e6)
            gap = np.abs(outs[0] - outs[1]).max()
            same = "the same bits" if np.array_equal(outs[0], outs[1]) else f"differ by {gap:.1e}"
            print(f"  {n:4d} agents over {length:4.0f} m, {len(lnbr) / n:5.1f} neighbours: whole rows "
                  f"{times[0]:8.1f}, bands {times[1]:8.1f} (rows / bands {times[0] / times[1]:.2f}; {same})")


if __name__ == "__main__":
    main()
