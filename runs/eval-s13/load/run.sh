#!/usr/bin/env bash
# s13-load.sh: rcp-load through rcpd (2 workers x 1 thread, 4 clients) on the 50 protocol validation pairs of seed 13000000 and the 30 depth-camera view pairs
set -x
cd /work/main
OUT=runs/eval-s13/load
../shared/tools/wait-quiet 2>&1 | tail -1
date
target/release/rcpd --service s13load --workers 2 --worker-threads 1 > $OUT/rcpd.log 2>&1 &
P=$!; sleep 3
for set in s12pairs:/tmp/s12pairs view:/tmp/s13view; do n=${set%%:*}; d=${set#*:}
MIMALLOC_PURGE_DELAY=-1 target/release/rcp-load --service s13load --clients 4 --rate 0 --duration 60 --warmup 5 \
  --input $d --iters 7 --task pose --timeout-ms 120000 --json $OUT/pose-$n.json --plot $OUT/pose-$n.png > $OUT/pose-$n.log 2>&1
done
kill $P; wait $P
date
echo done
