#!/bin/sh
# Session 19: the network alone with the feature start (one hypothesis) for weights W at their
# metadata's internal level, on N pairs of seed S (one thread; run from the repository root):
#   runs/eval-s19/fs.sh W S N TAG [extra rcp-eval-pose flags]
w=$1; s=$2; n=$3; tag=$4; shift 4
RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1 runs/bin/rcp-eval-pose-s19d --sim val --count $n --seed $s --iterations 7 --weights $w "$@" --json runs/eval-s19/diag/$tag-$s.json > runs/eval-s19/diag/$tag-$s.md 2> runs/eval-s19/diag/$tag-$s.err
sed -n 5p runs/eval-s19/diag/$tag-$s.md
