#!/usr/bin/env bash
# s19-load.sh PAIRS: rcp-load through rcpd (2 workers x 1 thread, 4 clients, 60 s after 5 s
# warm-up) on the pair folders in PAIRS, serving the pose network alone (--pose-refine none)
# from its own start at 1/4 and at 1/2 (--pose-internal-divisor 2), and at 1/2 with the feature start;
# output none-TAG.{log,json,png} and rcpd-none-TAG.log here. Session 19 ran
#   s19-load.sh /tmp/s12pairs   (rcp-sim pose --split val --count 50 --seed 13000000 --out /tmp/s12pairs)
set -x
PAIRS=$1
cd /work/main
OUT=runs/eval-s19/load
../shared/tools/wait-quiet 2>&1 | tail -1
date
for cfg in "own:--pose-feature-start false" "own-half:--pose-internal-divisor 2" "features-half:--pose-internal-divisor 2 --pose-feature-start true"; do
  TAG=${cfg%%:*}; FLAGS=${cfg#*:}
  target/release/rcpd --service s19none$TAG --workers 2 --worker-threads 1 --pose-refine none $FLAGS > $OUT/rcpd-none-$TAG.log 2>&1 &
  P=$!; sleep 3
  MIMALLOC_PURGE_DELAY=-1 target/release/rcp-load --service s19none$TAG --clients 4 --rate 0 --duration 60 --warmup 5 \
    --input $PAIRS --iters 7 --task pose --timeout-ms 120000 --json $OUT/none-$TAG.json --plot $OUT/none-$TAG.png > $OUT/none-$TAG.log 2>&1
  kill $P; wait $P
done
date
echo done
