#!/usr/bin/env bash
# s14-load-view.sh: as s14-load.sh, on the 30 depth-camera view pairs (rcp-sim pose --split val --count 30 --seed 3000000 --crop view --out /tmp/s13view)
set -x
cd /work/main
OUT=runs/eval-s14/load
../shared/tools/wait-quiet 2>&1 | tail -1
date
for stride in 1 4; do
  target/release/rcpd --service s14view$stride --workers 2 --worker-threads 1 --pose-search-stride $stride > $OUT/rcpd-view-stride$stride.log 2>&1 &
  P=$!; sleep 3
  MIMALLOC_PURGE_DELAY=-1 target/release/rcp-load --service s14view$stride --clients 4 --rate 0 --duration 60 --warmup 5 \
    --input /tmp/s13view --iters 7 --task pose --timeout-ms 120000 --json $OUT/view-stride$stride.json --plot $OUT/view-stride$stride.png > $OUT/view-stride$stride.log 2>&1
  kill $P; wait $P
done
date
echo done
