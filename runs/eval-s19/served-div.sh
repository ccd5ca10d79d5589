#!/bin/sh
# Session 19: served (--refine-plane) on the first half of the selection split, shipped weights
# at the trained internal level (1/4) and the same weights at 1/2 (metadata internal_divisor=2),
# one thread each, one after the other. Run from the repository root.
for w in weights/rcp-pose.safetensors /tmp/div2.safetensors; do
  n=$(basename $w .safetensors)
  RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1 runs/bin/rcp-eval-pose-s19 --sim val --count 50 --seed 9000000 --iterations 7 --refine-plane --weights $w --json runs/eval-s19/diag/served-$n-9000000.json > runs/eval-s19/diag/served-$n-9000000.md 2> runs/eval-s19/diag/served-$n-9000000.err
done
