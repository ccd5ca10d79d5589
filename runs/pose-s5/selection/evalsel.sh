#!/bin/bash
# usage: evalsel.sh LABEL WEIGHTS [extra rcp-eval-pose args]
# Evaluates WEIGHTS on the selection split (20 validation pairs, seeds 2000000.., 7 iterations,
# one thread) and writes LABEL-sel20-it7.{md,json} next to this script; prints the RCP and ICP rows.
set -e
label=$1; w=$2; shift 2
here=$(cd "$(dirname "$0")" && pwd)
cd /work/main
RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 runs/bin/rcp-eval-pose-s5 --sim val --count 20 --seed 2000000 \
  --iterations 7 --weights "$w" "$@" --json "$here/$label-sel20-it7.json" > "$here/$label-sel20-it7.md" 2>&1
echo "$label: $(grep -E '^\| RCP pose \||^\| ICP' "$here/$label-sel20-it7.md" | tr '\n' ' ')"
