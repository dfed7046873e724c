#!/usr/bin/env bash
# The --quick benchmarks of an older checkout and of this one, side by side, each from its own tree:
#
#   git worktree add /tmp/old ecb4cac && bash bench/compare.sh /tmp/old [features loader parse train]
#
# The older checkout runs through PYTHONPATH (a folder whose `mftraj` links to it), this one as
# installed. Alternating old / new per bench, so both see the same load on a shared machine.
# Each side runs its own tree's bench script; SCRIPTS=new runs this tree's scripts on both sides
# (the same measurement for both, where an older script measured differently: bench/train.py
# before measurement_set timed each batch size on other samples). ARGS are passed to every script
# on both sides (ARGS="--out HW": a preprocessed folder of your own).
set -euo pipefail
old="$(realpath "$1")"; shift
benches=("${@:-features loader parse train}")
here="$(cd "$(dirname "$0")/.." && pwd)"
pp="$(mktemp -d)"; ln -s "$old" "$pp/mftraj"
export OPENBLAS_NUM_THREADS=1
for b in ${benches[@]}; do
    for side in old new; do
        echo "=== $b $side"
        script="$old/bench/$b.py"; [ "${SCRIPTS:-own}" = new ] && script="$here/bench/$b.py"
        if [ $side = old ]; then (cd "$old" && PYTHONPATH="$pp" python "$script" --quick ${ARGS:-} 2>&1 | tail -8)
        else (cd "$here" && python bench/$b.py --quick ${ARGS:-} 2>&1 | tail -8); fi
    done
done
rm -rf "$pp"
