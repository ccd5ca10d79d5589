#!/usr/bin/env bash
# s14-load.sh NAME PAIRS: rcp-load through rcpd (2 workers x 1 thread, 4 clients, 60 s) on the
# pair folders in PAIRS, with the default search and with --pose-search-stride 4; output
# NAME-strideN.{log,json,png} and rcpd-NAME-strideN.log here. Session 14 ran
#   s14-load.sh pose /tmp/s12pairs   (rcp-sim pose --split val --count 50 --seed 13000000)
#   s14-load.sh view /tmp/s13view    (rcp-sim pose --split val --count 30 --seed 3000000 --crop view)
set -x
NAME=$1; PAIRS=$2
cd /work/main
OUT=runs/eval-s14/load
../shared/tools/wait-quiet 2>&1 | tail -1
date
for stride in 1 4; do
  target/release/rcpd --service s14$NAME$stride --workers 2 --worker-threads 1 --pose-search-stride $stride > $OUT/rcpd-$NAME-stride$stride.log 2>&1 &
  P=$!; sleep 3
  MIMALLOC_PURGE_DELAY=-1 target/release/rcp-load --service s14$NAME$stride --clients 4 --rate 0 --duration 60 --warmup 5 \
    --input $PAIRS --iters 7 --task pose --timeout-ms 120000 --json $OUT/$NAME-stride$stride.json --plot $OUT/$NAME-stride$stride.png > $OUT/$NAME-stride$stride.log 2>&1
  kill $P; wait $P
done
date
echo done
