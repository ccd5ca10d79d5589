#!/bin/sh
# Session 20, after the cap was chosen: its check on fresh pairs. Validation seeds
# 31000100-31000139 sampled with 8192 points per shape (5734 per cloud; `rcp-sim pose --split
# val --count 40 --seed 31000100 --points 8192 --out /tmp/s20f8k`, halves linked into
# /tmp/s20f8k-a and -b): the default cap on all 40, then every point, one half per core.
# Run from the repository root.
E="env RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1"
B=runs/bin/rcp-eval-pose-s20c
O=runs/eval-s20/cap
A="--iterations 7 --refine-plane"
$E $B /tmp/s20f8k-b $A --search-max-points 0 --json $O/f8k-b-every.json > $O/f8k-b-every.md 2> $O/f8k-b-every.err &
$E $B /tmp/s20f8k $A --json $O/f8k-cap.json > $O/f8k-cap.md 2> $O/f8k-cap.err
$E $B /tmp/s20f8k-a $A --search-max-points 0 --json $O/f8k-a-every.json > $O/f8k-a-every.md 2> $O/f8k-a-every.err
wait
