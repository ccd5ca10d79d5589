#!/bin/sh
# Session 19: the network alone with the feature start from the N best hypotheses, at 1/2 of the
# points, on the selection split 9000000-9000099 (one thread; run from the repository root).
for n in "$@"; do
  RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1 runs/bin/rcp-eval-pose-s19c --sim val --count 100 --seed 9000000 --iterations 7 --feature-start true --feature-start-count $n --internal-divisor 2 --json runs/eval-s19/diag/fcount$n-div2-9000000.json > runs/eval-s19/diag/fcount$n-div2-9000000.md 2> runs/eval-s19/diag/fcount$n-div2-9000000.err
done
