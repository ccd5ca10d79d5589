#!/bin/sh
# Session 20, final code (3900a91): the reported split rerun, two halves in parallel, one
# thread each, to confirm the served figures of earlier sessions' reports with this code.
E="env RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1"
O=runs/eval-s20/recheck
$E runs/bin/rcp-eval-pose-s20d --sim val --count 25 --seed 1000000 --iterations 7 --refine-plane --json $O/1000000.json > $O/1000000.md 2> $O/1000000.err &
$E runs/bin/rcp-eval-pose-s20d --sim val --count 25 --seed 1000025 --iterations 7 --refine-plane --json $O/1000025.json > $O/1000025.md 2> $O/1000025.err
wait
