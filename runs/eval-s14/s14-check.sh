#!/usr/bin/env bash
# s14-check.sh BIN TAG ITEM...: served pose evaluations (7 iterations) into runs/eval-s14/check;
# ITEM is SEED:COUNT (simulated validation pairs) or a folder of pair folders
cd /work/main; export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1
B=$1; T=$2; shift 2; O=runs/eval-s14/check
for it in "$@"; do
  if [[ -d $it ]]; then n=$(basename $it); runs/bin/$B $it --iterations 7 --refine-plane --json $O/$n-$T.json > $O/$n-$T.md 2> $O/$n-$T.err
  else set -- ${it/:/ }; runs/bin/$B --sim val --count $2 --seed $1 --iterations 7 --refine-plane --json $O/$1-$T.json > $O/$1-$T.md 2> $O/$1-$T.err; fi
done
