#!/usr/bin/env bash
# s14-load.sh: rcp-load through rcpd (2 workers x 1 thread, 4 clients, 60 s) on the 50 protocol
# validation pairs of seed 13000000 (rcp-sim pose --split val --count 50 --seed 13000000 --out
# /tmp/s12pairs), with the default search and with --pose-search-stride 4
set -x
cd /work/main
OUT=runs/eval-s14/load
../shared/tools/wait-quiet 2>&1 | tail -1
date
for stride in 1 4; do
  target/release/rcpd --service s14load$stride --workers 2 --worker-threads 1 --pose-search-stride $stride > $OUT/rcpd-stride$stride.log 2>&1 &
  P=$!; sleep 3
  MIMALLOC_PURGE_DELAY=-1 target/release/rcp-load --service s14load$stride --clients 4 --rate 0 --duration 60 --warmup 5 \
    --input /tmp/s12pairs --iters 7 --task pose --timeout-ms 120000 --json $OUT/pose-stride$stride.json --plot $OUT/pose-stride$stride.png > $OUT/pose-stride$stride.log 2>&1
  kill $P; wait $P
done
date
echo done
