"""Parse speed of the NGSIM adapter against polars' own plain CSV -> Parquet, for both raw layouts.

Generates (or reuses) one full-scale NGSIM recording (~1.2M rows at 10 Hz, ~2,000 vehicles,
15 min) written in both raw layouts by ``mftraj.pipeline.synth``, then times in one process,
side by side:

* polars: ``pl.read_csv(csv_file).write_parquet(...)`` (type inference, every column);
* ngsim csv: ``read_scene`` + ``write_parquet`` for each scene of the CSV-layout folder;
* ngsim txt: the same on the ``trajectories-*.txt`` folder.

``list_scenes`` runs before the timings (a pipeline lists a folder once and caches it) and its
own time is printed on a line of its own.

The ratio of a layout is polars' time over the adapter's time on the same recording (the same
rows): for the CSV that is the MB/s ratio on the same file; polars cannot read the whitespace
layout, so for the txt the baseline is polars on the same recording's CSV-layout bytes. Peak
memory of each phase is measured in a fresh child process (the kernel's RSS high-water mark,
reset just before the phase, minus the RSS at that moment), so that one phase's allocator cache cannot hide another's. The last line is
``ratio vs polars: N``, the smaller of the two ratios; the requirement is N > 0.5.

Usage::

    python bench/parse.py            # full scale (generates ~520 MB under out/bench once)
    python bench/parse.py --quick    # one minute of the same traffic, well under a minute
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import polars as pl
from mftraj.config import ParseConfig
from mftraj.pipeline.adapters import ngsim
from mftraj.pipeline.formats import NGSIM_ZONE_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
MB = 1e6


def _fallback_generate(out_dir: Path, layout: str, n_vehicles: int, minutes: float, seed: int = 0) -> Path:
    """TEMPORARY FALLBACK, used only while ``mftraj.pipeline.synth`` cannot write NGSIM files.

    Straight-lane kinematics (no interaction) in the exact raw layouts: enough bytes and rows of
    the right shape to time a parser, nothing more.
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    n_frames = int(minutes * 600)
    dur = rng.integers(400, 800, n_vehicles)
    start = rng.integers(1, max(2, n_frames - 800), n_vehicles)
    vid = np.repeat(np.arange(1, n_vehicles + 1), dur)
    k = np.arange(dur.sum()) - np.repeat(np.cumsum(dur) - dur, dur)  # step within the track
    speed = np.repeat(rng.uniform(15, 60, n_vehicles), dur)
    lane = np.repeat(rng.integers(1, 9, n_vehicles), dur)
    cls = np.repeat(rng.choice([1, 2, 3], n_vehicles, p=[0.01, 0.94, 0.05]), dur)
    vlen = np.repeat(rng.uniform(12, 40, n_vehicles).round(1), dur)
    frame = np.repeat(start, dur) + k
    ly = (speed * k / 10).round(3)
    lx = (lane * 12.0 - 6 + rng.normal(0, 0.5, k.size)).round(3)
    df = pl.DataFrame(
        {
            "Vehicle_ID": vid, "Frame_ID": frame, "Total_Frames": np.repeat(dur, dur),
            "Global_Time": 1118846980200 + 100 * frame, "Local_X": lx, "Local_Y": ly,
            "Global_X": (6451000 + lx + ly * 0.3).round(3), "Global_Y": (1872000 + ly).round(3),
            "v_Length": vlen, "v_Width": np.repeat(rng.uniform(5, 8.5, n_vehicles).round(1), dur),
            "v_Class": cls, "v_Vel": speed.round(2), "v_Acc": rng.normal(0, 2, k.size).round(2),
            "Lane_ID": lane, "Preceding": np.maximum(vid - 1, 0), "Following": vid + 1,
            "Space_Headway": rng.uniform(0, 300, k.size).round(2),
            "Time_Headway": rng.uniform(0, 20, k.size).round(2),
        }
    )  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    if layout == "csv":
        zones = {c: pl.lit(None, pl.Float64) for c in NGSIM_ZONE_COLUMNS}
        path = out_dir / "NGSIM.csv"
        df.with_columns(**zones, Location=pl.lit("us-101")).select(ngsim.CSV_COLUMNS).rename(
            {"v_Length": "v_length"}
        ).write_csv(path)
        return path
    widths = [5, 6, 6, 14, 10, 10, 13, 13, 6, 5, 4, 7, 7, 4, 6, 6, 8, 10]
    fields = [
        pl.col(c).cast(pl.String).str.pad_start(w) for c, w in zip(df.columns, widths)
    ]  # right-aligned, ragged, as the original
    path = out_dir / "trajectories-0750am-0805am.txt"
    df.select(line=pl.concat_str(fields, separator=" ") + "  ").write_csv(
        path, include_header=False, quote_style="never"
    )
    return path


def recording(out_dir: Path, quick: bool, fallback: bool = False) -> tuple[Path, Path, str]:
    """One recording in both layouts, ``(txt file, csv file, what generated them)``, reused if present.

    Both layouts come from one generator call each with the same config, so they hold the same
    rows; a folder whose two layouts were not made the same way is generated again.
    """
    stamp = out_dir / "GENERATOR"
    files = {layout: sorted((out_dir / layout).glob(f"*.{layout}")) for layout in ("txt", "csv")}
    if stamp.exists() and all(files.values()):
        return files["txt"][0], files["csv"][0], stamp.read_text().strip()
    import shutil

    shutil.rmtree(out_dir, ignore_errors=True)
    made = {}
    try:
        if fallback:
            raise ImportError("--fallback")
        from mftraj.pipeline.synth import PRESETS, run_synth

        # --quick: the full-scale road and traffic, recorded for one minute instead of fifteen
        preset = "full"
        cfg = dataclasses.replace(PRESETS[preset], n_recordings=1, **({"duration_s": 60.0} if quick else {}))
        for layout in ("txt", "csv"):
            written = run_synth("ngsim", out_dir / layout, cfg, layout=layout)
            made[layout] = min(Path(f) for f in written if str(f).endswith(f".{layout}"))
        how = f"mftraj.pipeline.synth preset {preset!r}, n_recordings=1, duration_s={cfg.duration_s:g}"
    except ImportError:  # TEMPORARY FALLBACK while synth cannot write NGSIM files (or --fallback)
        shutil.rmtree(out_dir, ignore_errors=True)
        nveh, minutes = (120, 1.0) if quick else (2000, 15.0)
        for layout in ("txt", "csv"):
            made[layout] = _fallback_generate(out_dir / layout, layout, nveh, minutes)
        how = f"bench fallback generator ({nveh} vehicles, {minutes:g} min)"
    stamp.write_text(how + "\n")
    return made["txt"], made["csv"], how


def _polars(csv: Path, out: Path) -> None:
    pl.read_csv(csv).write_parquet(out)


def _adapter(raw_dir: Path, refs: list, out: Path, cfg: ParseConfig) -> int:
    rows = 0
    for k, ref in enumerate(refs):
        df, _ = ngsim.read_scene(raw_dir, ref, cfg)
        df.write_parquet(out.with_name(f"{out.stem}-{k}.parquet"))
        rows += df.height
    return rows


def _phase(name: str, path: Path, tmp: Path, cfg: ParseConfig):
    """The timed work of one phase; the adapter's scene listing is done here, outside it."""
    if name == "polars":
        return lambda: _polars(path, tmp / "polars.parquet")
    refs = ngsim.list_scenes(path.parent, cfg)  # the layout's own folder
    return lambda: _adapter(path.parent, refs, tmp / f"ngsim-{name}.parquet", cfg)


def _warm_up(tmp: Path, cfg: ParseConfig) -> None:
    """Load the numba kernel from its cache (or compile it) outside any measurement."""
    warm = tmp / "warm"
    warm.mkdir()
    (warm / "t.txt").write_text(" ".join(["1"] * 18) + "\n")
    ngsim.read_scene(warm, ngsim.list_scenes(warm, cfg)[0], cfg)


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith(field + ":"))


def _memory_child(name: str, path: Path) -> None:
    """Run one phase once in this (fresh) process and print its peak RSS increase (bytes) as JSON.

    The kernel's high-water mark is reset just before the phase (``/proc/self/clear_refs``), so
    imports and the JIT warm-up do not count (where the reset is refused, the figure is an upper
    bound). The figure includes memory the allocators keep after a free (polars' jemalloc returns
    it after ~10 s), so it is what the machine sees, not the live data alone.
    """
    cfg = ParseConfig()
    with tempfile.TemporaryDirectory() as tmp:
        _warm_up(Path(tmp), cfg)
        run = _phase(name, path, Path(tmp), cfg)
        gc.collect()
        base = _status_kb("VmRSS") * 1024
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # reset VmHWM to the current RSS
        except OSError:
            pass
        run()
        peak = max(_status_kb("VmHWM") * 1024, base)
    print(json.dumps({"base": base, "peak": peak}))


def _peak_increase(name: str, path: Path) -> float:
    res = subprocess.run(
        [sys.executable, __file__, "--memory-child", name, str(path)],
        capture_output=True,
        text=True,
        check=True,
    )
    m = json.loads(res.stdout.strip().splitlines()[-1])
    return max(0, m["peak"] - m["base"]) / MB


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a small recording (runs in under a minute)")
    ap.add_argument("--out", type=Path, default=None, help="where the generated recording is kept")
    ap.add_argument("--repeat", type=int, default=None, help="timed runs per phase (best is reported)")
    ap.add_argument("--fallback", action="store_true", help="use the bench's own generator, not synth")
    ap.add_argument("--memory-child", nargs=2, metavar=("PHASE", "FILE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child:
        _memory_child(args.memory_child[0], Path(args.memory_child[1]))
        return
    out_dir = args.out or ROOT / "out" / "bench" / ("ngsim-quick" if args.quick else "ngsim-full")
    repeat = args.repeat or (5 if args.quick else 3)
    txt, csv, how = recording(out_dir, args.quick, args.fallback)
    cfg = ParseConfig()
    with tempfile.TemporaryDirectory() as tmp:
        _warm_up(Path(tmp), cfg)
        rows10 = pl.scan_csv(csv).select(pl.len()).collect().item()
        print(f"recording: {how}; {rows10:,} rows at 10 Hz")
        print(
            f"files: csv {csv.stat().st_size / MB:.1f} MB ({csv.name}), txt {txt.stat().st_size / MB:.1f} MB ({txt.name})"
        )
        for layout, path in (("csv", csv), ("txt", txt)):
            t0 = time.perf_counter()
            n = len(ngsim.list_scenes(path.parent, cfg))
            print(
                f"list_scenes {layout}: {n} scene(s) in {time.perf_counter() - t0:.3f} s (not in the timings below)"
            )
        # interleaved repeats, best of each: a busy machine slows all three alike
        phases = {
            name: _phase(name, path, Path(tmp), cfg)
            for name, path in (("polars", csv), ("csv", csv), ("txt", txt))
        }
        times = dict.fromkeys(phases, float("inf"))
        for _ in range(repeat):
            for name, run in phases.items():
                gc.collect()
                t0 = time.perf_counter()
                run()
                times[name] = min(times[name], time.perf_counter() - t0)
    ratios = {}
    labels = {
        "polars": "polars read_csv -> write_parquet",
        "csv": "ngsim read_scene -> write_parquet",
        "txt": "ngsim read_scene -> write_parquet",
    }
    for name, path in (("polars", csv), ("csv", csv), ("txt", txt)):
        size = path.stat().st_size / MB
        peak = _peak_increase(name, path)
        line = (
            f"{labels[name]:34s} {name if name != 'polars' else 'csv':3s} {size:7.1f} MB "
            f"{times[name]:7.3f} s {size / times[name]:7.1f} MB/s  peak RSS +{peak:6.1f} MB"
        )
        if name != "polars":
            ratios[name] = times["polars"] / times[name]
            base = (
                "polars on this file" if name == "csv" else "polars on the same recording's CSV-layout bytes"
            )
            line += f"  ratio {ratios[name]:.2f} (vs {base})"
        print(line)
    print(f"ratio vs polars: {min(ratios.values()):.2f}")


if __name__ == "__main__":
    main()
