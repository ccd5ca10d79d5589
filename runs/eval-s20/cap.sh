#!/bin/sh
# Session 20: the search cap (SEARCH_MAX_POINTS 2048) on denser protocol pairs. The 20 pairs of
# seeds 9000000-9000019 (selection split) sampled with 16384, 4096 and 2048 points per shape
# before the crops (`rcp-sim pose --split val --count 20 --seed 9000000 --points P --out
# /tmp/s20dP`): 11469, 2867 and 1434 points per cloud. Two evaluations at a time, one thread
# each. Run from the repository root.
E="env RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1"
B=runs/bin/rcp-eval-pose-s20b
O=runs/eval-s20/cap
A="--iterations 7 --refine-plane"
$E $B /tmp/s20d16384 $A --json $O/d16384-cap.json > $O/d16384-cap.md 2> $O/d16384-cap.err &
$E $B /tmp/s20d4096 $A --search-max-points 0 --json $O/d4096-all.json > $O/d4096-all.md 2> $O/d4096-all.err
$E $B /tmp/s20d4096 $A --json $O/d4096-cap.json > $O/d4096-cap.md 2> $O/d4096-cap.err
wait
$E $B /tmp/s20d2048 $A --json $O/d2048.json > $O/d2048.md 2> $O/d2048.err
