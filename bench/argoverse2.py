"""Whole-preprocess throughput and memory on generated Argoverse 2 scenarios (``synth argoverse2``).

Generates scenarios at the real density (about 58 tracks, 22 present per step), runs
``run_preprocess`` (parse, impute, features, samples, all workers) on two sizes in a fresh process
each, and prints scenarios per second (wall time of the whole preprocess, numba's kernel cache
warmed first) and the peak RSS summed over the process and its workers, sampled every 50 ms.
The last line projects the full release (249,876 scenarios, the issue's count) from the larger
size's rate over its whole run, start-up included (so it errs high); the line before it gives the
marginal rate between the two sizes, start-up excluded, which a slow or fast moment during either
run moves more.

    python bench/argoverse2.py [--quick] [--workers N] [--sizes 1024,2048]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

# The count the issue fixes for the projection line (its wording stays); the release has 199,908
# train + 24,988 val scenarios and a test split of about 25,000 (250,000 in all, the user guide says).
FULL_SCENARIOS = 249_876

CHILD = """
import sys, time
from pathlib import Path
from mftraj.pipeline.stages.preprocess import run_preprocess
raw, out, workers, chunk = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]) or None
t = time.perf_counter()
res = run_preprocess("argoverse2", raw, out, workers=workers, chunk_scenes=chunk, progress=False)
print(time.perf_counter() - t, res.n_scenes)
"""


def _tree_rss(proc: psutil.Process) -> int:
    total = 0
    try:
        procs = [proc, *proc.children(recursive=True)]
    except psutil.Error:  # the process ended between two samples
        return 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            pass
    return total


def measure_child(code: str, args: list[str], what: str) -> tuple[str, int, float]:
    """(stdout, peak RSS of its process tree in bytes, CPU seconds of the tree) of ``python -c code args``
    in a fresh process; the RSS sampled every 50 ms, the CPU time exact (the child and the workers it
    waited for). ``what`` names it in the error if it fails."""
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen([sys.executable, "-c", code, *args],
                            stdout=subprocess.PIPE, text=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    ps, peak, done = psutil.Process(proc.pid), 0, threading.Event()

    def sample() -> None:
        nonlocal peak
        while not done.is_set():
            peak = max(peak, _tree_rss(ps))
            time.sleep(0.05)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    stdout, _ = proc.communicate()
    done.set()
    th.join()
    if proc.returncode:
        raise SystemExit(f"{what} failed (exit {proc.returncode})")
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the child and the workers it waited for
    return stdout, peak, (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)


def run_once(raw: Path, out: Path, workers: int, chunk: int) -> tuple[float, int, int, float]:
    """(seconds, scenarios, peak tree RSS in bytes, CPU seconds) of one preprocess in a fresh process."""
    stdout, peak, cpu = measure_child(CHILD, [str(raw), str(out), str(workers), str(chunk)], "preprocess")
    seconds, scenes = stdout.split()[-2:]
    return float(seconds), int(scenes), peak, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--sizes", default=None, help="two scenario counts, e.g. 500,1000")
    ap.add_argument("--chunk-scenes", type=int, default=None,
                    help="scenes per chunk (default: the preprocess default, 256; --quick: 25, so that both "
                         "sizes span several chunks per worker and the memory bound shows)")
    args = ap.parse_args()
    sizes = [int(v) for v in (args.sizes or ("100,200" if args.quick else "1024,2048")).split(",")]
    chunk = args.chunk_scenes or (25 if args.quick else 0)

    from mftraj.pipeline.synth.argoverse2 import write_argoverse2

    work = Path(tempfile.mkdtemp(prefix="mftraj-bench-av2-"))
    try:
        raw = work / "raw"
        t = time.perf_counter()
        write_argoverse2(raw / "warm", 8, seed=99)
        run_once(raw / "warm", work / "warm-out", 1, 0)  # compiles / loads numba's cache once
        for n in sizes:  # scenario i is the same in both folders: the smaller is a prefix
            write_argoverse2(raw / f"n{n}", n, seed=0)
        # the generated files to disk before any timing: else the first run's fsyncs wrote them back
        # (seen as a first run 1.3-1.5x slower than the second, in CPU time too)
        os.sync()
        print(f"generated {sum(sizes)} scenarios in {time.perf_counter() - t:.1f} s (incl. warm-up); "
              f"{args.workers} workers, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
        runs = []
        for n in sizes:
            seconds, scenes, peak, cpu = run_once(raw / f"n{n}", work / f"out-{n}", args.workers, chunk)
            runs.append((scenes, seconds, cpu))
            print(f"{scenes:>6} scenarios: {seconds:7.1f} s, {scenes / seconds:6.1f} scenarios/s, "
                  f"peak RSS {peak / 2**20:6.0f} MiB, CPU {cpu:6.1f} s ({1000 * cpu / scenes:.1f} ms/scenario)")
        (n1, s1, c1), (n2, s2, c2) = runs[0], runs[-1]
        # marginal cost between the two sizes: the fixed start (spawning workers, numba's cache) drops out
        wall, cpu = (s2 - s1) / (n2 - n1), (c2 - c1) / (n2 - n1)
        print(f"marginal: {1 / wall:.1f} scenarios/s wall, {1000 * cpu:.1f} CPU ms/scenario "
              f"(= {FULL_SCENARIOS * cpu / 2 / 3600:.2f} h on 2 uncontended cores) "
              f"-> {FULL_SCENARIOS * wall / 3600:.2f} h for the full release")
        if args.quick:
            print("(--quick: at these sizes the start-up of a preprocess dominates; the projection below says little)")
        print(f"projected full Argoverse 2 ({FULL_SCENARIOS:,} scenarios): {FULL_SCENARIOS * s2 / n2 / 3600:.2f} h")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
