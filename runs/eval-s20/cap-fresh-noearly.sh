#!/bin/sh
# Session 20, after cap-fresh.sh: the same 40 fresh pairs of 5734 points per cloud with the
# default cap and no early answer (`--early-accept false`, as `rcpd --pose-early-accept
# false`), one half per core. Measures the option; no default was changed on it.
E="env RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1"
B=runs/bin/rcp-eval-pose-s20c
O=runs/eval-s20/cap
A="--iterations 7 --refine-plane --early-accept false"
$E $B /tmp/s20f8k-a $A --json $O/f8k-a-noearly.json > $O/f8k-a-noearly.md 2> $O/f8k-a-noearly.err &
$E $B /tmp/s20f8k-b $A --json $O/f8k-b-noearly.json > $O/f8k-b-noearly.md 2> $O/f8k-b-noearly.err
wait
