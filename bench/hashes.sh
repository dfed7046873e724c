#!/usr/bin/env bash
# SHA-256 of every output file of two reference jobs, to show that a change keeps the bytes:
#   mftraj preprocess argoverse1 ../shared/data/argoverse1 OUT --split ordered --split-counts 1000,200
#   mftraj synth ngsim + mftraj preprocess ngsim
#   mftraj synth argoverse2 (600 scenarios, chunks of 64) + mftraj preprocess argoverse2
#
#   bash bench/hashes.sh OUT_DIR [PYTHONPATH] > after.txt
#   bash bench/hashes.sh OUT_DIR2 /tmp/old > before.txt   # /tmp/old/mftraj: a link to an older checkout
#   diff before.txt after.txt
#
# PYTHONPATH (optional) selects the checkout whose `mftraj` runs; without it, the installed one.
# Caches (.cache/) are left out: they hold file times.
set -euo pipefail
out="$(realpath -m "$1")"; pp="${2:-}"
data="$(cd "$(dirname "$0")/../.." && pwd)/shared/data/argoverse1"
rm -rf "$out"; mkdir -p "$out"
export PYTHONPATH="$pp" OPENBLAS_NUM_THREADS=1
cd "$out"
python -c "import mftraj, sys; print('mftraj from', mftraj.__file__, file=sys.stderr)"
python -m mftraj.cli preprocess argoverse1 "$data" av1 --split ordered --split-counts 1000,200 --no-progress > /dev/null
python -m mftraj.cli synth ngsim ngsim-raw > /dev/null
python -m mftraj.cli preprocess ngsim ngsim-raw ngsim --no-progress > /dev/null
python -m mftraj.cli synth argoverse2 av2-raw --scenarios 600 --seed 3 > /dev/null
python -m mftraj.cli preprocess argoverse2 av2-raw av2 --chunk-scenes 64 --no-progress > /dev/null
find av1 ngsim-raw ngsim av2-raw av2 -type f -not -path "*/.cache/*" | sort | xargs sha256sum
