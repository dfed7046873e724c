"""Reading INTERACTION challenge cases: seconds for one preprocess chunk (256 cases) of a generated
challenge file, by the adapter of this checkout and, with --against REV, by the one at git REV.

    python bench/interaction_read.py RAW [--cases 256] [--against REV]

RAW: a folder ``mftraj synth interaction RAW --scenarios 2000`` wrote (a 22 MB train file per
location). Prints one line per read: which adapter, seconds, rows; then whether the tables match.
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import time
from pathlib import Path

from mftraj.config import ParseConfig
from mftraj.pipeline.adapters import interaction

CFG = ParseConfig(dataset="interaction")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("raw", type=Path)
    ap.add_argument("--cases", type=int, default=256)
    ap.add_argument("--against", help="a git revision whose adapter to time beside this one")
    a = ap.parse_args()
    refs = [r for r in interaction.list_scenes(a.raw, CFG) if r.files[0].startswith("train/")]
    refs = [r for r in refs if r.files == refs[0].files][: a.cases]  # one chunk of one file
    mods = {"this checkout": interaction}
    if a.against:  # the old adapter beside this one, as a module of the package (relative imports)
        old = Path(interaction.__file__).with_name("_bench_old_interaction.py")
        old.write_text(subprocess.run(["git", "show", f"{a.against}:pipeline/adapters/interaction.py"],
                                      capture_output=True, text=True, check=True).stdout)
        try:
            mods[a.against] = importlib.import_module("mftraj.pipeline.adapters._bench_old_interaction")
        finally:
            old.unlink()
    tables = {}
    for _ in range(2):
        for name, mod in mods.items():
            t = time.perf_counter()
            tables[name], _ = mod.read_scenes(a.raw, refs, CFG)
            print(f"{name}: {time.perf_counter() - t:.2f} s, {len(refs)} cases, {tables[name].height} rows")
    if len(tables) > 1:
        first, *rest = tables.values()
        print("same tables:", all(first.equals(t) for t in rest))


if __name__ == "__main__":
    main()
