#!/usr/bin/env bash
# s14-sel.sh BIN MESHBIN TAG: served pose evaluation (7 iterations) of the selection set
# (seeds 3000000:30 5000000:30 7000000:50 9000000:100, meshes seed 0 x40) into runs/eval-s14/sel;
# the caller's environment (RCP_*) picks the variant
cd /work/main; export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1
O=runs/eval-s14/sel
for sc in 3000000:30 5000000:30 7000000:50 9000000:100; do set -- $1 $2 $3 ${sc/:/ }
  runs/bin/$1 --sim val --count $5 --seed $4 --iterations 7 --refine-plane \
    --json $O/sel-$4-$3.json > $O/sel-$4-$3.md 2> $O/sel-$4-$3.err
done
runs/bin/$2 /work/meshes 40 0 7 > $O/meshes-0-$3.log 2>&1
