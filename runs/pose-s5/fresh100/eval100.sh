#!/bin/bash
# usage: eval100.sh LABEL WEIGHTS: 100 validation pairs, seeds 3000000.. (disjoint from the curve's
# 0..9, the selection split 2000000..2000019 and the reported 1000000..1000049), 7 iterations,
# ICP in the same run, one thread. Writes LABEL-val100-seed3000000-it7.{md,json} here.
set -e
here=$(cd "$(dirname "$0")" && pwd)
cd /work/main
RAYON_NUM_THREADS=${THREADS:-1} CANDLE_NUM_THREADS=${THREADS:-1} runs/bin/rcp-eval-pose-s5 --sim val --count 100 --seed 3000000 \
  --iterations 7 --weights "$2" --json "$here/$1-val100-seed3000000-it7.json" > "$here/$1-val100-seed3000000-it7.md" 2>&1
echo "$1: $(grep -E '^\| RCP pose \|' "$here/$1-val100-seed3000000-it7.md")"
