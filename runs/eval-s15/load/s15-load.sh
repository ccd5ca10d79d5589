#!/usr/bin/env bash
# s15-load.sh NAME PAIRS: rcp-load through rcpd (2 workers x 1 thread, 4 clients, 60 s) on the
# pair folders in PAIRS, with the whole search (--pose-early-accept false), with the default
# (early accept), and with the default and --pose-search-stride 4; output NAME-TAG.{log,json,png}
# and rcpd-NAME-TAG.log here. Session 15 ran
#   s15-load.sh pose /tmp/s12pairs   (rcp-sim pose --split val --count 50 --seed 13000000)
set -x
NAME=$1; PAIRS=$2
cd /work/main
OUT=runs/eval-s15/load
../shared/tools/wait-quiet 2>&1 | tail -1
date
for cfg in "full:--pose-early-accept false" "early:--pose-early-accept true" "early-stride4:--pose-search-stride 4"; do
  TAG=${cfg%%:*}; FLAGS=${cfg#*:}
  target/release/rcpd --service s15$NAME$TAG --workers 2 --worker-threads 1 $FLAGS > $OUT/rcpd-$NAME-$TAG.log 2>&1 &
  P=$!; sleep 3
  MIMALLOC_PURGE_DELAY=-1 target/release/rcp-load --service s15$NAME$TAG --clients 4 --rate 0 --duration 60 --warmup 5 \
    --input $PAIRS --iters 7 --task pose --timeout-ms 120000 --json $OUT/$NAME-$TAG.json --plot $OUT/$NAME-$TAG.png > $OUT/$NAME-$TAG.log 2>&1
  kill $P; wait $P
done
date
echo done
