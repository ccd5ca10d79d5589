#!/bin/sh
# Session 20, after cap.sh: the two pairs of 16384 points that the 2048 cap served slid
# (000009, 000017) searched on every point, and the 20 pairs with a cap of 4096. Run from the
# repository root.
E="env RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1"
B=runs/bin/rcp-eval-pose-s20b
O=runs/eval-s20/cap
A="--iterations 7 --refine-plane"
$E $B /tmp/s20d16384-two $A --search-max-points 0 --json $O/d16384-two-all.json > $O/d16384-two-all.md 2> $O/d16384-two-all.err &
$E $B /tmp/s20d16384 $A --search-max-points 4096 --json $O/d16384-cap4096.json > $O/d16384-cap4096.md 2> $O/d16384-cap4096.err
wait
