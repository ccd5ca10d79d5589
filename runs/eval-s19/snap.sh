#!/bin/sh
# Session 19: the network alone from each start (own, FPFH hypothesis, that hypothesis + 7
# iterations, the truth + 7 iterations) for one snapshot of run pose-s19, on the first half of
# the selection split (9000000-9000049), one thread. Run from the repository root:
#   runs/eval-s19/snap.sh runs/pose-s19/snapshots/step-N.safetensors [COUNT SEED]
# runs/bin/pose_feature_start-s19 is `cargo build --release -p rcp-pose --example pose_feature_start`.
w=$1; n=${2:-50}; s=${3:-9000000}
name=$(basename "$w" .safetensors)
RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1 WEIGHTS=$w \
  runs/bin/pose_feature_start-s19 "$n" "$s" > "runs/eval-s19/diag/fstart-$name-$s.log" 2>&1
tail -5 "runs/eval-s19/diag/fstart-$name-$s.log"
